"""The demo's report: `<out>/report.md`, with its figures beside it (`fig-*.png`), written at the end of `make demo`.

It holds the settings and data sizes, the time each phase took, Stage I's table on the whole test split, the
demo's table on the refine subset (the paper's ablation order, then the baselines and the rows past the paper),
the closed-loop table, and the figures: every model's training curves, the error histograms per method, the 3×3
imagination figure with the true views, the overhead map of a few test pairs with each method's predicted
target position, and closed-loop trajectories.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from dreamnav_jax.fileio import atomic_path, write_text_atomic
from dreamnav_jax.pairuav import dataset, geometry, metrics

# the methods drawn in the error histograms and on the overhead map: (row name in the subset table, short label)
DRAWN = (("(a) RGB ResNet, plain angle", "RGB ResNet"),
         ("(c) dual-cue ViT, trig = Stage I", "Stage I"),
         ("(c) + Stage II: imagine x 3x3 grid = DreamNav", "Stage I + II"),
         ("(d) geometric, no training", "geometric"),
         ("(c) + denoise x lattice & geometric", "denoise x hybrid"))


def markdown_table(rows: dict[str, dict]) -> str:
    """The benchmark's columns (`metrics.METRIC_COLUMNS`) as a Markdown table, one row per named metrics dict."""
    header = ["", *(h for _, h, _ in metrics.METRIC_COLUMNS), "n"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, m in rows.items():
        cells = [("-" if m.get(k) is None or m.get(k) != m.get(k) else fmt.format(m[k]).replace("%", ""))
                 for k, _, fmt in metrics.METRIC_COLUMNS]
        lines.append("| " + " | ".join([name, *cells, str(m.get("n", ""))]) + " |")
    return "\n".join(lines)


def _savefig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)


def plot_training_curves(runs: list[tuple[str, Path, str, str]], path: Path) -> None:
    """One column per run (title, workdir, training-loss key, validation key): the training loss (log scale, and
    its running mean) above the validation metric, both against the step, from each run's `log.jsonl`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dreamnav_jax.run_log import read_log

    fig, axes = plt.subplots(2, len(runs), figsize=(3.3 * len(runs), 5.6), squeeze=False)
    for col, (title, workdir, train_key, val_key) in enumerate(runs):
        records = read_log(workdir / "log.jsonl") if (workdir / "log.jsonl").is_file() else []
        train = [(r["step"], r[train_key]) for r in records if r.get("kind") == "train" and train_key in r]
        val = [(r["step"], r[val_key]) for r in records if r.get("kind") == "val" and val_key in r]
        top, bottom = axes[0, col], axes[1, col]
        if train:
            steps, values = np.array(train).T
            top.plot(steps, values, lw=0.7, alpha=0.5)
            k = max(1, len(values) // 10)
            # a run that logged once (QUICK's 10-step finetune) draws a point: one point makes no line
            top.plot(steps[k - 1:], np.convolve(values, np.ones(k) / k, mode="valid"), lw=1.5,
                     marker="o" if len(values) == 1 else None, ms=4)
            top.set_yscale("log" if np.all(values > 0) else "linear")
        top.set_title(f"{title}\ntraining {train_key}", fontsize=8)
        if val:
            steps, values = np.array(val).T
            bottom.plot(steps, values, "o-", ms=3)
        bottom.set_title(f"validation {val_key}", fontsize=8)
        bottom.set_xlabel("step", fontsize=8)
        for ax in (top, bottom):
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    fig.tight_layout()
    _savefig(fig, path)


def plot_error_histograms(predictions: dict[str, np.ndarray], gt: np.ndarray, path: Path) -> None:
    """Signed heading errors (wrapped, degrees) and range errors (metres) of each method on the same pairs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    heading_bins, range_bins = np.linspace(-180, 180, 37), np.linspace(-135, 135, 28)
    for label, pred in predictions.items():
        heading = geometry.wrap180(pred[:, 0] - gt[:, 0])
        rng = pred[:, 1] - gt[:, 1]
        axes[0].hist(heading, bins=heading_bins, histtype="step", lw=1.6,
                     label=f"{label} (MAE {np.mean(np.abs(heading)):.1f})")
        axes[1].hist(rng, bins=range_bins, histtype="step", lw=1.6, label=f"{label} (MAE {np.mean(np.abs(rng)):.1f})")
    axes[0].set_xlabel("heading error, predicted − true (deg, wrapped)")
    axes[1].set_xlabel("range error, predicted − true (m)")
    for ax in axes:
        ax.set_ylabel("pairs")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"errors per method on the same {len(gt)} test pairs", fontsize=10)
    fig.tight_layout()
    _savefig(fig, path)


