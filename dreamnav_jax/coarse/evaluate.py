"""Evaluation of a trained Stage I run: predictions for a split, the metrics table, a submission.

    dreamnav eval-coarse --config experiments/synth_demo.py --split val|test_labelled|test

`val` is the held-out buildings of the training split. Predictions go to
`<workdir>/predictions-<split>.npz`; labelled splits (or a synthetic masked split with its key) get
`<workdir>/metrics-<split>.json`; an unlabelled split also gets `<workdir>/submission-<split>.zip`.
With `--snap`, the same predictions snapped to the protocol's label lattice (`geometry.snap_to_lattice`,
weighted by the run's last validation MAE_H and MAE_R) are reported too, in the same files with a
`-snapped` suffix on the split. A run with a lattice head (`CoarseConfig.lattice_weight`) also gets its argmax
row (`-lattice`), its calibration and `reliability-<split>.png`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dreamnav_jax import sharding
from dreamnav_jax.coarse.train import (
    TrainConfig,
    feature_size_of_run,
    load_data,
    load_trained,
    predict_and_lattice_rows,
    predict_rows,
)
from dreamnav_jax.data import loader
from dreamnav_jax.errors import DataError, UserError
from dreamnav_jax.fileio import write_text_atomic
from dreamnav_jax.pairuav import dataset, geometry, metrics, submit
from dreamnav_jax.pairuav.predictions import align, load_predictions, save_predictions
from dreamnav_jax.run_log import last_validation


def _split_data(config: TrainConfig, split: str, progress: bool, **what):
    """(data, index) of a split name: 'val' is the held-out buildings of the training split.

    `what`: load_data's `images` / `features` switches and `feature_size_px`."""
    data = load_data(config, progress=progress, split=None if split == "val" else split, **what)
    return data, data.val if split == "val" else data.index


def report(name: str, workdir: Path, split: str, index, pred: np.ndarray, *, suffix: str = "") -> dict | None:
    """Saves predictions (N, 2) for a split; prints and saves metrics, or writes the submission.

    Files are named after `split + suffix`, e.g. `predictions-test-snapped.npz`."""
    workdir.mkdir(parents=True, exist_ok=True)
    stem = split + suffix
    save_predictions(workdir / f"predictions-{stem}.npz", index, pred[:, 0], pred[:, 1])
    try:
        gt, source_frame = dataset.load_labels(index)
    except DataError:
        zip_path = submit.write_submission(workdir / f"submission-{stem}.zip", pred[:, 0], pred[:, 1])
        print(f"{split} is unlabelled: wrote {zip_path} ({len(index)} lines)")
        return None
    result = metrics.summarize(pred, gt, source_frame)
    write_text_atomic(workdir / f"metrics-{stem}.json", json.dumps(result, indent=2))
    print(metrics.metrics_table({f"{name} on {split}": result}))
    if not index.labelled:  # a synthetic masked split: also the submission the benchmark would take
        submit.write_submission(workdir / f"submission-{stem}.zip", pred[:, 0], pred[:, 1])
    return result


def snap_predictions(pred: np.ndarray, validation: dict, *, chunk_rows: int = 65_536) -> np.ndarray:
    """Predictions (N, 2) snapped to the label lattice, the two cues weighted by a validation record's MAEs.

    In chunks, since the snap's cost matrix is (rows, 211): the real test split has 2.8 M pairs."""
    sigmas = {key: validation.get(key) for key in ("mae_heading_deg", "mae_range_m")}
    if not all(isinstance(v, (int, float)) and np.isfinite(v) and v > 0 for v in sigmas.values()):
        raise UserError(f"the validation record of step {validation.get('step')} has MAEs {sigmas}; snapping "
                        "needs both finite and positive")
    out = np.empty((len(pred), 2), np.float32)
    for start in range(0, len(pred), chunk_rows):
        rows = slice(start, start + chunk_rows)
        heading_deg, range_m = geometry.snap_to_lattice(
            pred[rows, 0], pred[rows, 1], heading_sigma_deg=sigmas["mae_heading_deg"],
            range_sigma_m=sigmas["mae_range_m"])
        out[rows] = np.stack([heading_deg, range_m], axis=1)
    return out


