"""`make demo`: the main job, end to end, on a small example it makes itself.

Today (the foundation) it makes a small PairUAV-layout data set, checks it, scores simple baselines
on held-out buildings, and writes, validates and scores a submission for the masked test split.
Later stages (synthetic renderer, Stage I, Stage II) plug in here.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from dreamnav_jax import geometry, metrics, submit
from dreamnav_jax.data import check, pairuav
from dreamnav_jax.data.placeholder import placeholder_frames
from dreamnav_jax.fileio import write_text_atomic
from dreamnav_jax.predictions import align, load_predictions, save_predictions

TRAIN_BUILDINGS = 8
VAL_BUILDINGS = 2
TEST_BUILDINGS = 2
IMAGE_SIZE_PX = 64
SEED = 0


def make_demo_data(data_root: Path, progress: bool = True) -> None:
    """Writes the demo data set into `data_root`, skipping what a previous run finished."""
    from tqdm.auto import tqdm

    for b in tqdm(range(TRAIN_BUILDINGS), desc="demo data: train", disable=not progress, leave=False):
        building_id = f"{b + 1:04d}"
        if not pairuav.building_complete(data_root, "train", building_id):
            pairuav.write_building(data_root, "train", building_id, placeholder_frames(SEED + b, IMAGE_SIZE_PX))
    if not (data_root / "test").is_dir():
        test = ((f"t{b + 1:03d}", placeholder_frames(10_000 + SEED + b, IMAGE_SIZE_PX)) for b in range(TEST_BUILDINGS))
        pairuav.write_masked_test(data_root, test, seed=SEED)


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


def run_demo(out: Path, progress: bool = True) -> dict:
    start = time.perf_counter()
    data_root = out / "data"
    print(f"[1/4] demo data set in {data_root} ({TRAIN_BUILDINGS} train + {TEST_BUILDINGS} test buildings, "
          f"{IMAGE_SIZE_PX} px placeholder frames)")
    make_demo_data(data_root, progress)

    print("[2/4] check-data")
    reports = check.check_data(data_root, progress=progress)
    print(check.format_report(reports))
    if any(r.errors for r in reports):
        raise RuntimeError("the demo data set failed its own check")

    print(f"\n[3/4] baselines on {VAL_BUILDINGS} held-out training buildings")
    _, val = pairuav.split_by_building(pairuav.load_index(data_root, "train", progress=progress),
                                           val_buildings=VAL_BUILDINGS)
    gt, source_frame = pairuav.load_labels(val)
    rows = {name: metrics.summarize(pred, gt, source_frame) for name, pred in baselines(len(val), SEED).items()}
    print(metrics.metrics_table(rows))

    print("\n[4/4] submission for the masked test split (no-motion baseline)")
    test = pairuav.load_index(data_root, "test", progress=progress)
    pred = baselines(len(test), SEED)["no motion (0, 0)"]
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
