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
"prior<K>", those plus the geometric estimate snapped to the lattice and the warp's best label, and "mix<K>", its
ceil(K/2) most probable and the gain warp's best of the rest). The scorer
"prior" picks the candidate the prior likes best; a method ending in ":posterior" picks the least
w · score − log prior, w chosen on `val_pairs` pairs of the training split's held-out buildings; a sum of two
scorers ("denoise+warp-gain/mix54", `refine.pipeline`) has its second scorer's weight chosen on the same pairs. For
each row:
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
from dreamnav_jax.pairuav import dataset, image_files, metrics, splits
from dreamnav_jax.pairuav.predictions import save_predictions
from dreamnav_jax.pairuav.warp import lattice_labels
from dreamnav_jax.refine.pipeline import Pairs, Pipeline, Plan, Refined, ScorerSettings, pair_keys, parse_method
from dreamnav_jax.refine.posterior import (
    PRIORS,
    best_on_heldout,
    candidate_errors,
    choose_combine_weight,
    choose_likelihood_weight,
    heldout_choices,
    resolve_prior,
    selection_figures,
    stage_one_log_prior,
)
from dreamnav_jax.refine.refine_report import comparison_table, format_report, plot_refine, row_slug
from dreamnav_jax.refine.train import WorldTrainConfig
from dreamnav_jax.refine.verifier import VerifierConfig

# the warp scorers' tables of the 211 labels (`Pairs.label_scores`) of each set of pairs this process scored: they
# depend on the images and the field of view alone, so the next refine-eval on the same pairs (the demo runs three)
# reads them instead of warping again. {(data root, split, index fingerprint, the pairs' source and target image
# files, image px): {table key: (scores, seconds)}}
_WARP_TABLES: dict = {}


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
    # Stage I's distribution over the 211 labels, for the top<K> / prior<K> / mix<K> candidates and the posterior:
    # "lattice" (the Stage I run's lattice head), "gaussian" (its regression, `geometry.lattice_log_prior` with its
    # validation MAEs), "auto" (the head where the run has one)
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
    # the size the oracle renders its true views at before they are resized to the world model's (0: the data's
    # own, as its images were made); a smaller one is cheaper (the renderer's time goes as its pixels) and resizes
    # from fewer samples of the same scene
    oracle_px: int = 0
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
        if any(parse_method(m).needs_verifier for m in self.methods) and (self.verifier is None
                                                                              or not self.verifier_workdir):
            raise UserError("RefineEvalConfig: a 'verify/...' method needs the verifier's run (verifier and "
                            "verifier_workdir)")
        if (self.pairs < 0 or self.batch_pairs < 1 or self.lattice_k < 2 or self.val_pairs < 1
                or self.oracle_px < 0):
            raise UserError(f"RefineEvalConfig: pairs={self.pairs} must be >= 0, batch_pairs={self.batch_pairs} >= 1, "
                            f"lattice_k={self.lattice_k} >= 2, val_pairs={self.val_pairs} >= 1, "
                            f"oracle_px={self.oracle_px} >= 0")


@dataclasses.dataclass
class PairSet:
    """A set of pairs as refine-eval knows them before Stage II: rows of a split's index, their labels (N, 2) and
    source frames (N,) (None unlabelled), and what the pipeline is given (`Pairs`: the images at the world model's
    size, Stage I's predictions and distribution over the labels, the geometric estimates, a key per row)."""

    name: str  # the split's name, or refine.fidelity.HELDOUT
    index: dataset.PairIndex
    rows: np.ndarray
    gt: np.ndarray | None
    source_frame: np.ndarray | None
    pairs: Pairs
    tables_key: tuple = ()  # its key in `_WARP_TABLES`

    def keep_warp_tables(self) -> None:
        """Its warp scorers' label tables kept for the next refine-eval on these pairs (not the verifier's: its key
        holds its params' id, which a later run's params may reuse)."""
        _WARP_TABLES[self.tables_key] = {key: value for key, value in self.pairs.label_scores.items() if key[2] is None}

    def __len__(self) -> int:
        return len(self.rows)