def evaluate(config: TrainConfig, workdir: str | Path, split: str = "val", *, progress: bool = True) -> dict | None:
    """Predicts every pair of `split` with the newest checkpoint; returns its metrics (None if unlabelled).

    The batches are split over the devices (of every process, with --distributed) and the predictions gathered
    in the split's order on every process; process 0 writes the files."""
    workdir = Path(workdir)
    data, index = _split_data(config, split, progress, feature_size_px=feature_size_of_run(config, workdir))
    fns, params = load_trained(config, workdir, data.feature_size_px)
    dp = sharding.DataParallel(config.parallel, config.batch_size)  # every device of this host splits the batches
    params = dp.place_state({"params": params})["params"]
    source = loader.PairSource(index, data.images, data.features)
    if fns.lattice_logprobs is None:
        pred = predict_rows(fns, params, source, np.arange(len(index)), config.batch_size, dp)
    else:
        pred, argmax, stats = lattice_head_rows(fns, params, source, index, config.batch_size, dp)
    result = report(config.name, workdir, split, index, pred) if sharding.is_main_process() else None
    if fns.lattice_logprobs is not None and sharding.is_main_process():
        report_lattice(config.name, workdir, split, index, argmax, stats)
    sharding.sync("eval-coarse: written")
    return result


LATTICE_CHUNK_ROWS = 65_536  # the head's (rows, 211) log-probabilities held at a time: 55 MB, not 2.3 GB for 2.77 M pairs


def lattice_head_rows(fns, params, source, index, batch_size: int,
                      dp=None) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """Both heads over every pair of a split in one pass, `LATTICE_CHUNK_ROWS` at a time: (the regression's
    predictions (N, 2), the lattice head's argmax label index (N,), `metrics.lattice_pair_stats` of the pairs on the
    lattice, or None for an unlabelled split)."""
    try:
        gt, _ = dataset.load_labels(index)
        truth = np.asarray(geometry.label_index(gt[:, 0], gt[:, 1]))
    except DataError:
        truth = None
    pred, argmax = np.zeros((len(index), 2), np.float32), np.zeros(len(index), np.int32)
    parts = []
    for start in range(0, len(index), LATTICE_CHUNK_ROWS):
        rows = np.arange(start, min(start + LATTICE_CHUNK_ROWS, len(index)))
        pred[rows], log_probs = predict_and_lattice_rows(fns, params, source, rows, batch_size, dp)
        argmax[rows] = np.argmax(log_probs, axis=1)
        if truth is not None:
            parts.append(metrics.lattice_pair_stats(log_probs, truth[rows]))
    stats = None if truth is None else {k: np.concatenate([p[k] for p in parts]) if parts else np.zeros(0)
                                        for k in ("rank", "truth_log_prob", "confidence", "correct")}
    return pred, argmax, stats


def report_lattice(name: str, workdir: Path, split: str, index, argmax: np.ndarray, stats: dict | None) -> dict | None:
    """The lattice head's row: its argmax label (N,) as the prediction (`predictions-<split>-lattice.npz`, and the
    metrics or the submission as `report` writes them), and on a labelled split its calibration beside the metrics
    (`stats`, `lattice_head_rows`': truth in the top 1 / 9 / 27 / 54, NLL, ECE: `metrics.summarize_lattice_stats`) and
    the reliability figure `reliability-<split>.png`."""
    from dreamnav_jax.pairuav.warp import lattice_labels

    pred = lattice_labels()[argmax]
    result = report(f"{name} lattice head", workdir, split, index, pred, suffix="-lattice")
    if result is None:
        return None
    result.update(metrics.summarize_lattice_stats(stats))
    write_text_atomic(workdir / f"metrics-{split}-lattice.json", json.dumps(result, indent=2))
    if not result["lattice_n"]:  # no truth on the lattice (not the protocol's labels): the argmax row only
        return result
    plot_reliability(stats["confidence"], stats["correct"], workdir / f"reliability-{split}.png",
                     title=f"{name} lattice head on {split}: ECE {result['lattice_ece']:.3f}")
    print(f"lattice head on {split}: truth in the top 1 / 9 / 27 / 54: "
          + " / ".join(f"{result[f'lattice_top{k}']:.1%}" for k in metrics.LATTICE_TOP_K)
          + f"; NLL {result['lattice_nll']:.2f}, ECE {result['lattice_ece']:.3f} (reliability-{split}.png)")
    return result


