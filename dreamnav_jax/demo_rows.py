"""The demo's rows: the paper's ablation rows and the rows past it (which experiment or refine method each is), the
training-free baselines, and the refine subset's table assembled from the three refine-evals; and the servo policy
chosen from refine-eval's held-out figures."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from dreamnav_jax.pairuav import dataset, geometry, metrics

# the ablation table, in the paper's order: (row, experiment file)
ROWS = (("(a) RGB ResNet, plain angle", "synth_rgb_resnet_plain.py"),
        ("(b) RGB ResNet, trig", "synth_rgb_resnet_trig.py"),
        ("(c) dual-cue ViT, trig = Stage I", "synth_demo.py"))


STAGE_I = "synth_demo.py"


# past the paper: Stage I with the lattice head (the same model, data and steps as row (c), plus a 211-way head over
# the label lattice), whose softmax is the prior and the candidates of the posterior refine rows
LATTICE_STAGE_I = "synth_demo_lattice.py"


LATTICE_ROW = "(c') dual-cue ViT + lattice head: regression"


LATTICE_ARGMAX_ROW = "(c') lattice head: argmax label"


STAGE_II_ROW = "(c) + Stage II: imagine x 3x3 grid = DreamNav"


# the refine-eval methods the demo reports: (method, row name, world model). "paper": the paper's build (pretrain +
# the paper's finetune), whose imagine x grid is the paper's row; "geometry": the geometry-aware build
# (`synth_world_warp.py`), past the paper; the warp and oracle rows use no world model (they run with the latter)
REFINE_ROWS = (("imagine/grid", STAGE_II_ROW, "paper"),
               ("denoise/hybrid", "(c) + denoise x lattice & geometric", "paper"),
               ("imagine/grid", "(c) + geometry-aware imagine x 3x3 grid", "geometry"),
               ("denoise/hybrid", "(c) + geometry-aware denoise x lattice & geometric", "geometry"),
               ("warp/grid", "(c) + warp x 3x3 grid (no learning)", "geometry"),
               ("warp/hybrid", "(c) + warp x lattice & geometric (no learning)", "geometry"),
               ("warp/all", "warp over all 211 labels (no learning, no Stage I)", "geometry"),
               # the warp past the plain MSE: a per-channel affine (exposure), then a truncated error (parallax)
               ("warp-gain/all", "warp-gain over all 211 labels (no learning, no Stage I)", "geometry"),
               ("warp-robust/all", "warp-robust over all 211 labels (no learning, no Stage I)", "geometry"),
               ("oracle/grid", "(c) + oracle x 3x3 grid (a perfect world model)", "geometry"),
               ("oracle/hybrid", "(c) + oracle x lattice & geometric (a perfect world model)", "geometry"),
               # Stage I's lattice head as the prior (its 27 most probable labels, ± the geometric and warp estimates)
               ("warp/top27", "(c') + warp x the head's top 27 (no learning in the scorer)", "posterior"),
               ("denoise/top27", "(c') + geometry-aware denoise x the head's top 27", "posterior"),
               ("warp/top54", "(c') + warp x the head's top 54 (no learning in the scorer)", "posterior"),
               ("warp/top54:posterior", "(c') + warp x top 54, posterior", "posterior"),
               # the gain scorer, not the robust one, over the head's labels: the better of the two on held-out
               # training buildings of the harder world (95.3 % against 85.3 % SR polar over all 211, README)
               ("warp-gain/top27", "(c') + warp-gain x the head's top 27", "posterior"),
               ("warp-gain/top54", "(c') + warp-gain x the head's top 54", "posterior"),
               ("warp-gain/top54:posterior", "(c') + warp-gain x top 54, posterior", "posterior"),
               ("denoise/top54", "(c') + geometry-aware denoise x the head's top 54", "posterior"),
               ("denoise/top54:posterior", "(c') + geometry-aware denoise x top 54, posterior", "posterior"),
               # the learned verifier (`synth_verifier.py`): a CNN over the gain scorer's warp and the target
               ("verify/all", "verifier over all 211 labels (learned, no Stage I)", "posterior"),
               ("verify/top54", "(c') + verifier x the head's top 54", "posterior"),
               ("verify/top54:posterior", "(c') + verifier x top 54, posterior", "posterior"),
               # the head's 27 most probable labels and the gain warp's best 27 of the rest: where one misses the
               # truth the other may hold it (96.9 % of the harder world's 64 test pairs hold it, the top 54 82.8 %)
               ("warp-gain/mix54", "(c') + warp-gain x mix 54 (the head's 27, the warp's 27)", "posterior"),
               ("denoise/mix54", "(c') + geometry-aware denoise x mix 54", "posterior"),
               ("denoise/mix54:posterior", "(c') + geometry-aware denoise x mix 54, posterior", "posterior"),
               ("verify/mix54:posterior", "(c') + verifier x mix 54, posterior", "posterior"),
               # the two scorers that lead the mix 54 rows, summed (`refine.pipeline.standardized` terms, the gain
               # warp's weight chosen on held-out buildings): whether the warp breaks the world model's wrong picks
               ("denoise+warp-gain/mix54", "(c') + denoise + warp-gain x mix 54", "posterior"),
               ("denoise+warp-gain/mix54:posterior", "(c') + denoise + warp-gain x mix 54, posterior", "posterior"))
# `make demo QUICK=1`'s rows (`DemoConfig.refine_rows`), one of each kind: the paper's, the geometry-aware world
# model's denoising, the warp, the oracle, and the posterior's over the mix 54 set with the world model, the verifier
# and the two scorers summed (predict's default in the default demo). The paper's denoising row shares its compiled
# scorer with the servo's "stage1+denoise/grid" policy; every row runs in the default demo and the suite's
QUICK_REFINE_ROWS = (STAGE_II_ROW, "(c) + denoise x lattice & geometric",
                     "(c) + geometry-aware denoise x lattice & geometric",
                     "warp-gain over all 211 labels (no learning, no Stage I)",
                     "(c) + oracle x 3x3 grid (a perfect world model)",
                     "(c') + geometry-aware denoise x mix 54, posterior", "(c') + verifier x mix 54, posterior",
                     "(c') + denoise + warp-gain x mix 54, posterior")


def baselines(n: int, seed: int) -> dict[str, np.ndarray]:
    """Predictions (n, 2) of training-free baselines: the floor any learned model must clear.

    (A mean-label baseline would equal "no motion": over whole buildings the labels are antisymmetric.)
    """
    rng = np.random.default_rng(seed)
    frame_a, frame_b = rng.integers(1, geometry.NUM_FRAMES + 1, (2, n))
    return {
        "no motion (0, 0)": np.zeros((n, 2)),
        "random legal label": np.stack(geometry.pair_label(frame_a, frame_b), axis=1),
    }


def subset_predictions(experiment, workdir: Path, split: str, rows: np.ndarray) -> np.ndarray:
    """A trained Stage I row's predictions (N, 2) for `rows` of a labelled split (the refine subset)."""
    from dreamnav_jax.coarse.train import feature_size_of_run, load_data, load_trained, predict_rows
    from dreamnav_jax.data import loader

    data = load_data(experiment, progress=False, split=split, feature_size_px=feature_size_of_run(experiment, workdir))
    fns, params = load_trained(experiment, workdir, data.feature_size_px)
    source = loader.PairSource(data.index, data.images, data.features)
    return predict_rows(fns, params, source, rows, experiment.batch_size)


