"""`make demo`: the main job, end to end, on a small synthetic data set it makes itself.

It renders a small synthetic PairUAV data set (train campuses, and a masked test split from unseen
campuses), checks it, scores training-free baselines on held-out buildings, and writes, validates and
scores a submission for the masked test split. Stage I and Stage II plug in here as they land.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from dreamnav_jax import geometry, metrics, submit
from dreamnav_jax.data import check, pairuav
from dreamnav_jax.data.synth import world
from dreamnav_jax.fileio import write_text_atomic
from dreamnav_jax.predictions import align, load_predictions, save_predictions

@dataclasses.dataclass(frozen=True)
class DemoConfig:
    train_buildings: int = 8
    val_buildings: int = 2  # held out of the training buildings
    test_buildings: int = 2
    size_px: int = 128
    seed: int = 0
    test_seed: int = 1


def make_demo_data(data_root: Path, config: DemoConfig, progress: bool = True) -> None:
    """Renders the demo data set into `data_root`, skipping what a previous run finished."""
    world.synth_split(data_root, buildings=config.train_buildings, split="train", seed=config.seed,
                      size_px=config.size_px, progress=progress)
    if not (data_root / "test").is_dir():  # the masked split is written whole, from test_labelled/
        world.synth_split(data_root, buildings=config.test_buildings, split="test", seed=config.test_seed,
                          size_px=config.size_px, masked=True, progress=progress)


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


def run_demo(out: Path, config: DemoConfig = DemoConfig(), progress: bool = True) -> dict:
    start = time.perf_counter()
    data_root = out / "data"
    print(f"[1/4] synthetic data set in {data_root}: {config.train_buildings} train buildings (campus styles "
          f"{', '.join(world.styles_for('train', 'mix'))}), {config.test_buildings} masked test buildings (unseen "
          f"styles {', '.join(world.styles_for('test', 'mix'))}), {config.size_px} px; reused if already there")
    make_demo_data(data_root, config, progress)

    print("[2/4] check-data")
    reports = check.check_data(data_root, progress=progress)
    print(check.format_report(reports))
    if any(r.errors for r in reports):
        raise RuntimeError("the demo data set failed its own check")

    print(f"\n[3/4] baselines on {config.val_buildings} held-out training buildings")
    _, val = pairuav.split_by_building(pairuav.load_index(data_root, "train", progress=progress),
                                       val_buildings=config.val_buildings)
    gt, source_frame = pairuav.load_labels(val)
    rows = {name: metrics.summarize(pred, gt, source_frame) for name, pred in baselines(len(val), config.seed).items()}
    print(metrics.metrics_table(rows))

    print("\n[4/4] submission for the masked test split (no-motion baseline)")
    test = pairuav.load_index(data_root, "test", progress=progress)
    pred = baselines(len(test), config.seed)["no motion (0, 0)"]
    pred_path, zip_path = out / "test_predictions.npz", out / "submission.zip"
    save_predictions(pred_path, test, pred[:, 0], pred[:, 1])
    heading, range_m = align(load_predictions(pred_path), test)
    submit.write_submission(zip_path, heading, range_m)
    sub_h, sub_r, _ = submit.read_submission(zip_path, expected_lines=len(test))
    test_gt, test_frames = pairuav.load_labels(test)
    test_metrics = metrics.summarize(np.stack([sub_h, sub_r], axis=1), test_gt, test_frames)
    print(metrics.metrics_table({"submission (no motion)": test_metrics}))

    result = {"validation": rows, "test_submission": test_metrics, "seconds": time.perf_counter() - start}
    write_text_atomic(out / "metrics.json", json.dumps(result, indent=2))
    print(f"\nwrote {out / 'metrics.json'}, {pred_path}, {zip_path} ({result['seconds']:.1f} s)")
    return result
