"""The trained method on a user's own image pair: the drone's current view and the target view → the action.

    dreamnav predict SRC TGT --run runs/demo/synth_demo [--refine runs/demo/synth_refine_geometry] [--snap] [--json]
    dreamnav predict --pairs pairs.txt --run ... [--out predictions.npz]

From Python: `predict(src_image, tgt_image, coarse_run=..., refine_run=...)`, or `load_predictor(...)` once and call
it per pair. No data root is needed and no cache is written: each image is resized as the run's caches resize (the
features are SIFT at the size of the images the run was trained on, `<run>/inputs.json`, whose keypoint statistics the
model learnt, where `eval-coarse` on a data root of other-sized images extracts at their own size; the model's inputs
at its `coarse.image_px`, the world model's at its own size), and SIFT runs on the fly.

Stage II takes a refine-eval run folder (its `config.json` names the world model and Stage I it used). Its method
(`scorer/candidates`, as refine-eval names them) is `method`, or by default the one refine-eval chose on held-out
training buildings (`best_method`), else the first of its methods; the oracle needs the true views and is refused.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from dreamnav_jax.config import load_recorded
from dreamnav_jax.data.images import resize_image
from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import read_json


def as_rgb(image, what: str) -> np.ndarray:
    """Any (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) uint8 image as RGB (H, W, 3); a UserError naming `what`."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise UserError(f"{what}: an image of uint8 pixels is needed, not {image.dtype}")
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4) or min(image.shape[:2]) < 16:
        raise UserError(f"{what}: shape {image.shape} is not an image of at least 16 x 16 pixels (H, W[, 1|3|4])")
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    return np.ascontiguousarray(image[..., :3])


@dataclasses.dataclass
class Prediction:
    """One pair's answer. Actions are (heading_deg, range_m) float32 arrays (2,); `candidates` (K, 2) and `scores`
    (K,) (lower is better) are Stage II's, None without it."""

    action: np.ndarray
    stage_i: np.ndarray
    snapped: np.ndarray | None = None
    refined: np.ndarray | None = None
    method: str | None = None
    candidates: np.ndarray | None = None
    scores: np.ndarray | None = None


