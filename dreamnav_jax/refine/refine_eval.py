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
import json
from pathlib import Path

import numpy as np

from dreamnav_jax import config as config_lib
from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.data.images import from_signed_unit
from dreamnav_jax.errors import DataError, UserError, check_fields
from dreamnav_jax.fileio import write_text_atomic
from dreamnav_jax.pairuav import dataset, metrics
from dreamnav_jax.pairuav.predictions import save_predictions
from dreamnav_jax.pairuav.warp import lattice_labels
from dreamnav_jax.refine.pipeline import (
    PRIORS,
    Pairs,
    Pipeline,
    Plan,
    Refined,
    ScorerSettings,
    choose_likelihood_weight,
    gaussian_log_prior,
    pair_keys,
    parse_method,
    resolve_prior,
)
from dreamnav_jax.refine.train import WorldTrainConfig
from dreamnav_jax.refine.verifier import VerifierConfig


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
    # score every method `predict` can run on those pairs too, and record the best as predict's default method, and
    # the best K of each scorer's top<K> rows (the test pairs only score: `choices` in refine-<split>.json)
    choose_on_heldout: bool = True
    # scorer settings chosen on those pairs before any row runs, one field after another: ((field, (option, ...)),
    # ...), e.g. (("denoise_space", ("eps", "x0")), ("denoise_t_range", ((0.0, 1.0), (0.2, 0.8)))). Each option is
    # tried on the first denoising method's candidates, picked by the score alone; the best (most successes, then the
    # least mean polar error) is every row's setting, and `choices` records each option's figures
    choose_settings: tuple = ()
    batch_pairs: int = 8
    bootstrap: int = 2000
    pictures: int = 3  # pairs drawn in refine-<split>.png (from the first "imagine/grid" method, if any)
    # the learned verifier's run, for the "verify/..." methods (`refine.verifier`); its image size is the world model's
    verifier: VerifierConfig | None = None
    verifier_workdir: str = ""

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        for method in self.methods:
            try:
                parse_method(method)
            except UserError as e:
                raise UserError(f"RefineEvalConfig.methods: {e}") from None
        if self.prior not in PRIORS:
            raise UserError(f"RefineEvalConfig.prior={self.prior!r} is not one of {PRIORS}")
        ScorerSettings.of(self).check("RefineEvalConfig")
        names = {f.name for f in dataclasses.fields(ScorerSettings)}
        for item in self.choose_settings:
            field, options = item if isinstance(item, (tuple, list)) and len(item) == 2 else (None, ())
            if field not in names or not isinstance(options, (tuple, list)) or not options:
                raise UserError(f"RefineEvalConfig.choose_settings: {item!r} is not (field, (option, ...)) with a "
                                f"field in {sorted(names)} and at least one option")
            for option in options:
                dataclasses.replace(ScorerSettings.of(self), **{field: option}).check(
                    f"RefineEvalConfig.choose_settings {field}")
        if any(parse_method(m).score == "verify" for m in self.methods) and (self.verifier is None
                                                                              or not self.verifier_workdir):
            raise UserError("RefineEvalConfig: a 'verify/...' method needs the verifier's run (verifier and "
                            "verifier_workdir)")
        if self.pairs < 0 or self.batch_pairs < 1 or self.lattice_k < 2 or self.val_pairs < 1:
            raise UserError(f"RefineEvalConfig: pairs={self.pairs} must be >= 0, batch_pairs={self.batch_pairs} >= 1, "
                            f"lattice_k={self.lattice_k} >= 2, val_pairs={self.val_pairs} >= 1")