def plot_reliability(confidence: np.ndarray, correct: np.ndarray, path: Path, *, title: str, bins: int = 15) -> None:
    """The reliability diagram: per bin of top-1 probability, the accuracy against the mean confidence (the
    diagonal is perfect calibration), with the share of pairs in each bin below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dreamnav_jax.fileio import atomic_path

    which = np.minimum((confidence * bins).astype(int), bins - 1)
    centres = (np.arange(bins) + 0.5) / bins
    filled = [b for b in range(bins) if np.any(which == b)]
    accuracy = [correct[which == b].mean() for b in filled]
    mean_confidence = [confidence[which == b].mean() for b in filled]
    share = np.bincount(which, minlength=bins) / max(len(which), 1)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(5, 6), gridspec_kw={"height_ratios": [3, 1]}, sharex=True)
    top.plot([0, 1], [0, 1], color="grey", linestyle="--", label="perfect calibration")
    top.bar(centres[filled], accuracy, width=1 / bins, alpha=0.6, edgecolor="black", label="accuracy")
    top.plot(mean_confidence, accuracy, marker="o", color="tab:red", label="(mean confidence, accuracy)")
    top.set_ylabel("top-1 accuracy")
    top.set_ylim(0, 1)
    top.set_title(title, fontsize=9)
    top.legend(fontsize=8)
    bottom.bar(centres, share, width=1 / bins, color="tab:blue", alpha=0.6)
    bottom.set_xlabel("top-1 probability")
    bottom.set_ylabel("share of pairs")
    bottom.set_xlim(0, 1)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)


def evaluate_snapped(config: TrainConfig, workdir: str | Path, split: str = "val", *,
                     progress: bool = True) -> dict | None:
    """The predictions `evaluate` saved for a split, snapped to the label lattice (`snap_predictions`) and reported
    with a `-snapped` suffix; the cues are weighted by the run's last validation MAEs."""
    workdir = Path(workdir)
    validation = last_validation(workdir)
    _, index = _split_data(config, split, progress, images=False, features=False)
    heading_deg, range_m = align(load_predictions(workdir / f"predictions-{split}.npz"), index)
    print(f"snapped to the label lattice, weighted by the validation MAEs of step {validation['step']} "
          f"({validation['mae_heading_deg']:.1f} deg, {validation['mae_range_m']:.1f} m)")
    pred = snap_predictions(np.stack([heading_deg, range_m], axis=1), validation)
    return report(f"{config.name} snapped", workdir, split, index, pred, suffix="-snapped")


def evaluate_geometric(config: TrainConfig, workdir: str | Path, split: str = "val", *, hfov_deg: float,
                       progress: bool = True) -> dict | None:
    """The training-free geometric baseline (`coarse.homography`) on a split, from the config's features, with the
    cameras' field of view `hfov_deg` (fitted on the training split: `dreamnav fit-fov`)."""
    from dreamnav_jax.coarse import homography

    data, index = _split_data(config, split, progress, images=False, features=True)
    pred, fitted = homography.predict_pairs(index, data.features, config.coarse.cues, hfov_deg=hfov_deg,
                                            progress=progress)
    print(f"geometric baseline: no homography for {1 - fitted.mean():.1%} of the pairs (predicted as no motion)")
    return report("geometric", Path(workdir), split, index, pred)