class Predictor:
    """Loaded runs, ready for pairs: `predictor(src, tgt)` → `Prediction`. Build it with `load_predictor`."""

    def __init__(self, coarse_run: Path, refine_run: Path | None, method: str | None, snap: bool):
        from dreamnav_jax.coarse.train import TrainConfig, feature_size_of_run, load_trained
        from dreamnav_jax.run_log import last_validation

        self.coarse_run, self.refine_run, self.snap = Path(coarse_run), refine_run, snap
        self.coarse_config = load_recorded(self.coarse_run, TrainConfig)
        self.uses_features = self.coarse_config.coarse.inputs == "dual_cue"
        # SIFT at the size the run's features were taken at (an RGB run has none: the image's own size, for the
        # geometric estimate of the hybrid candidates)
        self.feature_size_px = feature_size_of_run(self.coarse_config, self.coarse_run)
        self.fns, self.coarse_params = load_trained(
            self.coarse_config, self.coarse_run,
            None if self.feature_size_px is None else jnp.asarray(self.feature_size_px, jnp.float32))
        self.method = None
        if refine_run is not None:
            self._load_refine(Path(refine_run), method)
        needs_sigmas = snap or (self.method is not None and not self.method.endswith(("/grid", "/all")))
        self.validation = last_validation(self.coarse_run) if needs_sigmas else None
        self.pipeline = None
        if self.method is not None:
            from dreamnav_jax.refine.pipeline import Pipeline, Plan, ScorerSettings
            from dreamnav_jax.refine.posterior import resolve_prior

            config = self.refine_config
            sigmas = None if self.validation is None else (float(self.validation["mae_heading_deg"]),
                                                            float(self.validation["mae_range_m"]))
            self.prior = resolve_prior(config.prior, self.fns.lattice_logprobs is not None, "RefineEvalConfig")
            settings = ScorerSettings.of(config).chosen(_choices(config, Path(self.refine_run)))  # as refine-eval scored
            plan = Plan.build(self.method, settings, hfov_deg=self.hfov_deg,
                              lattice_k=config.lattice_k, sigmas=sigmas, likelihood_weight=self.likelihood_weight,
                              combine_weight=self.combine_weight)
            self.pipeline = Pipeline(plan, self.world_params, batch_pairs=1)

    def _load_refine(self, refine_run: Path, method: str | None) -> None:
        from dreamnav_jax.refine.inference import load_world_params
        from dreamnav_jax.refine.refine_eval import RefineEvalConfig

        if not (refine_run / "config.json").is_file():
            raise UserError(f"the refine run {refine_run} has no config.json (refine-eval records it since this version): "
                            "run refine-eval on it again, e.g. dreamnav refine-eval --config <its experiment file> "
                            f"--workdir {refine_run}")
        config = load_recorded(refine_run, RefineEvalConfig)
        if Path(config.coarse_workdir).resolve() != self.coarse_run.resolve():
            raise UserError(f"the refine run {refine_run} refines Stage I of {config.coarse_workdir}, not {self.coarse_run}; "
                            f"give --run {config.coarse_workdir} (or leave --run out)")
        self.method = method or best_method(config, refine_run)
        from dreamnav_jax.refine.pipeline import parse_method

        if parse_method(self.method).score == "oracle":
            raise UserError(f"method {self.method!r}: the oracle scores with the true views, which a user's pair has not")
        self.likelihood_weight = None
        if self.method.endswith(":posterior"):  # the weight refine-eval chose on held-out buildings
            recorded = _choices(config, refine_run).get(f"likelihood_weight {self.method}", {}).get("value")
            weight = recorded if recorded is not None else _table_row(config, refine_run, self.method).get(
                "likelihood_weight")  # runs made before the choices were recorded
            if isinstance(weight, bool) or not isinstance(weight, (int, float)):
                raise UserError(f"{refine_run / f'refine-{config.split}.json'} has no likelihood_weight for "
                                f"{self.method!r} (the posterior's weight is chosen when refine-eval runs on a "
                                "labelled split): run refine-eval on one, or name another --method")
            self.likelihood_weight = float(weight)
        self.combine_weight = None
        if parse_method(self.method).combined:  # a sum of two scorers: the second's weight, chosen there too
            weight = _choices(config, refine_run).get(f"combine_weight {self.method}", {}).get("value")
            if isinstance(weight, bool) or not isinstance(weight, (int, float)):
                raise UserError(f"{refine_run / f'refine-{config.split}.json'} has no combine_weight for "
                                f"{self.method!r} (chosen when refine-eval runs it on a labelled split): run "
                                "refine-eval on one, or name another --method")
            self.combine_weight = float(weight)
        RefineEvalConfig(**{**{f.name: getattr(config, f.name) for f in dataclasses.fields(config)},
                            "methods": (self.method,)})  # checked as refine-eval checks its methods
        self.refine_config = config
        from dreamnav_jax.coarse.fov import camera_hfov, with_fitted_camera

        # the camera the world model recorded (trained with); a run recorded without one: its data root's fit
        self.world_config = with_fitted_camera(dataclasses.replace(config.world, data_root=config.data_root))
        self.hfov_deg = camera_hfov(self.world_config)
        parsed = parse_method(self.method)
        self.world_params = (load_world_params(self.world_config, config.world_workdir) if parsed.needs_world
                             else None)
        if parsed.needs_verifier:  # the learned verifier's own weights, at the world model's image size
            from dreamnav_jax.refine.verifier import load_verifier

            self.world_params, _ = load_verifier(dataclasses.replace(config.verifier, data_root=config.data_root),
                                                 config.verifier_workdir)
            if self.world_params.image_px != self.world_config.image_px:
                raise UserError(f"the verifier of {config.verifier_workdir} reads {self.world_params.image_px} px "
                                f"images, the refine run's pairs are {self.world_config.image_px} px")

    def __call__(self, src, tgt, *, key=None) -> Prediction:
        """The pair's `Prediction`; `key` (a PRNG key) gives Stage II's draws, by default `pipeline.pair_keys(seed,
        [0])` of the refine run's seed."""
        from dreamnav_jax.coarse.evaluate import snap_predictions
        from dreamnav_jax.data.features import extract_padded

        src, tgt = as_rgb(src, "the source image"), as_rgb(tgt, "the target image")
        config = self.coarse_config
        batch = {"src_rgb": resize_image(src, config.coarse.image_px, config.coarse.image_px)[None],
                 "tgt_rgb": resize_image(tgt, config.coarse.image_px, config.coarse.image_px)[None]}
        hybrid = self.method is not None and ("/hybrid" in self.method or "/prior" in self.method)
        features = {}
        if self.uses_features or hybrid:
            width, height = self.feature_size_px or (src.shape[1], src.shape[0])
            for side, image in (("src", src), ("tgt", tgt)):
                at_size = resize_image(image, width, height)
                kp, desc, _, valid = extract_padded(at_size, config.features)
                features[side] = (kp, desc, valid)
                if self.uses_features:
                    batch.update({f"kp_{side}": kp[None], f"desc_{side}": desc[None], f"valid_{side}": valid[None]})
            features["size_px"] = (width, height)
        heading, range_m = self.fns.predict(self.coarse_params, {k: jnp.asarray(v) for k, v in batch.items()})
        stage_i = np.array([float(heading[0]), float(range_m[0])], np.float32)
        snapped = snap_predictions(stage_i[None], self.validation)[0].astype(np.float32) if self.snap else None
        out = Prediction(action=stage_i if snapped is None else snapped, stage_i=stage_i, snapped=snapped)
        if self.method is None:
            return out
        candidates, scores, refined = self._refine(src, tgt, stage_i, features, batch, key)
        out.refined, out.method, out.candidates, out.scores, out.action = refined, self.method, candidates, scores, refined
        return out

    def _refine(self, src, tgt, stage_i, features, batch, key):
        from dreamnav_jax.coarse import homography
        from dreamnav_jax.refine.pipeline import Pairs, pair_keys
        from dreamnav_jax.refine.posterior import gaussian_log_prior

        method = self.pipeline.plan.method
        geometric, fitted = None, None
        if method.needs_geometric:  # the geometric baseline's estimate, where it verifies a homography
            (kp_a, desc_a, valid_a), (kp_b, desc_b, valid_b) = features["src"], features["tgt"]
            geometric, fitted = homography.predict_features(
                homography.GeometricBaseline(*features["size_px"], self.hfov_deg),
                self.coarse_config.coarse.cues, kp_a[None],
                desc_a[None], valid_a[None], kp_b[None], desc_b[None], valid_b[None])
            geometric, fitted = np.asarray(geometric, np.float32), np.asarray(fitted, bool)
        log_prior = None
        if method.needs_prior:
            if self.prior == "lattice":
                log_prior = np.asarray(self.fns.lattice_logprobs(self.coarse_params,
                                                                 {k: jnp.asarray(v) for k, v in batch.items()}))
            else:
                log_prior = gaussian_log_prior(stage_i[None], self.pipeline.plan.sigmas)
        size = self.world_config.image_px
        images = np.stack([resize_image(src, size, size), resize_image(tgt, size, size)])
        keys = pair_keys(self.refine_config.seed, [0]) if key is None else jnp.asarray(key)[None]
        pairs = Pairs(images, np.array([0]), np.array([1]), stage_i[None], keys, log_prior, geometric, fitted)
        result = self.pipeline(pairs)
        return (result.candidates[0].astype(np.float32), result.scores[0].astype(np.float32),
                result.action[0].astype(np.float32))


