"""The refine rows that need no sampling loop, on a whole split: Stage I's lattice head alone (its argmax), and the
warp over the head's top K labels (K = 9, 27, 54), alone and as the posterior with the head as its prior (the
weight chosen on held-out training buildings, as refine-eval chooses it), beside Stage I, its snap and the warp over
all 211 labels. The warp of a label does not depend on the other candidates, so each pair's 211 labels are warped
once and every K is read off them (refine-eval warps each row's candidates again, which is what its s/pair counts).

    .venv/bin/python tools/topk_rows.py --config experiments/synth_refine_posterior.py --out runs/demo/topk_rows

Self-pairs (an image with itself: action (0°, 0 m)) are left out of the table and reported apart. Writes
`<out>/topk-rows-<split>.json` and `.txt`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from dreamnav_jax.coarse.evaluate import snap_predictions
from dreamnav_jax.coarse.fov import camera_hfov
from dreamnav_jax.coarse.train import feature_size_of_run, load_data, load_trained, predict_rows
from dreamnav_jax.config import load_experiment, load_recorded
from dreamnav_jax.data import loader
from dreamnav_jax.data.images import image_cache
from dreamnav_jax.fileio import write_text_atomic
from dreamnav_jax.pairuav import metrics, splits, warp
from dreamnav_jax.refine.pipeline import Pairs, Pipeline, Plan, ScorerSettings, pair_keys
from dreamnav_jax.refine.posterior import (
    candidate_errors,
    choose_likelihood_weight,
    select,
    selection_figures,
    stage_one_log_prior,
)
from dreamnav_jax.refine.refine_report import comparison_table
from dreamnav_jax.run_log import last_validation

KS = (9, 27, 54)


def lattice_warp_scores_of(index, rows: np.ndarray, images: np.ndarray, hfov_deg: float,
                           batch: int) -> tuple[np.ndarray, float]:
    """The warp's scores (N, 211) of every legal label for the pairs `rows` (refine's pipeline, method "warp/all"), and
    the seconds per pair (no compile)."""
    pairs = Pairs(images, index.image_a[rows], index.image_b[rows], np.zeros((len(rows), 2), np.float32),
                  pair_keys(0, rows))
    result = Pipeline(Plan.build("warp/all", ScorerSettings(), hfov_deg=hfov_deg), batch_pairs=batch,
                      progress="over 211 labels")(pairs)
    return result.scores, result.seconds_per_pair


def stage_one(config, coarse_config, split: str | None, rows_of, progress: bool):
    """(index, rows, Stage I's predictions (N, 2), its log prior (N, 211), labels (N, 2), source frames (N,))."""
    data = load_data(coarse_config, progress=progress, features=True, **({"split": split} if split else {}),
                     feature_size_px=feature_size_of_run(coarse_config, config.coarse_workdir))
    fns, params = load_trained(coarse_config, config.coarse_workdir, data.feature_size_px)
    if fns.lattice_logprobs is None:
        sys.exit(f"{config.coarse_workdir}: this Stage I run has no lattice head (CoarseConfig.lattice_weight = 0)")
    index = data.index if split else data.val
    rows = rows_of(index)
    source = loader.PairSource(index, data.images, data.features)
    coarse = predict_rows(fns, params, source, rows, coarse_config.batch_size).astype(np.float32)
    log_prior = stage_one_log_prior("lattice", fns, params, source, rows, coarse_config.batch_size, coarse, (1.0, 1.0))
    gt = np.stack([index.heading_deg[rows], index.range_m[rows]], 1).astype(np.float32)
    if not np.isfinite(gt).all():
        sys.exit(f"{split or 'the training split'}: has pairs without labels; the table needs a labelled split")
    return index, rows, coarse, log_prior, gt, index.frame_a[rows]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    given = parser.add_mutually_exclusive_group(required=True)
    given.add_argument("--config", help="a refine-eval experiment with a lattice Stage I")
    given.add_argument("--run", help="a refine-eval run folder (its recorded config.json), e.g. the demo's")
    parser.add_argument("--data", default=None, help="data root (default: the config's)")
    parser.add_argument("--split", default=None, help="a labelled split (default: the config's)")
    parser.add_argument("--out", required=True, help="folder for topk-rows-<split>.json and .txt")
    parser.add_argument("--pairs", type=int, default=0, help="a seeded sample of this many pairs (0: the whole split)")
    parser.add_argument("--batch", type=int, default=8)
    args = parser.parse_args(argv)
    if args.run is not None:
        from dreamnav_jax.refine.refine_eval import RefineEvalConfig

        config = load_recorded(Path(args.run), RefineEvalConfig, data_root=args.data)
    else:
        config = load_experiment(args.config, data_root=args.data)
    split = args.split or config.split
    coarse_config = dataclasses.replace(config.coarse, data_root=config.data_root)
    hfov_deg = camera_hfov(config.world)  # the world model's camera, else the data's fit (never the renderer's)

    index, rows, coarse, log_prior, gt, frames = stage_one(
        config, coarse_config, split,
        lambda ix: splits.sample_moving_pairs(ix, args.pairs, config.seed) if args.pairs else np.arange(len(ix)),
        progress=True)
    images = image_cache(index, config.world.image_px, progress=True)
    scores, seconds_per_pair = lattice_warp_scores_of(index, rows, images, hfov_deg, args.batch)
    val_index, val_rows, _, val_prior, val_gt, _ = stage_one(
        config, coarse_config, None, lambda ix: splits.sample_moving_pairs(ix, config.val_pairs, config.seed + 2),
        progress=True)
    val_images = image_cache(val_index, config.world.image_px, progress=True)
    val_scores, _ = lattice_warp_scores_of(val_index, val_rows, val_images, hfov_deg, args.batch)

    labels = warp.lattice_labels()
    order, val_order = np.argsort(-log_prior, axis=1, kind="stable"), np.argsort(-val_prior, axis=1, kind="stable")
    predictions = {"Stage I": coarse, "Stage I + snap": snap_predictions(coarse, last_validation(config.coarse_workdir)),
                   "lattice head (argmax)": labels[order[:, 0]]}
    extra: dict[str, dict] = {}
    for k in KS:
        take = lambda a, o: np.take_along_axis(a, o[:, :k], axis=1)  # noqa: E731
        candidates = labels[order[:, :k]]
        chosen = select(take(scores, order))
        weight, val_stats = choose_likelihood_weight(take(val_scores, val_order), take(val_prior, val_order),
                                                     labels[val_order[:, :k]], val_gt)
        posterior = select(take(scores, order), take(log_prior, order), weight)
        errors = candidate_errors(candidates, gt)
        for name, picked in ((f"warp x top {k}", chosen), (f"warp x top {k}: posterior", posterior)):
            predictions[name] = candidates[np.arange(len(rows)), picked]
            extra[name] = selection_figures(errors, errors[np.arange(len(rows)), picked])
        extra[f"warp x top {k}: posterior"].update(likelihood_weight=weight, **{f"val_{s}": v for s, v in
                                                                             val_stats.items()})
    predictions["warp over all 211 labels"] = labels[np.argmin(scores, axis=1)]

    moving = index.image_a[rows] != index.image_b[rows]
    table = comparison_table({name: pred[moving] for name, pred in predictions.items()}, gt[moving], frames[moving],
                             extra, rng=np.random.default_rng(config.seed + 1), resamples=2000)
    self_pairs = {}
    for name, pred in predictions.items():
        if (~moving).any():
            self_pairs[name] = float(np.mean(metrics.polar_error_m(pred[~moving], gt[~moving])
                                             < metrics.SUCCESS_RADIUS_M))
    result = {"split": split, "pairs": int(moving.sum()), "self_pairs": int((~moving).sum()),
              "warp_seconds_per_pair": seconds_per_pair, "val_pairs": int(len(val_rows)),
              "prior_summary": metrics.lattice_summary(log_prior[moving], gt[moving]), "table": table,
              "self_pairs_sr_polar": self_pairs}
    lines = [f"{split}: {result['pairs']} pairs, no self-pair (the {result['self_pairs']} self-pairs apart); the warp "
             f"over 211 labels {seconds_per_pair:.3f} s/pair; posterior weights chosen on {len(val_rows)} held-out "
             "pairs", metrics.metrics_table(table), "",
             f"{'':30s} {'selector':>9s} {'in set':>7s}   95 % interval vs Stage I: MAE_H, MAE_R, SR polar (points)"]
    for name, row in table.items():
        ci = row.get("vs_stage1_95")
        if ci is None:
            continue
        sel = f"{row['selector_accuracy']:9.1%} {row['truth_in_candidates']:7.1%}" if "selector_accuracy" in row else " " * 17
        lines.append(f"{name:30s} {sel}   [{ci['mae_heading_deg'][0]:+.1f}, {ci['mae_heading_deg'][1]:+.1f}] "
                     f"[{ci['mae_range_m'][0]:+.1f}, {ci['mae_range_m'][1]:+.1f}] "
                     f"[{100 * ci['sr_polar'][0]:+.1f}, {100 * ci['sr_polar'][1]:+.1f}]"
                     + (f"  weight {row['likelihood_weight']:.3g}" if "likelihood_weight" in row else ""))
    if self_pairs:
        lines.append("self-pairs, SR polar: " + ", ".join(f"{n} {v:.0%}" for n, v in self_pairs.items()))
    text = "\n".join(lines)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / f"topk-rows-{split}.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(out / f"topk-rows-{split}.txt", text + "\n")
    print(text)


if __name__ == "__main__":
    main()