def plot_overhead(scenes: list, pairs: list[dict], predictions: dict[str, np.ndarray], path: Path) -> None:
    """The paper's overhead figure: per pair, the scene from above with the source, the true target and each
    method's predicted target position (the source's orbit state moved by the predicted action).

    pairs: [{"row": i (into the predictions), "frame_a", "frame_b", "title"}]; scenes: one per pair."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dreamnav_jax.synth.world import draw_map

    fig, axes = plt.subplots(1, len(pairs), figsize=(4.8 * len(pairs), 6.0), squeeze=False)
    markers = "ovD^P"
    orbit = geometry.camera_position(*geometry.step_state(np.linspace(0, geometry.frame_step(geometry.NUM_FRAMES), 400)))
    for ax, scene, pair in zip(axes[0], scenes, pairs):
        draw_map(ax, scene)
        ax.plot(orbit[:, 0], orbit[:, 1], color="white", lw=0.6, alpha=0.5)
        state = geometry.orbit_state(pair["frame_a"])
        src = geometry.camera_position(*state)
        tgt = geometry.camera_position(*geometry.orbit_state(pair["frame_b"]))
        ax.scatter([src[0]], [src[1]], marker="s", s=70, color="white", edgecolor="black", zorder=4, label="source")
        ax.scatter([tgt[0]], [tgt[1]], marker="*", s=220, color="yellow", edgecolor="black", zorder=4,
                   label="true target")
        for m, (label, pred) in enumerate(predictions.items()):
            h, r = pred[pair["row"]]
            p = geometry.camera_position(*geometry.apply_action(state, h, r))
            error = float(np.linalg.norm(p - tgt))
            ax.scatter([p[0]], [p[1]], marker=markers[m % len(markers)], s=55, zorder=5, edgecolor="black",
                       label=f"{label} ({error:.0f} m)")
        ax.set_xlim(-230, 230)
        ax.set_ylim(-230, 230)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(pair["title"], fontsize=9)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, frameon=False)
    fig.suptitle("predicted target positions seen from above (3-D error to the true target in brackets)", fontsize=10)
    fig.tight_layout()
    _savefig(fig, path)


def _settings(config, exps: dict, result: dict) -> list[str]:
    rows, vae, pre, fine = exps["rows"], exps["vae"], exps["pretrain"], exps["finetune"]
    refine, servo = exps["refine"], exps["servo"]
    lines = ["| split | buildings | images | pairs | image size |", "|---|---|---|---|---|"]
    lines += [f"| {d['split']} | {d['buildings']} | {d['images']:,} | {d['pairs']:,} | {', '.join(d['image_sizes'])} |"
              for d in result["data"]]
    lines += ["", f"Training buildings: {config.train_buildings} ({config.val_buildings} of them held out for "
              f"validation); test: {config.test_buildings} building(s) of unseen campus styles; rendered at "
              f"{config.size_px} px, seeds {config.seed} (train) and {config.test_seed} (test).", "",
              "| model | experiment | steps | batch | input |", "|---|---|---|---|---|"]
    for name, filename in config.rows:
        e = rows[filename]
        lines.append(f"| {name} | `{filename}` | {e.steps} | {e.batch_size} | {e.coarse.inputs}, {e.coarse.backbone}, "
                     f"{e.coarse.image_px} px, {e.coarse.angle_loss} loss |")
    lines.append(f"| VAE | `synth_vae.py` | {vae.steps} | {vae.batch_size} | {vae.image_px} px, channels "
                 f"{tuple(vae.vae.block_out_channels)} |")
    if "lattice" in exps:
        e = exps["lattice"]
        lines.append(f"| (c') + lattice head (past the paper) | `{e.name}.py` | {e.steps} | {e.batch_size} | as (c), "
                     f"cross-entropy weight {e.coarse.lattice_weight:g} |")
    for label, e in (("world model, pretrain", pre), ("world model, finetune (the paper's)", fine),
                     ("geometry-aware world model (past the paper)", exps["geometry"])):
        lines.append(f"| {label} | `{e.name}.py` | {e.steps} | {e.batch_size} | UNet "
                     f"{tuple(e.world.unet.block_out_channels)}, {e.world.diffusion.prediction_type}, LoRA rank "
                     f"{e.world.lora.rank}, hint {e.world.hint}, concat {e.world.concat} |")
    if "verifier" in exps:
        e = exps["verifier"]
        lines.append(f"| learned verifier (past the paper) | `{e.name}.py` | {e.steps} | {e.batch_size} pairs × "
                     f"{e.negatives + 1} labels | CNN {tuple(e.channels)}, {e.image_px} px, {e.train_pairs} pairs |")
    lines += ["", f"Refine: {refine.pairs} seeded pairs of `{refine.split}`, DDIM {refine.ddim_steps} steps, "
              f"{refine.denoise_draws} denoising draws, lattice K = {refine.lattice_k}. Servo: {servo.episodes} "
              f"episodes, at most {servo.max_steps} steps, stop below {servo.stop_heading_deg:g}° and "
              f"{servo.stop_range_m:g} m, actuator noise {servo.noise_heading_deg:g}° / {servo.noise_range_m:g} m."]
    return lines


def _fidelity_table(world: dict) -> list[str]:
    """eval-world's figures of each world model, per split: PSNR and SSIM at the true action beside copying the source,
    the warp, the warp through the VAE and the VAE, and the pose sensitivity with its interval (the model's, then the warp's)."""
    if not world:
        return ["(no fidelity test in this run)"]
    lines = ["| world model | split | PSNR model / copy / warp / VAE(warp) / VAE (dB) | SSIM model / copy / warp / VAE(warp) / VAE | "
             "pose sensitivity model [95 %] | warp |", "|---|---|---|---|---|---|"]
    for name, report in world.items():
        for split, r in report["splits"].items():
            refs = ("model", "copy", "warp", "warp_vae", "vae")
            psnr = " / ".join(f"{r['psnr_db'][k]['mean']:.2f}" for k in refs)
            ssim = " / ".join(f"{r['ssim'][k]['mean']:.3f}" for k in refs)
            sens = r["pose_sensitivity"]
            lo, hi = sens["model"]["interval_95"]
            lines.append(f"| {name} | {split} ({r['pairs']} pairs) | {psnr} | {ssim} | {100 * sens['model']['mean']:.1f} "
                         f"% [{100 * lo:.0f}, {100 * hi:.0f}] | {100 * sens['warp']['mean']:.1f} % |")
    return lines


def _extra_block(out: Path, exps: dict, key: str, filename: str, caption: str) -> list[str]:
    """A caption and the text table of a run beside the main ones (`exps[key]`'s workdir), when it has one."""
    if key not in exps or not (out / exps[key].name / filename).is_file():
        return []
    return [caption, "", "```", (out / exps[key].name / filename).read_text().rstrip(), "```", ""]


def _choices_block(choices: dict) -> list[str]:
    """Every setting chosen on held-out training buildings, with the figures it was chosen by: the test pairs above
    only score."""
    if not choices:
        return []
    lines = ["## Choices made on held-out training buildings", "",
             "Each setting below was chosen on pairs of the training campuses' held-out buildings, never on the test "
             "pairs (`choices` in metrics.json). Figures: SR polar and the mean polar error of each option there.", "",
             "| choice | value | chosen on | options (SR polar, mean polar error) |", "|---|---|---|---|"]
    for name, choice in choices.items():
        figures = choice.get("figures", {})
        if name.startswith(("likelihood_weight", "combine_weight")):  # its figures: the weight's validation statistics
            shown = ", ".join(f"{k} {v:.3g}" for k, v in figures.items() if isinstance(v, (int, float)))
        else:
            shown = "; ".join(f"{k}: {100 * v['sr_polar']:.1f} %, {v['mean_polar_error_m']:.1f} m"
                              for k, v in figures.items() if isinstance(v, dict) and "sr_polar" in v)
        value = choice.get("value")
        value = f"{value:.4g}" if isinstance(value, float) else f"`{value}`"
        lines.append(f"| {name} | {value} | {choice.get('chosen_on', '')} | {shown} |")
    return lines + [""]


def write_report(out: Path, config, exps: dict, result: dict, predictions: dict[str, np.ndarray]) -> Path:
    """Writes `<out>/report.md` and its figures from a finished demo (`demo.run_demo`'s results); returns its path.

    predictions: the subset table's rows {name: (N, 2)} on the refine subset."""
    from dreamnav_jax.synth import world

    out = Path(out)
    refine, servo = exps["refine"], exps["servo"]
    figures = {}

    runs = [(name.split(",")[0] if "Stage I" not in name else "Stage I (dual-cue ViT)", out / exps["rows"][f].name,
             "loss", "mae_heading_deg") for name, f in config.rows]
    runs += [("VAE", out / exps["vae"].name, "loss", "psnr_db"),
             ("world model, pretrain", out / exps["pretrain"].name, "loss", "val_loss"),
             ("world model, finetune", out / exps["finetune"].name, "loss", "val_loss"),
             ("geometry-aware world model", out / exps["geometry"].name, "loss", "val_loss")]
    if "verifier" in exps:
        runs.append(("learned verifier", out / exps["verifier"].name, "loss", "val_loss"))
    plot_training_curves(runs, out / "fig-curves.png")
    figures["curves"] = "fig-curves.png"

    index = dataset.load_index(refine.data_root, refine.split, progress=False)
    rows = np.asarray(result["refine"]["rows"])
    gt = dataset.load_labels(index)[0][rows]
    drawn = {label: predictions[name] for name, label in DRAWN if name in predictions}
    plot_error_histograms(drawn, gt, out / "fig-errors.png")
    figures["errors"] = "fig-errors.png"

    tour = Path(refine.data_root) / f"{refine.split}{dataset.TOUR_SUFFIX}"
    shown = [{"row": i, "frame_a": int(index.frame_a[rows[i]]), "frame_b": int(index.frame_b[rows[i]]),
              "building": index.buildings[index.building[rows[i]]]}
             for i in np.unique(np.linspace(0, len(rows) - 1, min(3, len(rows))).astype(int))]  # spread over the subset
    for pair in shown:
        pair["title"] = f"{pair['building']}: frame {pair['frame_a']} -> {pair['frame_b']}"
    if shown and (tour / shown[0]["building"] / world.SCENE_FILE).is_file():
        scenes = [world.load_scene(tour / p["building"] / world.SCENE_FILE)[0] for p in shown]
        plot_overhead(scenes, shown, drawn, out / "fig-overhead.png")
        figures["overhead"] = "fig-overhead.png"
    for key, source in (("imagination", out / refine.name / f"refine-{refine.split}.png"),
                        ("world", out / exps["geometry"].name / "world-test_labelled.png"),
                        ("world-paper", out / exps["finetune"].name / "world-test_labelled.png"),
                        ("servo", out / servo.name / f"servo-{servo.split}.png"),
                        ("reliability", out / exps["lattice"].name / "reliability-test.png" if "lattice" in exps
                         else out / "none")):
        if source.is_file():
            shutil.copyfile(source, out / f"fig-{key}.png")
            figures[key] = f"fig-{key}.png"

    seconds = result["phase_seconds"]
    lines = ["# DreamNav demo report", ""]
    if result["quick"]:
        lines += ["**QUICK run (`make demo QUICK=1`): the same pipeline at toy scale, tiny models and a few training "
                  "steps each. Its numbers are not meant to mean anything; they show that every step runs.**", ""]
    lines += ["Written by `make demo`; every number below was measured in this run. Synthetic data in the PairUAV "
              "layout (the real images cannot be downloaded here), CPU-sized models, one seed: not the paper's scale.",
              "", "## Settings and data", "", *_settings(config, exps, result), "",
              "## Time per phase", "", "Compiling: JAX's tracing, lowering and XLA compiles (or their loads from the "
              "persistent cache, `dreamnav_jax/compiles.py`) within the phase.", "",
              "| phase | seconds | of it compiling | programs compiled (from the cache) | expected |",
              "|---|---|---|---|---|"]
    expected, compiling = dict(config.expected_s), result.get("phase_compiling", {})
    for name, s in seconds.items():
        spent = compiling.get(name, {"seconds": float("nan"), "compiles": 0, "cache_hits": 0})
        lines.append(f"| {name} | {s:.0f} | {spent['seconds']:.0f} | {spent['compiles']} ({spent['cache_hits']}) | "
                     f"{expected.get(name, float('nan')):.0f} |")
    lines += [f"| **total** (without the install) | **{result['seconds']:.0f}** ({result['seconds'] / 60:.1f} min) | "
              f"{sum(c['seconds'] for c in compiling.values()):.0f} | | {result.get('expected_seconds', float('nan')):.0f} |", "",
              *(["Two processes shared the cores (`demo.Beside`): phases 5 to 9 ran in the second beside 3 and 4, "
                 "whose times they overlap, and the posterior's refine-eval and servo ran there beside the others "
                 "(their phases' compiling is both processes'). So the phases add up to more than the total, and the seconds "
                 "per pair and per servo step below were measured with the cores shared.", ""]
                if config.side_by_side else []),
              f"## The demo's table: {result['subset_pairs']} seeded pairs of `{result['subset_split']}`", "",
              "The paper's ablation order (RGB ResNet, + trig, Stage I, Stage I + II), then the baselines, then the rows "
              "past the paper (the snap to the label lattice; the `denoise` scorer; the lattice-and-geometric candidate "
              "set) and the upper bounds of a perfect world model (`oracle`: the synthetic world's true views).", "",
              markdown_table(result["subset"]), "",
              "Stage II's details (selector accuracy, whether the truth was among the candidates, seconds per pair, "
              "paired bootstrap intervals of each change against Stage I):", "", "```",
              (out / refine.name / f"refine-{refine.split}.txt").read_text().rstrip(), "```", "",
              *_extra_block(out, exps, "refine_posterior", f"refine-{refine.split}.txt",
                            "The posterior rows' own refine-eval (the lattice Stage I (c') as the prior and its "
                            "candidates, the geometry-aware world model; the intervals are against (c')'s regression, "
                            "the posterior's weight chosen on held-out training buildings):"),
              f"## Stage I on the whole test split ({result['test'][next(iter(result['test']))].get('n', '')} pairs)",
              "", markdown_table(result["test"]), "",
              "## The world models' fidelity", "", *_fidelity_table(result.get("world", {})), "",
              "## Closed-loop servoing", "", "```", (out / servo.name / f"servo-{servo.split}.txt").read_text().rstrip(),
              "```", "",
              *_extra_block(out, exps, "servo_posterior", f"servo-{servo.split}.txt",
                            "The same episodes with the lattice Stage I (c') and the refine policy chosen on held-out "
                            f"buildings (`{result.get('choices', {}).get('servo_policy', {}).get('value', 'none')}`, "
                            "the geometry-aware world model; see the choices below):"),
              "One-step numbers are the first action of each episode alone (what the benchmark scores); the closed loop "
              "executes actions until one is below the stop thresholds or the step limit.", "",
              *_choices_block(result.get("choices", {})), "## Figures", ""]
    captions = {
        "curves": "Training curves of every model: the training loss (faint: each logged step; bold: running mean) "
                  "and the validation metric (Stage I rows: MAE_H on the held-out buildings; VAE: PSNR; world model: "
                  "L_diff at fixed draws).",
        "errors": "Signed heading and range errors of each method on the refine subset.",
        "imagination": "The paper's 3×3 figure: for a few test pairs, the source and target, the nine imagined views "
                       "(red: chosen; green: nearest the truth; gold: both) and the synthetic world's true views at the same "
                       "nine actions.",
        "world": "The geometry-aware world model on the unseen test campuses: per pair, the source, the protocol's "
                 "warp at the true action, the imagined view there, the true view and the VAE's reconstruction of it; "
                 "below, one wrong action of each kind of the pose test, imagined beside its true render.",
        "world-paper": "The same for the paper's build (pretrain + the paper's finetune).",
        "overhead": "The overhead figure: the scene from above with the source, the true target and each method's "
                    "predicted target position.",
        "servo": "Closed-loop trajectories on the map: each policy's positions step by step, along the orbit.",
        "reliability": "Calibration of the lattice head (c') on the whole test split: per bin of top-1 probability, "
                       "its accuracy against the mean confidence (the diagonal is perfect calibration).",
    }
    for key, name in figures.items():
        lines += [f"![{key}]({name})", "", captions[key], ""]
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path
