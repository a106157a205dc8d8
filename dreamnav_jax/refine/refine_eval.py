"""Stage I → refine → metrics: the paper's Stage II evaluated, beside Stage I on the same pairs.

    dreamnav refine-eval --config experiments/synth_refine.py [--split test_labelled] [--pairs 64]

On a fixed, seeded subset of a labelled split (the same pairs for every row, none of them an image with itself:
its action (0°, 0 m) comes free and one such pair moves a 64-pair mean by points), it predicts with the Stage I
run, then refines those predictions with each method: a scorer ("imagine", the paper's; "denoise";
"oracle", the synthetic world's true views: the upper bound of a perfect world model) × a candidate set
("grid", the paper's 3×3 offsets; "lattice", the K most likely legal labels under Stage I's prediction;
"hybrid", the lattice plus the geometric baseline's estimate where it verified a homography; "all", every one of the
211 legal labels, for the "warp" scorer only: no learning, no prior; past the paper, from Stage I's distribution over
the labels (`prior`: its lattice head, or a Gaussian around its regression): "top<K>", its K most probable labels,
and "prior<K>", those plus the geometric estimate snapped to the lattice and the warp's best label). The scorer
"prior" picks the candidate the prior likes best; a method ending in ":posterior" picks the least
w · score − log prior, w chosen on `val_pairs` pairs of the training split's held-out buildings. For each row:
the benchmark's metrics (beside Stage I, its prediction snapped to the label lattice, and the geometric
baseline), the selector's accuracy (how often it picked the candidate nearest the truth),
how often the truth was among the candidates, and paired bootstrap intervals of the differences to
Stage I. Writes `<workdir>/refine-<split>.json` and `.txt` (the table), and each row's predictions of the
subset (`predictions-<split>-<row>.npz`, keyed like every predictions file).

On an unlabelled split (the benchmark's masked test) it writes each row's predictions only and, with `pairs=0`
(every pair), each row's submission (`submission-<split>-<row>.zip`, e.g. `-imagine-grid` for the paper's method).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax import config as config_lib
from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.data.images import from_signed_unit
from dreamnav_jax.errors import DataError, UserError, check_fields
from dreamnav_jax.fileio import write_text_atomic
from dreamnav_jax.pairuav import dataset, geometry, metrics, warp
from dreamnav_jax.pairuav.predictions import save_predictions
from dreamnav_jax.refine.inference import (SCORES, grid_candidates, grid_offsets, lattice_candidates, refine,
                                           refine_over_lattice)
from dreamnav_jax.refine.train import WorldTrainConfig

CANDIDATE_SETS = ("grid", "lattice", "hybrid", "all", "prior<K>", "top<K>")
PRIORS = ("auto", "gaussian", "lattice")
# the likelihood weights the posterior rows choose among on held-out pairs (the prior alone is the scorer "prior")
LIKELIHOOD_WEIGHTS = tuple(float(w) for w in np.logspace(-2, 5, 36))


def parse_method(method: str) -> tuple[str, str, int, bool]:
    """(scorer, candidate set, K of a prior<K> set or 0, posterior) of "<scorer>/<candidates>[:posterior]"; the
    scorer "prior" picks the candidate the prior likes best."""
    body, _, selection = method.partition(":")
    score, _, kind = body.partition("/")
    k = 0
    for prefix in ("prior", "top"):
        if kind.startswith(prefix) and kind[len(prefix):].isdigit():
            kind, k = prefix, int(kind[len(prefix):])
    from_prior = kind in ("prior", "top")
    ok = (score in SCORES + ("prior",) and (kind in CANDIDATE_SETS[:4] or (from_prior and 2 <= k <= 209))
          and selection in ("", "posterior") and (score != "prior" or (from_prior and not selection))
          and (from_prior or not selection) and (kind != "all" or score == "warp")
          and not (score == "oracle" and selection))  # the held-out buildings have no scenes to render
    if not ok:
        raise UserError(f"RefineEvalConfig.methods: {method!r} is not <scorer>/<candidates>[:posterior] with a scorer "
                        f"in {SCORES + ('prior',)} and candidates in {CANDIDATE_SETS} (K in 2..209). All 211 labels "
                        "are scored by the warp only (warp/all); the scorer 'prior' and the ':posterior' selection "
                        "take a prior<K> set (Stage I's K most probable labels, the geometric and the warp estimates) "
                        "or a top<K> set (the K most probable labels alone)")
    return score, kind, k, selection == "posterior"


@dataclasses.dataclass(frozen=True)
class RefineEvalConfig:
    name: str
    data_root: str  # the split's; the world model's and Stage I's runs read their images from it too
    world: WorldTrainConfig  # the world model's experiment
    world_workdir: str
    coarse: TrainConfig  # Stage I's experiment
    coarse_workdir: str
    split: str = "test_labelled"  # labelled (metrics); the oracle rows also need the synthetic world's scenes
    pairs: int = 64  # the seeded subset, never a self-pair; 0: every pair, self-pairs included
    seed: int = 0
    methods: tuple = ("imagine/grid", "denoise/grid", "denoise/lattice", "denoise/hybrid", "oracle/grid",
                      "oracle/lattice", "oracle/hybrid")  # scorer/candidates
    ddim_steps: int = 20
    eta: float = 0.0
    denoise_draws: int = 8
    denoise_t_range: tuple = (0.0, 1.0)
    # the denoising scorer past the paper's ε error (`refine`): its space, both directions, pruning in two rounds
    denoise_space: str = "eps"
    bidirectional: bool = False
    prune_keep: int = 0
    prune_draws: int = 0
    lattice_k: int = 9
    # Stage I's distribution over the 211 labels, for the prior<K> candidates and the posterior: "lattice" (the
    # Stage I run's lattice head), "gaussian" (its regression, `geometry.lattice_log_prior` with its validation
    # MAEs), "auto" (the head where the run has one)
    prior: str = "auto"
    val_pairs: int = 48  # held-out training buildings' pairs: where the posterior's weight is chosen
    batch_pairs: int = 8
    bootstrap: int = 2000
    pictures: int = 3  # pairs drawn in refine-<split>.png (from the first "imagine/grid" method, if any)

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        for method in self.methods:
            parse_method(method)
        if self.prior not in PRIORS:
            raise UserError(f"RefineEvalConfig.prior={self.prior!r} is not one of {PRIORS}")
        from dreamnav_jax.refine.inference import DENOISE_SPACES

        if self.denoise_space not in DENOISE_SPACES:
            raise UserError(f"RefineEvalConfig.denoise_space={self.denoise_space!r} is not one of {DENOISE_SPACES}")
        if self.prune_keep < 0 or (self.prune_keep and self.prune_draws < 1):
            raise UserError(f"RefineEvalConfig: prune_keep={self.prune_keep} must be >= 0, and pruning needs "
                            f"prune_draws >= 1 (got {self.prune_draws})")
        if self.pairs < 0 or self.batch_pairs < 1 or self.lattice_k < 2 or self.denoise_draws < 1 or self.val_pairs < 1:
            raise UserError(f"RefineEvalConfig: pairs={self.pairs} must be >= 0, batch_pairs={self.batch_pairs} >= 1, "
                            f"lattice_k={self.lattice_k} >= 2, denoise_draws={self.denoise_draws} >= 1, "
                            f"val_pairs={self.val_pairs} >= 1")


def candidate_set(kind: str, coarse: np.ndarray, *, lattice_k: int, sigmas: tuple[float, float] | None,
                  geometric: np.ndarray | None = None, fitted: np.ndarray | None = None) -> np.ndarray:
    """Candidates (N, K, 2) of `kind` for Stage I's predictions (N, 2). "hybrid": the lattice's best K − 1 and,
    where the geometric baseline verified a homography (`fitted`), its estimate (else the lattice's K-th)."""
    if kind == "grid":
        return np.asarray(grid_candidates(coarse, grid_offsets()))
    if kind == "all":
        return np.broadcast_to(warp.lattice_labels(), (len(coarse),) + warp.lattice_labels().shape)
    lattice = np.asarray(lattice_candidates(coarse, lattice_k, heading_sigma_deg=sigmas[0], range_sigma_m=sigmas[1]))
    if kind == "lattice":
        return lattice
    out = lattice.copy()
    out[fitted, -1] = np.asarray(grid_candidates(geometric[fitted], np.zeros((1, 2))))[:, 0]  # wrapped, clipped
    return out


@functools.lru_cache(maxsize=16)
def compiled_refine(score: str, steps: int, eta: float, draws: int, t_range: tuple, return_images: bool,
                    hfov_deg: float = geometry.HFOV_DEG, every_label: bool = False, space: str = "eps",
                    bidirectional: bool = False, prune_keep: int = 0, prune_draws: int = 0):
    """`refine` jitted for (params, src, tgt, candidates, key, views, log_prior=None, likelihood_weight=1.0), one
    compiled function per setting, shared by refine-eval, servo and predict (so the demo compiles each scorer once).
    `every_label` (score "warp"): `refine_over_lattice`, the candidates' values ignored (they are the 211 labels)."""
    if every_label:
        return jax.jit(lambda params, src, tgt, candidates, key, views, log_prior=None, likelihood_weight=1.0:
                       refine_over_lattice(src, tgt, hfov_deg=hfov_deg))
    return jax.jit(lambda params, src, tgt, candidates, key, views, log_prior=None, likelihood_weight=1.0: refine(
        params, src, tgt, candidates=candidates, key=key, score=score, steps=steps, eta=eta, draws=draws,
        t_range=t_range, views=views, return_images=return_images, hfov_deg=hfov_deg, log_prior=log_prior,
        likelihood_weight=likelihood_weight, space=space, bidirectional=bidirectional, prune_keep=prune_keep,
        prune_draws=prune_draws))


def _paired_interval(a: np.ndarray, b: np.ndarray, rng: np.random.Generator, resamples: int) -> list[float]:
    """95 % bootstrap interval over pairs of mean(a − b)."""
    diff = a - b
    means = diff[rng.integers(0, len(diff), (resamples, len(diff)))].mean(axis=1)
    return [float(v) for v in np.percentile(means, [2.5, 97.5])]


def per_pair_errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    angle_rel, distance_rel = metrics.relative_errors(pred, gt)
    return {"mae_heading_deg": metrics.heading_error_deg(pred[:, 0], gt[:, 0]),
            "mae_range_m": np.abs(pred[:, 1] - gt[:, 1]),
            "sr_polar": (metrics.polar_error_m(pred, gt) < metrics.SUCCESS_RADIUS_M).astype(np.float64),
            "challenge_score": (angle_rel + distance_rel) / 2}


@dataclasses.dataclass
class PairSet:
    """What refine-eval knows of a set of pairs before Stage II: rows of a split's index, their images at the world
    model's size (I, S, S, 3), labels (N, 2) and source frames (N,) (None unlabelled), Stage I's predictions (N, 2),
    its distribution over the 211 labels (N, 211), the geometric baseline's estimates (N, 2) and where it verified a
    homography (N,), and (filled on first use) the warp's best label over all 211 (N, 2)."""

    name: str  # the split's name, or refine.evaluate.HELDOUT
    index: dataset.PairIndex
    rows: np.ndarray
    images: np.ndarray
    gt: np.ndarray | None
    source_frame: np.ndarray | None
    coarse: np.ndarray
    log_prior: np.ndarray
    geometric: np.ndarray
    fitted: np.ndarray
    warp_best: np.ndarray | None = None
    warp_seconds_per_pair: float = 0.0  # what finding `warp_best` cost, part of every prior<K> row's cost

    def __len__(self) -> int:
        return len(self.rows)


def stage_one_log_prior(kind: str, fns, params, source, rows, batch_size: int, coarse: np.ndarray,
                        sigmas: tuple[float, float]) -> np.ndarray:
    """Stage I's log-probabilities (N, 211) over `geometry.legal_step_differences`: its lattice head's ("lattice"),
    or a Gaussian around its regression with the validation MAEs as sigmas ("gaussian")."""
    from dreamnav_jax.coarse.train import lattice_rows

    if kind == "lattice":
        return lattice_rows(fns, params, source, rows, batch_size).astype(np.float32)
    return np.asarray(geometry.lattice_log_prior(coarse[:, 0], coarse[:, 1], heading_sigma_deg=sigmas[0],
                                                 range_sigma_m=sigmas[1]), np.float32)


def top_candidates(log_prior: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The top<K> set: per pair, the K labels of highest prior, best first (ties in label order): (candidates
    (N, K, 2), their log prior (N, K)) of log-probabilities (N, 211) over `geometry.legal_step_differences`."""
    order = np.argsort(-log_prior, axis=1, kind="stable")[:, :k]
    return warp.lattice_labels()[order], np.take_along_axis(log_prior, order, axis=1)


def select(scores: np.ndarray, log_prior: np.ndarray | None = None, likelihood_weight: float = 1.0) -> np.ndarray:
    """The chosen candidate's index (N,) of scores (N, K): the least score, or with a log prior (N, K) the least
    `posterior_objective` (numpy's, as `refine` computes it in JAX)."""
    if log_prior is None:
        return np.argmin(scores, axis=1)
    return np.argmin(np.where(np.isinf(scores), np.inf, likelihood_weight * scores - log_prior), axis=1)


def prior_candidates(log_prior: np.ndarray, k: int, *, geometric: np.ndarray, fitted: np.ndarray,
                     warp_best: np.ndarray, sigmas: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The prior<K> set: per pair, the K labels of highest prior, then the geometric baseline's estimate snapped to the
    lattice where it verified a homography (else the prior's (K+1)-th), then the warp's best label over all 211:
    (candidates (N, K + 2, 2), their log prior (N, K + 2)). Every candidate is a legal label."""
    labels = warp.lattice_labels()
    order = np.argsort(-log_prior, axis=1, kind="stable")
    snapped = np.stack(geometry.snap_to_lattice(geometric[:, 0], geometric[:, 1], heading_sigma_deg=sigmas[0],
                                                range_sigma_m=sigmas[1]), axis=1)
    geometric_label = np.where(fitted, geometry.label_index(snapped[:, 0], snapped[:, 1]), -1)
    geometric_label = np.where(geometric_label >= 0, geometric_label, order[:, k])
    warp_label = np.asarray(geometry.label_index(warp_best[:, 0], warp_best[:, 1]))
    warp_label = np.where(warp_label >= 0, warp_label, order[:, min(k + 1, 210)])
    chosen = np.concatenate([order[:, :k], geometric_label[:, None], warp_label[:, None]], axis=1)
    return labels[chosen], np.take_along_axis(log_prior, chosen, axis=1)


def choose_likelihood_weight(scores: np.ndarray, log_prior: np.ndarray, candidates: np.ndarray, gt: np.ndarray,
                             weights=LIKELIHOOD_WEIGHTS) -> tuple[float, dict]:
    """The weight w of the posterior `w · score − log prior` (`refine.inference.posterior_objective`) that does best on
    labelled pairs (held-out training buildings, never the test pairs): the most successes (SR polar), then the least
    mean polar error. scores, log_prior (N, K), candidates (N, K, 2), gt (N, 2). Returns (w, {"sr_polar",
    "mean_polar_error_m", "selector_accuracy"} of the pairs at w)."""
    errors = metrics.polar_error_m(candidates.reshape(-1, 2), np.repeat(gt, candidates.shape[1], axis=0))
    errors = errors.reshape(candidates.shape[:2])
    results = []
    for w in weights:
        picked = errors[np.arange(len(gt)), select(scores, log_prior, w)]
        stats = {"sr_polar": float(np.mean(picked < metrics.SUCCESS_RADIUS_M)),
                 "mean_polar_error_m": float(np.mean(picked)),
                 "selector_accuracy": float(np.mean(np.isclose(picked, errors.min(axis=1), atol=1e-3)))}
        results.append(((stats["sr_polar"], -round(stats["mean_polar_error_m"], 6)), float(w), stats))
    best_key = max(key for key, _, _ in results)
    tied = [(w, stats) for key, w, stats in results if key == best_key]
    # a few held-out pairs leave a range of weights equally good: its middle (in log terms), not an end of it
    return tied[len(tied) // 2]


def refine_eval(config: RefineEvalConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """The table of Stage I and each refinement method on the config's subset (see the module): what
    `refine-<split>.json` holds, and "predictions" {row name: (N, 2)} on the subset's rows."""
    from dreamnav_jax.coarse import homography
    from dreamnav_jax.coarse.evaluate import snap_predictions
    from dreamnav_jax.coarse.train import load_data, load_trained, predict_rows
    from dreamnav_jax.data import loader
    from dreamnav_jax.data.images import image_cache
    from dreamnav_jax.refine.evaluate import HELDOUT
    from dreamnav_jax.refine.inference import load_world_params
    from dreamnav_jax.training import last_validation

    workdir = Path(workdir)
    world_config = dataclasses.replace(config.world, data_root=config.data_root,
                                       vae=dataclasses.replace(config.world.vae, data_root=config.data_root))
    parsed = {m: parse_method(m) for m in config.methods}
    learned = any(score not in ("warp", "prior") for score, *_ in parsed.values())
    world_params = load_world_params(world_config, config.world_workdir) if learned else None
    index = dataset.load_index(config.data_root, config.split, progress=progress)
    # a sample leaves out the self-pairs (an image with itself, action (0°, 0 m) for free); the whole split keeps them
    rows = (np.arange(len(index)) if config.pairs == 0 else dataset.sample_moving_pairs(index, config.pairs, config.seed))
    n = len(rows)
    self_pairs = int(np.sum(index.image_a[rows] == index.image_b[rows]))
    try:
        gt_all, source_frame_all = dataset.load_labels(index)
        gt, source_frame = gt_all[rows], source_frame_all[rows]
    except DataError:  # a benchmark test split: predictions (and a submission) only
        gt, source_frame = None, None
    subset = index.select(rows)

    # Stage I on the subset, with its own image size and features
    coarse_config = dataclasses.replace(config.coarse, data_root=config.data_root)
    data = load_data(coarse_config, progress=progress, split=config.split, features=True)
    fns, coarse_params = load_trained(coarse_config, config.coarse_workdir, data.feature_size_px)
    validation = last_validation(config.coarse_workdir)
    sigmas = (float(validation["mae_heading_deg"]), float(validation["mae_range_m"]))
    prior_kind = config.prior if config.prior != "auto" else ("lattice" if fns.lattice_logprobs else "gaussian")
    if prior_kind == "lattice" and fns.lattice_logprobs is None:
        raise UserError(f"RefineEvalConfig.prior='lattice', but the Stage I run {config.coarse_workdir} has no lattice "
                        "head (CoarseConfig.lattice_weight = 0): use prior='gaussian' or 'auto'")

    def pair_set(name, loaded, data_index, pair_rows, labels, frames):
        features = loaded.features  # the split's whole feature table, shared by its sub-indices
        source = loader.PairSource(data_index, loaded.images, features)
        coarse = predict_rows(fns, coarse_params, source, pair_rows, coarse_config.batch_size).astype(np.float32)
        log_prior = stage_one_log_prior(prior_kind, fns, coarse_params, source, pair_rows, coarse_config.batch_size,
                                        coarse, sigmas)
        geometric, fitted = homography.predict_pairs(data_index, features, coarse_config.coarse.cues, pair_rows,
                                                     progress=progress)
        return PairSet(name, data_index, pair_rows, image_cache(data_index, world_config.image_px, progress=progress),
                       labels, frames, coarse, log_prior, geometric.astype(np.float32), fitted)

    test = pair_set(config.split, data, data.index, rows, gt, source_frame)
    needs_val = any(posterior for *_, posterior in parsed.values())
    val = None
    if needs_val:  # the posterior's weight is chosen on the held-out training buildings
        val_data = load_data(coarse_config, progress=progress, features=True)
        val_rows = dataset.sample_moving_pairs(val_data.val, config.val_pairs, config.seed + 2)
        val_gt = np.stack([val_data.val.heading_deg[val_rows], val_data.val.range_m[val_rows]], 1)
        val = pair_set(HELDOUT, val_data, val_data.val, val_rows, val_gt, val_data.val.frame_a[val_rows])

    render_px = int(np.asarray(dataset.load_image(index.image_path(int(index.image_a[0])))).shape[0])
    scenes = (Path(config.data_root) / f"{config.split}{dataset.TOUR_SUFFIX}" / index.buildings[index.building[rows[0]]]
              / "scene.json").is_file()
    methods = [m for m in config.methods if (scenes and gt is not None) or not m.startswith("oracle/")]
    skipped = sorted(set(config.methods) - set(methods))
    if skipped:
        print(f"no scene files or labels in {config.split}: skipping {', '.join(skipped)} (the oracle needs the "
              "synthetic world)")

    predictions = {"Stage I": test.coarse, "Stage I + snap": snap_predictions(test.coarse, validation),
                   "geometric": test.geometric}
    if prior_kind == "lattice":
        predictions["Stage I lattice head"] = warp.lattice_labels()[np.argmax(test.log_prior, axis=1)]
    extra: dict[str, dict] = {}
    shown: list[dict] = []
    drawn = next((m for m in methods if m == "imagine/grid"), None) if config.pictures and gt is not None else None
    context = _Context(config, world_config, world_params, render_px, scenes, sigmas, progress)
    for method in methods:
        score, kind, k, posterior = parsed[method]
        result = context.score(test, score, kind, k, pictures=shown if method == drawn else None)
        chosen_index = result["index"]
        name = f"Stage I + {method}"
        extra[name] = {"seconds_per_pair": result["seconds_per_pair"]}
        if posterior:
            on_val = context.score(val, score, kind, k)
            weight, val_stats = choose_likelihood_weight(on_val["scores"], on_val["log_prior"], on_val["candidates"],
                                                         val.gt)
            chosen_index = select(result["scores"], result["log_prior"], weight)
            extra[name].update(likelihood_weight=weight, val_pairs=len(val), **{f"val_{k_}": v for k_, v in
                                                                                 val_stats.items()})
        candidates = result["candidates"]
        chosen = candidates[np.arange(n), chosen_index].astype(np.float32)
        if kind != "all":  # a NaN Stage I action stays NaN, as `refine` gives it
            chosen = np.where(np.isfinite(test.coarse).all(axis=1, keepdims=True), chosen, np.nan)
        predictions[name] = chosen
        if gt is not None:
            errors = metrics.polar_error_m(candidates.reshape(-1, 2), np.repeat(gt, candidates.shape[1], axis=0))
            errors = errors.reshape(n, -1)
            picked = metrics.polar_error_m(chosen, gt)
            extra[name].update(selector_accuracy=float(np.mean(np.isclose(picked, errors.min(axis=1), atol=1e-3))),
                               truth_in_candidates=float(np.mean(errors.min(axis=1) < 1e-3)),
                               candidates=int(candidates.shape[1]))
    workdir.mkdir(parents=True, exist_ok=True)
    config_lib.write_record(workdir, config)  # so that `refine-eval --workdir` alone can run it again
    if gt is None:
        return _write_unlabelled(config, workdir, index, subset, predictions, extra)

    rng = np.random.default_rng(config.seed + 1)
    base = per_pair_errors(test.coarse, gt)
    table = {}
    for name, pred in predictions.items():
        row = metrics.summarize(pred, gt, source_frame)
        row.update(extra.get(name, {}))
        if name != "Stage I":
            ours = per_pair_errors(pred, gt)
            row["vs_stage1_95"] = {k: _paired_interval(ours[k], base[k], rng, config.bootstrap) for k in base}
        table[name] = row
        save_predictions(workdir / f"predictions-{config.split}-{_slug(name)}.npz", subset, pred[:, 0], pred[:, 1])
    prior_summary = {config.split: metrics.lattice_summary(test.log_prior, gt)}
    if val is not None:
        prior_summary[HELDOUT] = metrics.lattice_summary(val.log_prior, val.gt)
    result = {"split": config.split, "pairs": int(n), "self_pairs": self_pairs, "rows": [int(r) for r in rows], "lattice_sigmas": list(sigmas),
              "geometric_fitted": float(np.mean(test.fitted)), "ddim_steps": config.ddim_steps,
              "denoise_draws": config.denoise_draws, "prior": prior_kind, "prior_summary": prior_summary,
              "table": table}
    text = format_report(result)
    write_text_atomic(workdir / f"refine-{config.split}.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(workdir / f"refine-{config.split}.txt", text + "\n")
    print(text)
    if shown:
        plot_refine(shown, workdir / f"refine-{config.split}.png")
        print(f"wrote {workdir}/refine-{config.split}.json, .txt, .png and the rows' predictions")
    return {**result, "predictions": predictions}


class _Context:
    """Scores a pair set's candidates with one scorer, batch by batch, one compiled function per setting; the
    scores of a (pair set, scorer, candidates) are kept, so a posterior row reuses its likelihood row's."""

    def __init__(self, config: RefineEvalConfig, world_config, world_params, render_px: int, scenes: bool,
                 sigmas: tuple[float, float], progress: bool):
        self.config, self.world_config, self.world_params = config, world_config, world_params
        self.render_px, self.scenes, self.sigmas, self.progress = render_px, scenes, sigmas, progress
        self._kept: dict = {}

    def candidates(self, pairs: PairSet, kind: str, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        if kind == "top":
            return top_candidates(pairs.log_prior, k)
        if kind == "prior":
            if pairs.warp_best is None:
                every = self.score(pairs, "warp", "all", 0)
                pairs.warp_best, pairs.warp_seconds_per_pair = every["chosen"], every["seconds_per_pair"]
            return prior_candidates(pairs.log_prior, k, geometric=pairs.geometric, fitted=pairs.fitted,
                                    warp_best=pairs.warp_best, sigmas=self.sigmas)
        return candidate_set(kind, pairs.coarse, lattice_k=self.config.lattice_k, sigmas=self.sigmas,
                             geometric=pairs.geometric, fitted=pairs.fitted), None

    def score(self, pairs: PairSet, score: str, kind: str, k: int, pictures: list | None = None) -> dict:
        """{"candidates" (N, K, 2), "log_prior" (N, K) or None, "scores" (N, K), "index" (N,) of the least score
        (the prior's best for the scorer "prior"), "chosen" (N, 2), "seconds_per_pair"}."""
        from tqdm.auto import tqdm

        from dreamnav_jax.refine.evaluate import true_views

        key_ = (pairs.name, score, kind, k)
        if key_ in self._kept and pictures is None:
            return self._kept[key_]
        config, index, n = self.config, pairs.index, len(pairs)
        candidates, log_prior = self.candidates(pairs, kind, k)
        if score == "prior":
            best = np.argmax(log_prior, axis=1)
            out = {"candidates": candidates, "log_prior": log_prior, "scores": -log_prior, "index": best,
                   "chosen": candidates[np.arange(n), best],
                   "seconds_per_pair": pairs.warp_seconds_per_pair if kind == "prior" else 0.0}
            self._kept[key_] = out
            return out
        run = compiled_refine(score, config.ddim_steps, config.eta, config.denoise_draws, tuple(config.denoise_t_range),
                              pictures is not None, self.world_config.world.warp_hfov_deg, kind == "all",
                              config.denoise_space, config.bidirectional, config.prune_keep, config.prune_draws)
        scores = np.zeros(candidates.shape[:2] if kind != "all" else (n, 211), np.float32)
        best = np.zeros(n, np.int64)
        seconds = 0.0  # refine calls and (oracle) renders, not the compilation
        batches = tqdm(range(0, n, config.batch_pairs), desc=f"refine {score}/{kind}{k or ''} on {pairs.name}",
                       disable=not self.progress, leave=False)
        for number, start in enumerate(batches):
            started = time.perf_counter()
            batch = np.arange(start, min(start + config.batch_pairs, n))
            pad = np.concatenate([batch, np.full(config.batch_pairs - len(batch), batch[-1])])  # one compiled shape
            a, b = index.image_a[pairs.rows[pad]], index.image_b[pairs.rows[pad]]
            views = None
            if score == "oracle":
                views = jnp.asarray(np.stack([true_views(
                    Path(config.data_root), config.split, index.buildings[index.building[pairs.rows[i]]],
                    int(pairs.source_frame[i]), candidates[i], self.render_px, self.world_config.image_px)
                    for i in pad]))
            key = jax.random.fold_in(jax.random.key(config.seed), start)
            args = (self.world_params, jnp.asarray(pairs.images[a]), jnp.asarray(pairs.images[b]),
                    jnp.asarray(candidates[pad]), key, views)
            if number == 0:  # compile on the first batch, outside the timing
                prepared = time.perf_counter() - started
                jax.block_until_ready(run(*args))
                started = time.perf_counter() - prepared
            result = run(*args)
            scores[batch] = np.asarray(result.scores)[: len(batch)]
            best[batch] = np.asarray(result.index)[: len(batch)]
            seconds += time.perf_counter() - started
            for j, i in enumerate(batch):
                if pictures is not None and len(pictures) < config.pictures:
                    building = index.buildings[index.building[pairs.rows[i]]]
                    pictures.append({
                        "source": np.asarray(pairs.images[a[j]]), "target": np.asarray(pairs.images[b[j]]),
                        "views": np.asarray(from_signed_unit(result.images[j])), "scores": np.asarray(result.scores[j]),
                        "candidates": candidates[i], "chosen": int(result.index[j]), "label": pairs.gt[i],
                        "rendered": true_views(Path(config.data_root), config.split, building,
                                               int(pairs.source_frame[i]), candidates[i], self.render_px,
                                               self.world_config.image_px) if self.scenes else None,
                        "title": f"{building} frame {int(pairs.source_frame[i])}"})
        if kind == "all":
            candidates = np.broadcast_to(warp.lattice_labels(), (n, 211, 2))
        seconds_per_pair = seconds / max(n, 1) + (pairs.warp_seconds_per_pair if kind == "prior" else 0.0)
        out = {"candidates": candidates, "log_prior": log_prior, "scores": scores, "index": best,
               "chosen": candidates[np.arange(n), best], "seconds_per_pair": seconds_per_pair}
        self._kept[key_] = out
        return out


def _write_unlabelled(config: RefineEvalConfig, workdir: Path, index, subset, predictions: dict, extra: dict) -> dict:
    """An unlabelled split (the benchmark's test): each row's predictions and, when the subset is the whole split,
    its submission zip (`submission-<split>-<row>.zip`, the split's order)."""
    from dreamnav_jax.pairuav import submit

    whole = len(subset) == len(index)
    for name, pred in predictions.items():
        stem = f"{config.split}-{_slug(name)}"
        save_predictions(workdir / f"predictions-{stem}.npz", subset, pred[:, 0], pred[:, 1])
        if whole:
            submit.write_submission(workdir / f"submission-{stem}.zip", pred[:, 0], pred[:, 1])
    result = {"split": config.split, "pairs": len(subset), "labelled": False,
              "seconds_per_pair": {name: e["seconds_per_pair"] for name, e in extra.items()}}
    write_text_atomic(workdir / f"refine-{config.split}.json", json.dumps(result, indent=2) + "\n")
    print(f"{config.split} is unlabelled: wrote each row's predictions-{config.split}-<row>.npz in {workdir}"
          + (f" and its submission-{config.split}-<row>.zip ({len(subset)} lines)" if whole else
             f" ({len(subset)} of {len(index)} pairs: pairs=0 refines them all and writes the submissions)"))
    return {**result, "predictions": predictions}


def plot_refine(shown: list[dict], path: Path) -> None:
    """The paper's 3×3 figure, per pair: source and target; the nine imagined views with their candidate
    actions and scores, the chosen one framed in red and the one nearest the truth in green (gold: both); the
    true renders at the nine actions beside them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dreamnav_jax.fileio import atomic_path

    fig, axes = plt.subplots(len(shown) * 3, 8, figsize=(16, 6.6 * len(shown)), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for p, item in enumerate(shown):
        top = 3 * p
        truth = np.asarray(item["label"], np.float32)
        nearest = int(np.argmin(metrics.polar_error_m(item["candidates"], np.broadcast_to(truth, item["candidates"].shape))))
        axes[top, 0].imshow(item["source"])
        axes[top, 0].set_title(f"{item['title']}: source", fontsize=9)
        axes[top, 1].imshow(item["target"])
        axes[top, 1].set_title(f"target (truth {truth[0]:.0f} deg, {truth[1]:.1f} m)", fontsize=9)
        for c in range(9):
            r, col = divmod(c, 3)
            h, rng = item["candidates"][c]
            ax = axes[top + r, 2 + col]
            ax.imshow(np.asarray(item["views"][c]).astype(np.uint8))
            ax.set_title(f"{h:.0f} deg {rng:.1f} m\nMSE {item['scores'][c]:.4f}", fontsize=7)
            frames = (("gold", item["chosen"]),) if item["chosen"] == nearest else (("red", item["chosen"]),
                                                                                      ("lime", nearest))
            for colour, which in frames:
                if c == which:
                    ax.axis("on")
                    ax.set_xticks([])
                    ax.set_yticks([])
                    for spine in ax.spines.values():
                        spine.set_edgecolor(colour)
                        spine.set_linewidth(3)
            if item["rendered"] is not None:
                axes[top + r, 5 + col].imshow(item["rendered"][c])
                axes[top + r, 5 + col].set_title(f"true {h:.0f} deg {rng:.1f} m", fontsize=7)
    fig.suptitle("imagined views of the 3x3 grid (red: chosen, lowest MSE to the target; green: nearest the truth; "
                 "gold: both) and the true renders", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.3 / (6.6 * len(shown))))  # room for the title
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=72)
    plt.close(fig)


def _slug(name: str) -> str:
    return name.lower().replace("stage i + ", "").replace("stage i", "stage1").replace("/", "-").replace(" ", "_")


def format_report(result: dict) -> str:
    table = result["table"]
    kept = (f"{result['self_pairs']} of them self-pairs" if result.get("self_pairs") else "no self-pair")
    lines = [f"refine on {result['pairs']} seeded pairs of {result['split']} ({kept}; the same pairs for every row; DDIM "
             f"{result['ddim_steps']} steps, {result['denoise_draws']} denoising draws; lattice sigmas "
             f"{result['lattice_sigmas'][0]:.1f} deg, {result['lattice_sigmas'][1]:.1f} m; geometric fit on "
             f"{result['geometric_fitted']:.0%} of the pairs)",
             metrics.metrics_table(table), "",
             f"{'':34s} {'selector acc':>12s} {'truth in set':>12s} {'K':>4s} {'s/pair':>7s}   "
             "95 % interval of the change vs Stage I: MAE_H (deg), MAE_R (m), SR polar (points)"]
    for name, row in table.items():
        if "selector_accuracy" not in row:
            continue
        ci = row["vs_stage1_95"]
        line = (f"{name:34s} {row['selector_accuracy']:12.1%} {row['truth_in_candidates']:12.1%} "
                f"{row.get('candidates', 0):4d} {row['seconds_per_pair']:7.2f}   "
                f"[{ci['mae_heading_deg'][0]:+.1f}, {ci['mae_heading_deg'][1]:+.1f}]"
                f"  [{ci['mae_range_m'][0]:+.1f}, {ci['mae_range_m'][1]:+.1f}]"
                f"  [{100 * ci['sr_polar'][0]:+.1f}, {100 * ci['sr_polar'][1]:+.1f}]")
        if "likelihood_weight" in row:
            line += (f"   weight {row['likelihood_weight']:.3g} (on {row['val_pairs']} held-out pairs: SR polar "
                     f"{row['val_sr_polar']:.1%}, selector {row['val_selector_accuracy']:.1%})")
        lines.append(line)
    for split, summary in result.get("prior_summary", {}).items():
        if summary.get("lattice_n"):
            lines.append(f"Stage I's prior ({result.get('prior')}) on {split}: truth in the top 1 / 9 / 27 / 54 "
                         f"{summary['lattice_top1']:.1%} / {summary['lattice_top9']:.1%} / "
                         f"{summary['lattice_top27']:.1%} / {summary['lattice_top54']:.1%}, NLL "
                         f"{summary['lattice_nll']:.2f}, ECE {summary['lattice_ece']:.3f} ({summary['lattice_n']} pairs)")
    return "\n".join(lines)