def servo_choice_config(servo_config, choices: dict):
    """The servo config with the refine policy chosen on held-out buildings (refine-eval's `choices`): the method of
    the most held-out successes among those servo runs (`servo.parse_policy`), with refine-eval's chosen scorer
    settings and, for a posterior, its weight (for a sum of two scorers, the second's too). Returns (config, the
    choice's record or None when none can run)."""
    from dreamnav_jax.errors import UserError
    from dreamnav_jax.refine.fidelity import HELDOUT
    from dreamnav_jax.refine.pipeline import ScorerSettings
    from dreamnav_jax.refine.posterior import best_on_heldout
    from dreamnav_jax.servo import REFINED_PREFIX, parse_policy

    figures = choices.get("predict_method", {}).get("figures", {})
    runnable, weights = {}, {}
    for method, figure in figures.items():
        try:
            parsed = parse_policy(REFINED_PREFIX + method)
        except UserError:
            continue
        weights[method] = (choices.get(f"likelihood_weight {method}", {}).get("value") if parsed.posterior else None,
                           choices.get(f"combine_weight {method}", {}).get("value") if parsed.combined else None)
        if (weights[method][0] is not None or not parsed.posterior) and (weights[method][1] is not None
                                                                         or not parsed.combined):
            runnable[method] = figure
    if not runnable:
        return servo_config, None
    best = best_on_heldout(runnable)
    weight, combine_weight = weights[best]
    settings = ScorerSettings.of(servo_config).chosen(choices)
    config = dataclasses.replace(servo_config, **dataclasses.asdict(settings), likelihood_weight=weight,
                                 combine_weight=combine_weight,
                                 policies=tuple(p for p in servo_config.policies if p != REFINED_PREFIX + best)
                                 + (REFINED_PREFIX + best,))
    return config, {"value": REFINED_PREFIX + best, "chosen_on": HELDOUT, "figures": runnable,
                    "note": "one-step figures of refine-eval on the held-out buildings' pairs (the closed loop's "
                            "episodes need scene files, which only the test split has)"}