def predictable(method: str) -> bool:
    """Whether `Predictor` runs a refine-eval method: every one but the oracle's."""
    from dreamnav_jax.refine.pipeline import parse_method

    return parse_method(method).score != "oracle"


def _refine_result(config, refine_run: Path) -> dict:
    """A refine run's `refine-<split>.json` (its table and its choices). A run without one (refine-eval stopped before
    it wrote it) is {} and said once on stderr, since predict then runs the settings as configured; a damaged one is a
    UserError naming it."""
    path = refine_run / f"refine-{config.split}.json"
    if not path.is_file():
        if path not in _SAID_MISSING:
            _SAID_MISSING.add(path)
            print(f"note: {path} does not exist (refine-eval did not finish): predict uses the run's settings as "
                  "configured, not those it would have chosen on held-out buildings", file=sys.stderr)
        return {}
    result = read_json(path, what="a refine run's result")
    if not isinstance(result, dict):
        raise UserError(f"{path} holds a {type(result).__name__}, not the object refine-eval writes")
    return result


_SAID_MISSING: set = set()


def _table_row(config, refine_run: Path, method: str) -> dict:
    """A method's row of a refine run's labelled table ({} when there is none)."""
    row = _refine_result(config, refine_run).get("table", {})
    row = row.get(f"Stage I + {method}", {}) if isinstance(row, dict) else {}
    return row if isinstance(row, dict) else {}


def _choices(config, refine_run: Path) -> dict:
    """A refine run's choices made on held-out buildings ({} when it recorded none)."""
    choices = _refine_result(config, refine_run).get("choices", {})
    return choices if isinstance(choices, dict) else {}


