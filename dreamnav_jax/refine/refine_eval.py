"""Stage I → refine → metrics: the paper's Stage II evaluated, beside Stage I on the same pairs.

    dreamnav refine-eval --config experiments/synth_refine.py [--split test_labelled] [--pairs 64]

On a fixed, seeded subset of a labelled split (the same pairs for every row), it predicts with the Stage I
run, then refines those predictions with each method: a scorer ("imagine", the paper's; "denoise";
"oracle", the synthetic world's true views: the upper bound of a perfect world model) × a candidate set
("grid", the paper's 3×3 offsets; "lattice", the K most likely legal labels under Stage I's prediction;
"hybrid", the lattice plus the geometric baseline's estimate where it verified a homography; "all", every one of the
211 legal labels, for the "warp" scorer only: no learning, no prior). For each row:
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

CANDIDATE_SETS = ("grid", "lattice", "hybrid", "all")


@dataclasses.dataclass(frozen=True)
class RefineEvalConfig:
    name: str
    data_root: str  # the split's; the world model's and Stage I's runs read their images from it too
    world: WorldTrainConfig  # the world model's experiment
    world_workdir: str
    coarse: TrainConfig  # Stage I's experiment
    coarse_workdir: str
    split: str = "test_labelled"  # labelled (metrics); the oracle rows also need the synthetic world's scenes
    pairs: int = 64  # the seeded subset; 0: every pair
    seed: int = 0
    methods: tuple = ("imagine/grid", "denoise/grid", "denoise/lattice", "denoise/hybrid", "oracle/grid",
                      "oracle/lattice", "oracle/hybrid")  # scorer/candidates
    ddim_steps: int = 20
    eta: float = 0.0
    denoise_draws: int = 8
    denoise_t_range: tuple = (0.0, 1.0)
    lattice_k: int = 9
    batch_pairs: int = 8
    bootstrap: int = 2000
    pictures: int = 3  # pairs drawn in refine-<split>.png (from the first "imagine/grid" method, if any)

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        for method in self.methods:
            score, _, candidates = method.partition("/")
            if score not in SCORES or candidates not in CANDIDATE_SETS:
                raise UserError(f"RefineEvalConfig.methods: {method!r} is not <scorer>/<candidates> with a scorer in "
                                f"{SCORES} and candidates in {CANDIDATE_SETS}")
            if candidates == "all" and score != "warp":
                raise UserError(f"RefineEvalConfig.methods: {method!r}: all 211 labels are scored by the warp only "
                                "(warp/all); the learned scorers take a candidate set")
        if self.pairs < 0 or self.batch_pairs < 1 or self.lattice_k < 2 or self.denoise_draws < 1:
            raise UserError(f"RefineEvalConfig: pairs={self.pairs} must be >= 0, batch_pairs={self.batch_pairs} >= 1, "
                            f"lattice_k={self.lattice_k} >= 2, denoise_draws={self.denoise_draws} >= 1")


def candidate_set(kind: str, coarse: np.ndarray, *, lattice_k: int, sigmas: tuple[float, float],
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


@functools.lru_cache(maxsize=8)
def compiled_refine(score: str, steps: int, eta: float, draws: int, t_range: tuple, return_images: bool,
                    hfov_deg: float = geometry.HFOV_DEG, every_label: bool = False):
    """`refine` jitted for (params, src, tgt, candidates, key, views), one compiled function per setting, shared
    by refine-eval and servo (so the demo compiles each scorer once). `every_label` (score "warp"):
    `refine_over_lattice`, the candidates' values ignored (they are the 211 labels)."""
    if every_label:
        return jax.jit(lambda params, src, tgt, candidates, key, views: refine_over_lattice(src, tgt,
                                                                                            hfov_deg=hfov_deg))
    return jax.jit(lambda params, src, tgt, candidates, key, views: refine(
        params, src, tgt, candidates=candidates, key=key, score=score, steps=steps, eta=eta, draws=draws,
        t_range=t_range, views=views, return_images=return_images, hfov_deg=hfov_deg))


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