def best_on_heldout(figures: dict) -> str:
    """The key of `figures` ({option: {"sr_polar", "mean_polar_error_m", ...}}, held-out figures) with the most
    successes, then the least mean polar error: how every choice on held-out buildings is made."""
    return max(figures, key=lambda k: (figures[k]["sr_polar"], -figures[k]["mean_polar_error_m"]))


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
    """A set of pairs as refine-eval knows them before Stage II: rows of a split's index, their labels (N, 2) and
    source frames (N,) (None unlabelled), and what the pipeline is given (`Pairs`: the images at the world model's
    size, Stage I's predictions and distribution over the labels, the geometric estimates, a key per row)."""

    name: str  # the split's name, or refine.evaluate.HELDOUT
    index: dataset.PairIndex
    rows: np.ndarray
    gt: np.ndarray | None
    source_frame: np.ndarray | None
    pairs: Pairs

    def __len__(self) -> int:
        return len(self.rows)


def stage_one_log_prior(kind: str, fns, params, source, rows, batch_size: int, coarse: np.ndarray,
                        sigmas: tuple[float, float]) -> np.ndarray:
    """Stage I's log-probabilities (N, 211) over `geometry.legal_step_differences` of a split's rows: its lattice
    head's ("lattice"), or a Gaussian around its regression with the validation MAEs as sigmas ("gaussian",
    `pipeline.gaussian_log_prior`)."""
    from dreamnav_jax.coarse.train import lattice_rows

    if kind == "lattice":
        return lattice_rows(fns, params, source, rows, batch_size).astype(np.float32)
    return gaussian_log_prior(coarse, sigmas)