def best_method(config, refine_run: Path) -> str:
    """A refine run's default method for `predict`: the one refine-eval chose on held-out training buildings
    (`choices.predict_method` of its refine-<split>.json, never the test pairs' table), else (a run made without the
    choice) its first method that `predict` runs (`predictable`)."""
    methods = [m for m in config.methods if predictable(m)]
    if not methods:
        raise UserError(f"the refine run {refine_run} has only oracle methods; name one with --method")
    chosen = _choices(config, refine_run).get("predict_method")
    if isinstance(chosen, dict) and chosen.get("value") in methods:
        return chosen["value"]
    return methods[0]


@functools.lru_cache(maxsize=4)
def _cached_predictor(coarse_run: str, refine_run: str | None, method: str | None, snap: bool) -> Predictor:
    return Predictor(Path(coarse_run), None if refine_run is None else Path(refine_run), method, snap)


def load_predictor(coarse_run=None, refine_run=None, *, method: str | None = None, snap: bool = False) -> Predictor:
    """The runs loaded once (cached per arguments in this process). `coarse_run`: a Stage I run folder (default, with
    `refine_run`: the one the refine run used); `refine_run`: a refine-eval run folder, for Stage II."""
    if coarse_run is None:
        if refine_run is None:
            raise UserError("predict: give a Stage I run (--run) or a refine run (--refine)")
        from dreamnav_jax.refine.refine_eval import RefineEvalConfig

        coarse_run = load_recorded(Path(refine_run), RefineEvalConfig).coarse_workdir
    return _cached_predictor(str(coarse_run), None if refine_run is None else str(refine_run), method, snap)


def predict(src_image, tgt_image, *, coarse_run=None, refine_run=None, method: str | None = None,
            snap: bool = False) -> Prediction:
    """The action that takes the drone from the view `src_image` to the view `tgt_image` (each (H, W[, C]) uint8,
    any size, grey, RGB or RGBA): `Prediction` (action, Stage I's, the snapped and refined ones, Stage II's
    candidates and scores)."""
    return load_predictor(coarse_run, refine_run, method=method, snap=snap)(src_image, tgt_image)


def read_pairs_file(path: Path) -> list[tuple[int, Path, Path]]:
    """The `SRC TGT` lines of a text file as (line number, src, tgt) (blank lines and `#` comments skipped; paths
    relative to the file's folder, no spaces in them, or quoted with double quotes)."""
    import shlex

    try:
        text = Path(path).read_text(encoding="utf-8-sig")  # a byte-order mark is not part of line 1's path
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"pairs file {path} cannot be read ({e})") from None
    pairs = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            fields = shlex.split(line)
        except ValueError as e:
            raise UserError(f"pairs file {path}, line {number}: {e}") from None
        if len(fields) != 2:
            raise UserError(f"pairs file {path}, line {number}: {len(fields)} field(s), not SRC TGT")
        pairs.append((number, *(p if Path(p).is_absolute() else Path(path).parent / p for p in map(Path, fields))))
    if not pairs:
        raise UserError(f"pairs file {path} names no pair (lines of SRC TGT)")
    return pairs


def to_json(prediction: Prediction, *, src: Path | None = None, tgt: Path | None = None,
            sizes: tuple | None = None, predictor: Predictor | None = None) -> dict:
    """The JSON object `dreamnav predict --json` prints."""
    def action(value):
        return None if value is None else {"heading_deg": float(value[0]), "range_m": float(value[1])}

    out = {"action": action(prediction.action), "stage_i": action(prediction.stage_i),
           "snapped": action(prediction.snapped), "refined": action(prediction.refined), "method": prediction.method,
           "candidates": None if prediction.candidates is None else prediction.candidates.tolist(),
           "scores": None if prediction.scores is None else prediction.scores.tolist()}
    if sizes is not None:
        out["images"] = {"source": {"path": str(src), "size_px": list(sizes[0])},
                         "target": {"path": str(tgt), "size_px": list(sizes[1])}}
    if predictor is not None:
        out["runs"] = {"coarse": str(predictor.coarse_run),
                       "feature_size_px": None if predictor.feature_size_px is None else list(predictor.feature_size_px),
                       "refine": None if predictor.refine_run is None else str(predictor.refine_run),
                       "world": None if predictor.method is None else predictor.refine_config.world_workdir}
    return out