def refine_eval(config: RefineEvalConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """The table of Stage I and each refinement method on the config's subset (see the module): what
    `refine-<split>.json` holds, and "predictions" {row name: (N, 2)} on the subset's rows."""
    from tqdm.auto import tqdm

    from dreamnav_jax.coarse import homography
    from dreamnav_jax.coarse.evaluate import snap_predictions
    from dreamnav_jax.coarse.train import load_data, load_trained, predict_rows
    from dreamnav_jax.data import loader
    from dreamnav_jax.data.images import image_cache
    from dreamnav_jax.refine.evaluate import true_views
    from dreamnav_jax.refine.inference import load_world_params
    from dreamnav_jax.training import last_validation

    workdir = Path(workdir)
    world_config = dataclasses.replace(config.world, data_root=config.data_root,
                                       vae=dataclasses.replace(config.world.vae, data_root=config.data_root))
    world_params = load_world_params(world_config, config.world_workdir)
    index = dataset.load_index(config.data_root, config.split, progress=progress)
    rng = np.random.default_rng(config.seed)
    n = len(index) if config.pairs == 0 else min(config.pairs, len(index))
    rows = np.sort(rng.choice(len(index), size=n, replace=False))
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
    coarse = predict_rows(fns, coarse_params, loader.PairSource(data.index, data.images, data.features), rows,
                          coarse_config.batch_size).astype(np.float32)
    validation = last_validation(config.coarse_workdir)
    sigmas = (float(validation["mae_heading_deg"]), float(validation["mae_range_m"]))
    geometric, fitted = homography.predict_pairs(data.index, data.features, coarse_config.coarse.cues, rows,
                                                 progress=progress)
    geometric = geometric.astype(np.float32)

    images = image_cache(index, world_config.image_px, progress=progress)
    render_px = int(np.asarray(dataset.load_image(index.image_path(int(index.image_a[0])))).shape[0])
    scenes = (Path(config.data_root) / f"{config.split}{dataset.TOUR_SUFFIX}" / index.buildings[index.building[rows[0]]]
              / "scene.json").is_file()
    methods = [m for m in config.methods if (scenes and gt is not None) or not m.startswith("oracle/")]
    skipped = sorted(set(config.methods) - set(methods))
    if skipped:
        print(f"no scene files or labels in {config.split}: skipping {', '.join(skipped)} (the oracle needs the "
              "synthetic world)")

    predictions = {"Stage I": coarse, "Stage I + snap": snap_predictions(coarse, validation), "geometric": geometric}
    extra: dict[str, dict] = {}
    shown: list[dict] = []
    drawn = next((m for m in methods if m == "imagine/grid"), None) if config.pictures and gt is not None else None
    for method in methods:
        score, _, kind = method.partition("/")
        candidates = candidate_set(kind, coarse, lattice_k=config.lattice_k, sigmas=sigmas, geometric=geometric,
                                   fitted=fitted)
        run = compiled_refine(score, config.ddim_steps, config.eta, config.denoise_draws, tuple(config.denoise_t_range),
                              method == drawn, world_config.world.warp_hfov_deg, kind == "all")
        chosen = np.zeros((n, 2), np.float32)
        seconds = 0.0  # refine calls and (oracle) renders, not the compilation
        batches = tqdm(range(0, n, config.batch_pairs), desc=f"refine {method}", disable=not progress, leave=False)
        for number, start in enumerate(batches):
            started = time.perf_counter()
            batch = np.arange(start, min(start + config.batch_pairs, n))
            pad = np.concatenate([batch, np.full(config.batch_pairs - len(batch), batch[-1])])  # one compiled shape
            a, b = index.image_a[rows[pad]], index.image_b[rows[pad]]
            views = None
            if score == "oracle":
                views = jnp.asarray(np.stack([true_views(
                    Path(config.data_root), config.split, index.buildings[index.building[rows[i]]],
                    int(source_frame[i]), candidates[i], render_px, world_config.image_px) for i in pad]))
            key = jax.random.fold_in(jax.random.key(config.seed), start)
            args = (world_params, jnp.asarray(images[a]), jnp.asarray(images[b]), jnp.asarray(candidates[pad]), key,
                    views)
            if number == 0:  # compile on the first batch, outside the timing
                prepared = time.perf_counter() - started
                jax.block_until_ready(run(*args))
                started = time.perf_counter() - prepared
            result = run(*args)
            chosen[batch] = np.asarray(result.action)[: len(batch)]
            seconds += time.perf_counter() - started
            for j, i in enumerate(batch):
                if method == drawn and len(shown) < config.pictures:
                    building = index.buildings[index.building[rows[i]]]
                    shown.append({
                        "source": np.asarray(images[a[j]]), "target": np.asarray(images[b[j]]),
                        "views": np.asarray(from_signed_unit(result.images[j])), "scores": np.asarray(result.scores[j]),
                        "candidates": candidates[i], "chosen": int(result.index[j]), "label": gt[i],
                        "rendered": true_views(Path(config.data_root), config.split, building, int(source_frame[i]),
                                               candidates[i], render_px, world_config.image_px) if scenes else None,
                        "title": f"{building} frame {int(source_frame[i])}"})
        name = f"Stage I + {method}"
        predictions[name] = chosen
        extra[name] = {"seconds_per_pair": seconds / n}
        if gt is not None:
            errors = metrics.polar_error_m(candidates.reshape(-1, 2), np.repeat(gt, candidates.shape[1], axis=0))
            errors = errors.reshape(n, -1)
            picked = metrics.polar_error_m(chosen, gt)
            extra[name].update(selector_accuracy=float(np.mean(np.isclose(picked, errors.min(axis=1), atol=1e-3))),
                               truth_in_candidates=float(np.mean(errors.min(axis=1) < 1e-3)))
    workdir.mkdir(parents=True, exist_ok=True)
    config_lib.write_record(workdir, config)  # so that `refine-eval --workdir` alone can run it again
    if gt is None:
        return _write_unlabelled(config, workdir, index, subset, predictions, extra)

    rng = np.random.default_rng(config.seed + 1)
    base = per_pair_errors(coarse, gt)
    table = {}
    for name, pred in predictions.items():
        row = metrics.summarize(pred, gt, source_frame)
        row.update(extra.get(name, {}))
        if name != "Stage I":
            ours = per_pair_errors(pred, gt)
            row["vs_stage1_95"] = {k: _paired_interval(ours[k], base[k], rng, config.bootstrap) for k in base}
        table[name] = row
        save_predictions(workdir / f"predictions-{config.split}-{_slug(name)}.npz", subset, pred[:, 0], pred[:, 1])
    result = {"split": config.split, "pairs": int(n), "rows": [int(r) for r in rows], "lattice_sigmas": list(sigmas),
              "geometric_fitted": float(np.mean(fitted)), "ddim_steps": config.ddim_steps,
              "denoise_draws": config.denoise_draws, "table": table}
    text = format_report(result)
    write_text_atomic(workdir / f"refine-{config.split}.json", json.dumps(result, indent=2) + "\n")
    write_text_atomic(workdir / f"refine-{config.split}.txt", text + "\n")
    print(text)
    if shown:
        plot_refine(shown, workdir / f"refine-{config.split}.png")
        print(f"wrote {workdir}/refine-{config.split}.json, .txt, .png and the rows' predictions")
    return {**result, "predictions": predictions}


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
    lines = [f"refine on {result['pairs']} seeded pairs of {result['split']} (the same pairs for every row; DDIM "
             f"{result['ddim_steps']} steps, {result['denoise_draws']} denoising draws; lattice sigmas "
             f"{result['lattice_sigmas'][0]:.1f} deg, {result['lattice_sigmas'][1]:.1f} m; geometric fit on "
             f"{result['geometric_fitted']:.0%} of the pairs)",
             metrics.metrics_table(table), "",
             f"{'':34s} {'selector acc':>12s} {'truth in set':>12s} {'s/pair':>7s}   "
             "95 % interval of the change vs Stage I: MAE_H (deg), MAE_R (m), SR polar (points)"]
    for name, row in table.items():
        if "selector_accuracy" not in row:
            continue
        ci = row["vs_stage1_95"]
        lines.append(f"{name:34s} {row['selector_accuracy']:12.1%} {row['truth_in_candidates']:12.1%} "
                     f"{row['seconds_per_pair']:7.2f}   [{ci['mae_heading_deg'][0]:+.1f}, {ci['mae_heading_deg'][1]:+.1f}]"
                     f"  [{ci['mae_range_m'][0]:+.1f}, {ci['mae_range_m'][1]:+.1f}]"
                     f"  [{100 * ci['sr_polar'][0]:+.1f}, {100 * ci['sr_polar'][1]:+.1f}]")
    return "\n".join(lines)