def refine_eval(config: RefineEvalConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """The table of Stage I and each refinement method on the config's subset (see the module): what
    `refine-<split>.json` holds, "predictions" {row name: (N, 2)} on the subset's rows and "refined" {row name:
    `pipeline.Refined`} (each refined row's candidates, scores and picks)."""
    from dreamnav_jax.coarse import homography
    from dreamnav_jax.coarse.evaluate import snap_predictions
    from dreamnav_jax.coarse.train import feature_size_of_run, load_data, load_trained, predict_rows
    from dreamnav_jax.data import loader
    from dreamnav_jax.data.images import image_cache
    from dreamnav_jax.refine.fidelity import HELDOUT, true_views
    from dreamnav_jax.run_log import last_validation

    workdir = Path(workdir)
    from dreamnav_jax.coarse.fov import camera_hfov, check_camera, with_fitted_camera

    world_config = with_fitted_camera(dataclasses.replace(
        config.world, data_root=config.data_root, vae=dataclasses.replace(config.world.vae, data_root=config.data_root)))
    hfov_deg = camera_hfov(world_config)  # the warp scorers' and the geometric baseline's: the world model's, or fitted

    if world_config.world.warp_hfov_deg is not None:
        check_camera(config.data_root, hfov_deg, f"the world model of {config.world_workdir}")
    parsed = {m: parse_method(m) for m in config.methods}
    world_params, verifier_params = _scorer_params(config, world_config, parsed)
    index = dataset.load_index(config.data_root, config.split, progress=progress)
    # a sample leaves out the self-pairs (an image with itself, action (0°, 0 m) for free); the whole split keeps them
    rows = (np.arange(len(index)) if config.pairs == 0 else splits.sample_moving_pairs(index, config.pairs, config.seed))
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
    feature_size_px = feature_size_of_run(coarse_config, config.coarse_workdir)  # predict's size, for one answer
    data = load_data(coarse_config, progress=progress, split=config.split, features=True, feature_size_px=feature_size_px)
    fns, coarse_params = load_trained(coarse_config, config.coarse_workdir, data.feature_size_px)
    validation = last_validation(config.coarse_workdir)
    sigmas = (float(validation["mae_heading_deg"]), float(validation["mae_range_m"]))
    prior_kind = resolve_prior(config.prior, fns.lattice_logprobs is not None, "RefineEvalConfig")
    data_px = int(np.asarray(image_files.load_image(index.image_path(int(index.image_a[0])))).shape[0])
    render_px = config.oracle_px or data_px
    scenes = _has_scenes(config, index, rows)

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

        # what the warp reads: the pairs' images (by the index's files) at the world model's size
        tables_key = (str(Path(data_index.root).resolve()), data_index.split, data_index.fingerprint,
                      tuple(data_index.images[data_index.image_a[pair_rows]]),
                      tuple(data_index.images[data_index.image_b[pair_rows]]), world_config.image_px)
        pairs = Pairs(image_cache(data_index, world_config.image_px, progress=progress), data_index.image_a[pair_rows],
                      data_index.image_b[pair_rows], coarse, pair_keys(config.seed, pair_rows), log_prior,
                      geometric.astype(np.float32), fitted, views if scenes and frames is not None else None,
                      label_scores=dict(_WARP_TABLES.get(tables_key, {})))
        return PairSet(name, data_index, pair_rows, labels, frames, pairs, tables_key)

    test = pair_set(config.split, data, data.index, rows, gt, source_frame)
    needs_val = config.choose_on_heldout or bool(config.choose_settings) or any(m.posterior or m.combined
                                                                                 for m in parsed.values())
    val = None
    if needs_val:  # the posterior's weight is chosen on the held-out training buildings
        val_data = load_data(coarse_config, progress=progress, features=True, feature_size_px=feature_size_px)
        val_rows = splits.sample_moving_pairs(val_data.val, config.val_pairs, config.seed + 2)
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
        params = verifier_params if plan.method.needs_verifier else world_params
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
        if plan.method.combined:  # the second scorer's weight, on the held-out buildings' pairs, by the sum alone
            first, second = (run(val, plan.part(i)) for i in (0, 1))
            weight, figures = choose_combine_weight(first.scores, second.scores, first.candidates, val.gt)
            plan = plan.with_combine_weight(weight)
            extra[name].update(combine_weight=weight, combine_figures={**figures, "pairs": len(val)})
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
            extra[name].update(selection_figures(candidate_errors(result.candidates, gt),
                                                 metrics.polar_error_m(result.action, gt)),
                               candidates=int(result.candidates.shape[1]))
    choices.update(heldout_choices(methods, parsed, extra, heldout))
    for scored_set in (test, val):
        if scored_set is not None:
            scored_set.keep_warp_tables()
    workdir.mkdir(parents=True, exist_ok=True)
    config_lib.write_record(workdir, config)  # so that `refine-eval --workdir` alone can run it again
    if gt is None:
        return _write_unlabelled(config, workdir, index, subset, predictions, extra, choices)

    prior_summary = {config.split: metrics.lattice_summary(test.pairs.log_prior, gt)}
    if val is not None:
        prior_summary[HELDOUT] = metrics.lattice_summary(val.pairs.log_prior, val.gt)
    result = {"split": config.split, "pairs": int(n), "self_pairs": self_pairs, "rows": [int(r) for r in rows],
              "lattice_sigmas": list(sigmas), "geometric_fitted": float(np.mean(test.pairs.fitted)),
              "ddim_steps": config.ddim_steps, "denoise_draws": config.denoise_draws, "prior": prior_kind,
              "prior_summary": prior_summary, "choices": choices}
    result = _write_labelled(config, workdir, subset, test, predictions, extra, result, shown)
    return {**result, "predictions": predictions, "refined": refined}


def _scorer_params(config: RefineEvalConfig, world_config, parsed: dict):
    """(the world model's `WorldParams`, the verifier's `VerifierParams`), each None when no method scores with it;
    the verifier's camera and image size checked against the data's and the world model's."""
    from dreamnav_jax.coarse.fov import check_camera
    from dreamnav_jax.refine.inference import load_world_params

    needs_world = any(m.needs_world for m in parsed.values())
    world_params = load_world_params(world_config, config.world_workdir) if needs_world else None
    verifier_params = None
    if any(m.needs_verifier for m in parsed.values()):
        from dreamnav_jax.refine.verifier import load_verifier

        verifier_config = dataclasses.replace(config.verifier, data_root=config.data_root)
        verifier_params, verifier_hfov = load_verifier(verifier_config, config.verifier_workdir)
        check_camera(config.data_root, verifier_hfov, f"the verifier of {config.verifier_workdir}")
        if verifier_params.image_px != world_config.image_px:
            raise UserError(f"the verifier of {config.verifier_workdir} reads {verifier_params.image_px} px images, "
                            f"the world model's pairs are {world_config.image_px} px: train it at that size")
    return world_params, verifier_params


def _has_scenes(config: RefineEvalConfig, index, rows: np.ndarray) -> bool:
    """Whether every building of the subset has its scene file (the oracle renders each pair's own true views): all
    (a synthetic split) or none (a real one); some but not all is a UserError naming them."""
    tour = Path(config.data_root) / f"{config.split}{dataset.TOUR_SUFFIX}"
    scene_files = [tour / index.buildings[b] / "scene.json" for b in np.unique(index.building[rows])]
    missing = [str(path) for path in scene_files if not path.is_file()]
    if missing and len(missing) < len(scene_files):
        raise UserError(f"{config.split}: {len(missing)} of the {len(scene_files)} buildings of the subset have no scene "
                        f"file ({', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}), the others have one: "
                        "a synthetic split with some scenes lost; render it again (dreamnav synth)")
    return not missing


def _write_labelled(config: RefineEvalConfig, workdir: Path, subset, test: PairSet, predictions: dict, extra: dict,
                    result: dict, shown: list) -> dict:
    """A labelled split: the table (`refine_report.comparison_table`) into `result`, each row's predictions, the
    report's text and json, and the 3×3 figure."""
    result = {**result, "table": comparison_table(predictions, test.gt, test.source_frame, extra,
                                                  rng=np.random.default_rng(config.seed + 1),
                                                  resamples=config.bootstrap)}
    for name, pred in predictions.items():
        save_predictions(workdir / f"predictions-{config.split}-{row_slug(name)}.npz", subset, pred[:, 0], pred[:, 1])
    text = format_report(result)
    write_text_atomic(workdir / f"refine-{config.split}.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(workdir / f"refine-{config.split}.txt", text + "\n")
    print(text)
    if shown:
        plot_refine(shown, workdir / f"refine-{config.split}.png")
        print(f"wrote {workdir}/refine-{config.split}.json, .txt, .png and the rows' predictions")
    return result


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
        stem = f"{config.split}-{row_slug(name)}"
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