def subset_table(config, exps: dict, out: Path, refined: dict, refined_geometry: dict,
                  refined_posterior: dict) -> tuple[dict, dict]:
    """The refine subset's table in the paper's order: rows (a)–(c), (c) + Stage II; the baselines; past the paper
    (`REFINE_ROWS`, from the three refine-evals: the paper's world model, the geometry-aware one, and the latter with
    the lattice Stage I's prior). All ran on the same seeded pairs. Returns (table {row: metrics}, predictions
    {row: (N, 2)})."""
    if not refined["rows"] == refined_geometry["rows"] == refined_posterior["rows"]:
        raise RuntimeError("the refine-evals ran on different pairs")
    index = dataset.load_index(exps["refine"].data_root, exps["refine"].split, progress=False)
    rows = np.asarray(refined["rows"])
    gt, source_frame = dataset.load_labels(index)
    gt, source_frame = gt[rows], source_frame[rows]
    by_world = {"paper": refined, "geometry": refined_geometry, "posterior": refined_posterior}
    predictions, tables = {}, {}
    for name, filename in config.rows:
        experiment = exps["rows"][filename]
        predictions[name] = (refined["predictions"]["Stage I"] if filename == STAGE_I else
                             subset_predictions(experiment, out / experiment.name, exps["refine"].split, rows))
        if filename == STAGE_I:
            tables[name] = refined["table"]["Stage I"]
    stage_ii = next((r for r in REFINE_ROWS if r[1] == STAGE_II_ROW), None)
    past = [r for r in REFINE_ROWS if r[1] != STAGE_II_ROW]
    for method, name, world_model in ([stage_ii] if stage_ii else []):
        if f"Stage I + {method}" in by_world[world_model]["predictions"]:
            predictions[name] = by_world[world_model]["predictions"][f"Stage I + {method}"]
            tables[name] = by_world[world_model]["table"][f"Stage I + {method}"]
    predictions.update(baselines(len(rows), config.seed))
    predictions["(d) geometric, no training"] = refined["predictions"]["geometric"]
    tables["(d) geometric, no training"] = refined["table"]["geometric"]
    predictions["(c) + snap"] = refined["predictions"]["Stage I + snap"]
    tables["(c) + snap"] = refined["table"]["Stage I + snap"]
    for name, source in ((LATTICE_ROW, "Stage I"), (LATTICE_ARGMAX_ROW, "Stage I lattice head")):
        if source in refined_posterior["predictions"]:
            predictions[name] = refined_posterior["predictions"][source]
            tables[name] = refined_posterior["table"][source]
    for method, name, world_model in past:
        source = f"Stage I + {method}"
        if source in by_world[world_model]["predictions"]:
            predictions[name] = by_world[world_model]["predictions"][source]
            tables[name] = by_world[world_model]["table"][source]
    # the refine tables' rows carry their extras (selector accuracy, intervals); the others are scored here
    table = {name: tables[name] if name in tables else metrics.summarize(pred, gt, source_frame)
             for name, pred in predictions.items()}
    return table, predictions
