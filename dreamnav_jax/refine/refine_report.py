"""refine-eval's report: the table of every row beside Stage I on the same pairs (the benchmark's metrics, the
selection's figures, paired bootstrap intervals of the differences to Stage I), its text, and the 3×3 figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dreamnav_jax.pairuav import metrics


def comparison_table(predictions: dict, gt: np.ndarray, source_frame: np.ndarray, extra: dict, *,
                     rng: np.random.Generator, resamples: int) -> dict:
    """{row name: `metrics.summarize` of its predictions (N, 2), its `extra` figures, and "vs_stage1_95", the 95 %
    paired bootstrap interval of each metric's change against the row "Stage I" (which every table holds)}."""
    base = per_pair_errors(predictions["Stage I"], gt)
    table = {}
    for name, pred in predictions.items():
        row = metrics.summarize(pred, gt, source_frame)
        row.update(extra.get(name, {}))
        if name != "Stage I":
            ours = per_pair_errors(pred, gt)
            row["vs_stage1_95"] = {k: paired_interval(ours[k], base[k], rng, resamples) for k in base}
        table[name] = row
    return table


def paired_interval(a: np.ndarray, b: np.ndarray, rng: np.random.Generator, resamples: int) -> list[float]:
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


def row_slug(name: str) -> str:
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
        if "combine_weight" in row:
            fig = row["combine_figures"]
            line += (f"   second scorer x {row['combine_weight']:.3g} (on {fig['pairs']} held-out pairs: SR polar "
                     f"{fig['sr_polar']:.1%})")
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