def refine_eval(config: RefineEvalConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """The table of Stage I and each refinement method on the config's subset (see the module): what
    `refine-<split>.json` holds, "predictions" {row name: (N, 2)} on the subset's rows and "refined" {row name:
    `pipeline.Refined`} (each refined row's candidates, scores and picks)."""
    from dreamnav_jax.coarse import homography
    from dreamnav_jax.coarse.evaluate import snap_predictions
    from dreamnav_jax.coarse.train import load_data, load_trained, predict_rows
    from dreamnav_jax.data import loader
    from dreamnav_jax.data.images import image_cache
    from dreamnav_jax.refine.evaluate import HELDOUT, true_views
    from dreamnav_jax.refine.inference import load_world_params
    from dreamnav_jax.training import last_validation

    workdir = Path(workdir)
    from dreamnav_jax.data.fov import camera_hfov, check_camera, with_fitted_camera

    world_config = with_fitted_camera(dataclasses.replace(
        config.world, data_root=config.data_root, vae=dataclasses.replace(config.world.vae, data_root=config.data_root)))
    hfov_deg = camera_hfov(world_config)  # the warp scorers' and the geometric baseline's: the world model's, or fitted

    if world_config.world.warp_hfov_deg is not None:
        check_camera(config.data_root, hfov_deg, f"the world model of {config.world_workdir}")
    parsed = {m: parse_method(m) for m in config.methods}
    needs_world = any(m.needs_world for m in parsed.values())
    world_params = load_world_params(world_config, config.world_workdir) if needs_world else None
    verifier_params = None
    if any(m.score == "verify" for m in parsed.values()):
        from dreamnav_jax.refine.verifier import load_verifier

        verifier_config = dataclasses.replace(config.verifier, data_root=config.data_root)
        verifier_params, verifier_hfov = load_verifier(verifier_config, config.verifier_workdir)
        check_camera(config.data_root, verifier_hfov, f"the verifier of {config.verifier_workdir}")
        if verifier_params.image_px != world_config.image_px:
            raise UserError(f"the verifier of {config.verifier_workdir} reads {verifier_params.image_px} px images, "
                            f"the world model's pairs are {world_config.image_px} px: train it at that size")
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
    prior_kind = resolve_prior(config.prior, fns.lattice_logprobs is not None, "RefineEvalConfig")
    render_px = int(np.asarray(dataset.load_image(index.image_path(int(index.image_a[0])))).shape[0])
    tour = Path(config.data_root) / f"{config.split}{dataset.TOUR_SUFFIX}"
    scene_files = [tour / index.buildings[b] / "scene.json" for b in np.unique(index.building[rows])]
    missing = [str(path) for path in scene_files if not path.is_file()]
    scenes = not missing  # every building's (the oracle renders each pair's own), or none: a real split
    if missing and len(missing) < len(scene_files):
        raise UserError(f"{config.split}: {len(missing)} of the {len(scene_files)} buildings of the subset have no scene "
                        f"file ({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}), the others have one: "
                        "a synthetic split with some scenes lost; render it again (dreamnav synth)")

    def pair_set(name, loaded, data_index, pair_rows, labels, frames):
        features = loaded.features  # the split's whole feature table, shared by its sub-indices
        source = loader.PairSource(data_index, loaded.images, features)
        coarse = predict_rows(fns, coarse_params, source, pair_rows, coarse_config.batch_size).astype(np.float32)
        log_prior = stage_one_log_prior(prior_kind, fns, coarse_params, source, pair_rows, coarse_config.batch_size,
                                        coarse, sigmas)
        geometric, fitted = homography.predict_pairs(data_index, features, coarse_config.coarse.cues, pair_rows,
                                                     hfov_deg=hfov_deg, progress=progress)

        def views(i, candidates):  # the oracle's: the synthetic world's true views at the candidates
            building = data_index.buildings[data_index.building[pair_rows[i]]]
            return true_views(Path(config.data_root), config.split, building, int(frames[i]), candidates, render_px,
                              world_config.image_px)

        pairs = Pairs(image_cache(data_index, world_config.image_px, progress=progress), data_index.image_a[pair_rows],
                      data_index.image_b[pair_rows], coarse, pair_keys(config.seed, pair_rows), log_prior,
                      geometric.astype(np.float32), fitted, views if scenes and frames is not None else None)
        return PairSet(name, data_index, pair_rows, labels, frames, pairs)

    test = pair_set(config.split, data, data.index, rows, gt, source_frame)
    needs_val = config.choose_on_heldout or bool(config.choose_settings) or any(m.posterior for m in parsed.values())
    val = None
    if needs_val:  # the posterior's weight is chosen on the held-out training buildings
        val_data = load_data(coarse_config, progress=progress, features=True)
        val_rows = dataset.sample_moving_pairs(val_data.val, config.val_pairs, config.seed + 2)
        val_gt = np.stack([val_data.val.heading_deg[val_rows], val_data.val.range_m[val_rows]], 1)
        val = pair_set(HELDOUT, val_data, val_data.val, val_rows, val_gt, val_data.val.frame_a[val_rows])

    methods = [m for m in config.methods if (scenes and gt is not None) or not m.startswith("oracle/")]
    skipped = sorted(set(config.methods) - set(methods))
    if skipped:
        print(f"no scene files or labels in {config.split}: skipping {', '.join(skipped)} (the oracle needs the "
              "synthetic world)")

    predictions = {"Stage I": test.pairs.coarse, "Stage I + snap": snap_predictions(test.pairs.coarse, validation),
                   "geometric": test.pairs.geometric}
    if prior_kind == "lattice":
        predictions["Stage I lattice head"] = lattice_labels()[np.argmax(test.pairs.log_prior, axis=1)]
    extra: dict[str, dict] = {}
    refined: dict[str, Refined] = {}
    shown: list[dict] = []
    drawn = next((m for m in methods if m == "imagine/grid"), None) if config.pictures and gt is not None else None
    scorer = ScorerSettings.of(config)
    kept: dict = {}  # (pair set, scores_key) → Refined: a posterior row reuses its likelihood row's scores

    def run(pair_set: PairSet, plan: Plan, images: int = 0) -> Refined:
        key_ = (pair_set.name, plan.scores_key)
        params = verifier_params if plan.method.score == "verify" else world_params
        pipeline = Pipeline(plan, params, batch_pairs=config.batch_pairs,
                            progress=f"on {pair_set.name}" if progress else None)
        if key_ in kept and not images:
            return pipeline(pair_set.pairs, scored=kept[key_])
        result = pipeline(pair_set.pairs, images=images)
        kept[key_] = result
        return result

    def heldout_figures(result: Refined) -> dict:
        picked = metrics.polar_error_m(result.action, val.gt)
        return {"sr_polar": float(np.mean(picked < metrics.SUCCESS_RADIUS_M)),
                "mean_polar_error_m": float(np.nanmean(picked)), "pairs": len(val)}

    choices: dict[str, dict] = {}
    chooser = next((m for m in methods if parsed[m].score == "denoise"), None)  # the settings are denoising's
    for field, options in config.choose_settings if chooser else ():
        tried = {}
        for option in options:
            trial = dataclasses.replace(scorer, **{field: option})
            plan = Plan.build(chooser, trial, hfov_deg=hfov_deg, lattice_k=config.lattice_k,
                              sigmas=sigmas).likelihood_only()
            tried[json.dumps(getattr(trial, field))] = (trial, heldout_figures(run(val, plan)))
        best = best_on_heldout({k_: v[1] for k_, v in tried.items()})
        scorer = tried[best][0]
        choices[field] = {"value": getattr(scorer, field), "chosen_on": HELDOUT, "by_method": chooser,
                          "figures": {k_: v[1] for k_, v in tried.items()}}
    heldout: dict[str, dict] = {}  # each method's figures on the held-out buildings' pairs
    for method in methods:
        plan = Plan.build(method, scorer, hfov_deg=hfov_deg, lattice_k=config.lattice_k,
                          sigmas=sigmas)
        name = f"Stage I + {method}"
        extra[name] = {}
        if plan.method.posterior:  # the weight, on the held-out buildings' pairs scored in full
            on_val = run(val, plan.likelihood_only())
            weight, val_stats = choose_likelihood_weight(on_val.scores, on_val.log_prior, on_val.candidates, val.gt)
            plan = plan.with_weight(weight)
            extra[name].update(likelihood_weight=weight, val_pairs=len(val), **{f"val_{k_}": v for k_, v in
                                                                                 val_stats.items()})
        if config.choose_on_heldout and plan.method.score != "oracle":  # no scenes of held-out buildings to render
            heldout[method] = heldout_figures(run(val, plan))
        result = run(test, plan, images=config.pictures if method == drawn else 0)
        refined[name] = result
        extra[name]["seconds_per_pair"] = result.seconds_per_pair
        if method == drawn:
            shown += _pictures(test, result, scenes)
        predictions[name] = result.action
        if gt is not None:
            candidates = result.candidates
            errors = metrics.polar_error_m(candidates.reshape(-1, 2), np.repeat(gt, candidates.shape[1], axis=0))
            errors = errors.reshape(n, -1)
            picked = metrics.polar_error_m(result.action, gt)
            extra[name].update(selector_accuracy=float(np.mean(np.isclose(picked, errors.min(axis=1), atol=1e-3))),
                               truth_in_candidates=float(np.mean(errors.min(axis=1) < 1e-3)),
                               candidates=int(candidates.shape[1]))
    choices.update({f"likelihood_weight {m}": {"value": extra[f"Stage I + {m}"]["likelihood_weight"],
                                               "chosen_on": HELDOUT,
                                               "figures": {k_.removeprefix("val_"): v for k_, v in
                                                           extra[f"Stage I + {m}"].items() if k_.startswith("val_")}}
                    for m in methods if parsed[m].posterior})
    if heldout:
        choices["predict_method"] = {"value": best_on_heldout(heldout), "chosen_on": HELDOUT, "figures": heldout}
        groups: dict[str, dict] = {}  # the top<K> rows of one scorer and selection, by K
        for m in heldout:
            if parsed[m].candidates == "top":
                group = f"{parsed[m].score}/top<K>" + (":posterior" if parsed[m].posterior else "")
                groups.setdefault(group, {})[m] = heldout[m]
        for group, figures in groups.items():
            if len(figures) > 1:
                choices[f"K {group}"] = {"value": parsed[best_on_heldout(figures)].k, "chosen_on": HELDOUT, "figures": figures}
    workdir.mkdir(parents=True, exist_ok=True)
    config_lib.write_record(workdir, config)  # so that `refine-eval --workdir` alone can run it again
    if gt is None:
        return _write_unlabelled(config, workdir, index, subset, predictions, extra, choices)

    rng = np.random.default_rng(config.seed + 1)
    base = per_pair_errors(test.pairs.coarse, gt)
    table = {}
    for name, pred in predictions.items():
        row = metrics.summarize(pred, gt, source_frame)
        row.update(extra.get(name, {}))
        if name != "Stage I":
            ours = per_pair_errors(pred, gt)
            row["vs_stage1_95"] = {k: _paired_interval(ours[k], base[k], rng, config.bootstrap) for k in base}
        table[name] = row
        save_predictions(workdir / f"predictions-{config.split}-{_slug(name)}.npz", subset, pred[:, 0], pred[:, 1])
    prior_summary = {config.split: metrics.lattice_summary(test.pairs.log_prior, gt)}
    if val is not None:
        prior_summary[HELDOUT] = metrics.lattice_summary(val.pairs.log_prior, val.gt)
    result = {"split": config.split, "pairs": int(n), "self_pairs": self_pairs, "rows": [int(r) for r in rows], "lattice_sigmas": list(sigmas),
              "geometric_fitted": float(np.mean(test.pairs.fitted)), "ddim_steps": config.ddim_steps,
              "denoise_draws": config.denoise_draws, "prior": prior_kind, "prior_summary": prior_summary,
              "table": table, "choices": choices}
    text = format_report(result)
    write_text_atomic(workdir / f"refine-{config.split}.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(workdir / f"refine-{config.split}.txt", text + "\n")
    print(text)
    if shown:
        plot_refine(shown, workdir / f"refine-{config.split}.png")
        print(f"wrote {workdir}/refine-{config.split}.json, .txt, .png and the rows' predictions")
    return {**result, "predictions": predictions, "refined": refined}


def _pictures(test: PairSet, result: Refined, scenes: bool) -> list[dict]:
    """What `plot_refine` draws of the first pairs of a row whose images were kept."""
    pairs, out = test.pairs, []
    for i, views in enumerate(result.images):
        building = test.index.buildings[test.index.building[test.rows[i]]]
        out.append({"source": pairs.images[pairs.image_a[i]], "target": pairs.images[pairs.image_b[i]],
                    "views": np.asarray(from_signed_unit(views)), "scores": result.scores[i],
                    "candidates": result.candidates[i], "chosen": int(result.index[i]), "label": test.gt[i],
                    "rendered": pairs.views(i, result.candidates[i]) if scenes else None,
                    "title": f"{building} frame {int(test.source_frame[i])}"})
    return out


def _write_unlabelled(config: RefineEvalConfig, workdir: Path, index, subset, predictions: dict, extra: dict,
                      choices: dict) -> dict:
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
              "seconds_per_pair": {name: e["seconds_per_pair"] for name, e in extra.items()}, "choices": choices}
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
    chosen = result.get("choices", {}).get("predict_method")
    if chosen:
        figures = chosen["figures"][chosen["value"]]
        lines.append(f"predict's default method, chosen on {figures['pairs']} pairs of {chosen['chosen_on']} (never the "
                     f"test pairs): {chosen['value']} (SR polar {figures['sr_polar']:.1%} there, mean polar error "
                     f"{figures['mean_polar_error_m']:.1f} m)")
    for split, summary in result.get("prior_summary", {}).items():
        if summary.get("lattice_n"):
            lines.append(f"Stage I's prior ({result.get('prior')}) on {split}: truth in the top 1 / 9 / 27 / 54 "
                         f"{summary['lattice_top1']:.1%} / {summary['lattice_top9']:.1%} / "
                         f"{summary['lattice_top27']:.1%} / {summary['lattice_top54']:.1%}, NLL "
                         f"{summary['lattice_nll']:.2f}, ECE {summary['lattice_ece']:.3f} ({summary['lattice_n']} pairs)")
    return "\n".join(lines)
