"""`make demo`: the main job, end to end, on a small synthetic data set it makes itself.

generate (synthetic train campuses, and a masked test split of unseen campuses) → check-data →
features → train Stage I and the trained ablation rows → evaluate every row, the geometric baseline
and the training-free baselines on the unseen test scenes, and the trained rows once more snapped to the
protocol's label lattice (`+ snap`, not in the paper) → the table → a submission from Stage I (unsnapped,
the paper's method), validated and scored. Each step reuses what an earlier run finished (data, caches, checkpoints).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np

from dreamnav_jax.fileio import write_text_atomic
from dreamnav_jax.pairuav import check, dataset, geometry, metrics, submit
from dreamnav_jax.synth import world

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
# the ablation table, in the paper's order: (row, experiment file)
ROWS = (("(a) RGB ResNet, plain angle", "synth_rgb_resnet_plain.py"),
        ("(b) RGB ResNet, trig", "synth_rgb_resnet_trig.py"),
        ("(c) dual-cue ViT, trig = Stage I", "synth_demo.py"))
STAGE_I = "synth_demo.py"


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    train_buildings: int = 8
    val_buildings: int = 2  # held out of the training buildings
    test_buildings: int = 2
    size_px: int = 256  # rendered size; the models see 128 px, SIFT matches better at 256
    seed: int = 0
    test_seed: int = 1
    rows: tuple = ROWS
    train_steps: int | None = None  # None: each experiment's own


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
    from dreamnav_jax.coarse.evaluate import evaluate, evaluate_geometric, evaluate_snapped
    from dreamnav_jax.coarse.train import train
    from dreamnav_jax.config import load_experiment

    start = time.perf_counter()
    data_root = out / "data"
    print(f"[1/5] synthetic data set in {data_root}: {config.train_buildings} train buildings (campus styles "
          f"{', '.join(world.styles_for('train', 'mix'))}), {config.test_buildings} masked test buildings (unseen "
          f"styles {', '.join(world.styles_for('test', 'mix'))}), {config.size_px} px; reused if already there")
    make_demo_data(data_root, config, progress)

    print("[2/5] check-data")
    reports = check.check_data(data_root, progress=progress)
    print(check.format_report(reports))
    if any(r.errors for r in reports):
        raise RuntimeError("the demo data set failed its own check")

    test = dataset.load_index(data_root, "test", progress=progress)
    gt, source_frame = dataset.load_labels(test)
    table = {name: metrics.summarize(pred, gt, source_frame) for name, pred in baselines(len(test), config.seed).items()}
    print(f"\n[3/5] features, then training ({len(config.rows)} rows; checkpoints in {out}/<experiment>)")
    experiments = {}
    for name, filename in config.rows:
        experiment = load_experiment(EXPERIMENTS / filename, data_root=str(data_root), steps=config.train_steps,
                                     val_buildings=config.val_buildings)
        experiments[filename] = experiment
        t = time.perf_counter()
        train(experiment, out / experiment.name, progress=progress)
        print(f"  {name}: {experiment.name}, {experiment.steps} steps ({time.perf_counter() - t:.0f} s)")

    print("\n[4/5] evaluation on the masked test split (unseen campuses), scored with its answer key")
    for name, filename in config.rows:
        experiment = experiments[filename]
        table[name] = evaluate(experiment, out / experiment.name, "test", progress=progress)
    table["(d) geometric, no training"] = evaluate_geometric(experiments[STAGE_I], out / "geometric", "test",
                                                             progress=progress)
    for name, filename in config.rows:  # (d) is on the lattice already
        experiment = experiments[filename]
        table[f"{name} + snap"] = evaluate_snapped(experiment, out / experiment.name, "test", progress=progress)
    print("\nthe table (test split, %d pairs):" % len(test))
    print(metrics.metrics_table(table))

    print("\n[5/5] submission from Stage I")
    stage_i = experiments[STAGE_I]
    zip_path = out / "submission.zip"
    shutil.copyfile(out / stage_i.name / "submission-test.zip", zip_path)
    sub_h, sub_r, _ = submit.read_submission(zip_path, expected_lines=len(test))
    scored = metrics.summarize(np.stack([sub_h, sub_r], axis=1), gt, source_frame)
    print(f"{zip_path}: valid, {len(sub_h)} lines; MAE_H {scored['mae_heading_deg']:.2f} deg, "
          f"MAE_R {scored['mae_range_m']:.2f} m")

    result = {"test": table, "seconds": time.perf_counter() - start}
    write_text_atomic(out / "metrics.json", json.dumps(result, indent=2))
    print(f"\nwrote {out / 'metrics.json'} and {zip_path}; runs in {out}/<experiment>/ ({result['seconds']:.0f} s)")
    return result
