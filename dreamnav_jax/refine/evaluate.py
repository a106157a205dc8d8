"""How good the world model's imagination is, measured against the truth the synthetic world can render.

    dreamnav eval-world --config experiments/synth_world_finetune.py [--split test_labelled] [--pairs 32]

For seeded pairs of a labelled split whose buildings have a `scene.json` (the synthetic world's), it
imagines (DDIM, η = 0, one initial noise per pair shared by all its candidates) the view after
  (a) the true action, scored against the target image (PSNR, SSIM), beside two references: "copy the
      source" (the floor a world model must beat) and the VAE's reconstruction of the target (the
      ceiling: what the decoder can show at all);
  (b) each action of the paper's 3×3 grid around the true action (±10°, ±1.5 m), scored against the
      true render at that action;
and measures pose sensitivity: the fraction of (pair, wrong action) where the view imagined at the true
action is closer (MSE) to the target than the one imagined at the wrong action (50 % for a model that
ignores the pose), the wrong actions being the grid's eight off-centre ones and ±30° of heading.
Writes `<workdir>/world-<split>.json` and `<workdir>/world-<split>.png`.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax.data import loader
from dreamnav_jax.data.images import from_signed_unit, image_cache, to_signed_unit
from dreamnav_jax.errors import DataError
from dreamnav_jax.fileio import atomic_path, write_text_atomic
from dreamnav_jax.pairuav import dataset, geometry
from dreamnav_jax.refine import autoencoder, fidelity
from dreamnav_jax.refine.inference import grid_offsets, imagine_views, load_world_params
from dreamnav_jax.refine.model import make_functions
from dreamnav_jax.refine.train import WorldTrainConfig, load_vae

EXTRA_WRONG_HEADING_DEG = (-30.0, 30.0)


def make_imagine(*, steps: int, eta: float = 0.0):
    """imagine(params: WorldParams, hint (B, H, W, 3) uint8, heading_deg (B,), range_m (B,), x_T (B, h, w, C), key)
    → views (B, H, W, 3) in [−1, 1]: `refine.imagine_views`, jitted (the weights are arguments, not constants
    baked into the compiled function)."""
    return jax.jit(functools.partial(imagine_views, steps=steps, eta=eta))


@functools.lru_cache(maxsize=4)
def _device_scene(scene_path: str):
    from dreamnav_jax.synth import world

    return world.to_device(world.load_scene(scene_path)[0])


def true_views(root: Path, split: str, building: str, source_frame: int, actions: np.ndarray, size_px: int,
               out_px: int) -> np.ndarray:
    """The synthetic world's renders after `actions` (K, 2) from a source frame: (K, out_px, out_px, 3) uint8,
    rendered at the data's size and resized as the image cache resizes."""
    import cv2

    from dreamnav_jax.synth.render import render_orbit, to_uint8

    scene_path = root / f"{split}{dataset.TOUR_SUFFIX}" / building / "scene.json"
    if not scene_path.is_file():
        raise DataError(f"{scene_path} does not exist: eval-world needs the synthetic world's scene files "
                        "(a real PairUAV split has none)")
    scene = _device_scene(str(scene_path))
    azimuth, distance = geometry.apply_action(geometry.orbit_state(source_frame), actions[:, 0], actions[:, 1])
    images = to_uint8(render_orbit(scene, azimuth, distance, size_px=size_px))
    interpolation = cv2.INTER_AREA if size_px > out_px else cv2.INTER_LINEAR  # as data.images.image_cache
    return np.stack([cv2.resize(im, (out_px, out_px), interpolation=interpolation) for im in images])


def conditioning_losses(fns, params, source, rows, batch_size: int, seed: int, draws: int = 4) -> dict:
    """L_diff at fixed (t, ε) draws with each pair's own hint and pose, with another pair's hint, and with
    another pair's pose (rolled by one within the batch; give `rows` in random order, so that the next pair
    is an unrelated one). A model that uses a condition denoises worse without its own: the ratios say how
    much each condition is used (1.0: not at all)."""
    sums = {"own": 0.0, "other_hint": 0.0, "other_pose": 0.0}
    count = 0.0
    for i, batch in enumerate(loader.eval_batches(source, batch_size, rows)):
        weight = float(batch["weight"].sum())
        batch = {k: jnp.asarray(v) for k, v in batch.items() if k in ("src_rgb", "tgt_latent", "heading_deg",
                                                                      "range_m", "weight")}
        roll = lambda x: jnp.roll(x, 1, axis=0)  # noqa: E731
        variants = {"own": batch, "other_hint": {**batch, "src_rgb": roll(batch["src_rgb"])},
                    "other_pose": {**batch, "heading_deg": roll(batch["heading_deg"]), "range_m": roll(batch["range_m"])}}
        for d in range(draws):  # the same (t, ε) draws for the three variants, several per pair
            key = jax.random.fold_in(jax.random.key(seed), i * draws + d)
            for name, variant in variants.items():
                sums[name] += float(fns.noise_loss(params, variant, key)) * weight
        count += weight * draws
    means = {f"loss_{name}": total / max(count, 1.0) for name, total in sums.items()}
    return {**means, "hint_gain": means["loss_other_hint"] / means["loss_own"],
            "pose_gain": means["loss_other_pose"] / means["loss_own"]}


def evaluate_world(config: WorldTrainConfig, workdir: str | Path, split: str = "test_labelled", *, pairs: int = 32,
                   ddim_steps: int = 20, seed: int = 0, pictures: int = 3, progress: bool = True) -> dict:
    """The fidelity report of a trained world model on `pairs` seeded pairs of `split` (see the module)."""
    from tqdm.auto import tqdm

    workdir = Path(workdir)
    vae = load_vae(config)
    world_params = load_world_params(config, workdir)
    graphdef, params = world_params.world_graphdef, world_params.world
    index = dataset.load_index(config.data_root, split, progress=progress)
    if not index.labelled:
        raise DataError(f"split {split!r} of {config.data_root} is unlabelled; eval-world needs labels "
                        "(the synthetic masked test split has a labelled copy, test_labelled)")
    images = image_cache(index, config.image_px, progress=progress)
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(len(index), size=min(pairs, len(index)), replace=False))
    imagine = make_imagine(steps=ddim_steps)
    offsets = grid_offsets()
    wrong = np.concatenate([offsets[np.arange(9) != 4], [(h, 0.0) for h in EXTRA_WRONG_HEADING_DEG]]).astype(np.float32)
    actions_per_pair = np.concatenate([offsets, wrong[8:]])  # the grid (centre = truth), then the extra wrong ones
    k = len(actions_per_pair)
    side = config.image_px // config.vae.vae.downsample_factor
    render_px = int(np.asarray(dataset.load_image(index.image_path(int(index.image_a[0])))).shape[0])
    scores = {name: [] for name in ("psnr_true", "ssim_true", "psnr_copy", "ssim_copy", "psnr_vae", "ssim_vae",
                                    "psnr_grid", "ssim_grid", "psnr_grid_pose_ignored", "psnr_grid_target_copy")}
    sensitive, grid_picks_truth, shown = [], [], []
    for row in tqdm(rows, desc="eval-world", disable=not progress, leave=False):
        a, b = int(index.image_a[row]), int(index.image_b[row])
        label = np.array([index.heading_deg[row], index.range_m[row]], np.float32)
        actions = label[None] + actions_per_pair
        source, target = np.asarray(images[a]), np.asarray(images[b])
        x_T = jnp.broadcast_to(jax.random.normal(jax.random.key(seed * 100_003 + int(row)), (side, side,
                                                 config.world.unet.in_channels)), (k, side, side,
                                                                                  config.world.unet.in_channels))
        views = imagine(world_params, jnp.broadcast_to(source, (k,) + source.shape), jnp.asarray(actions[:, 0]),
                        jnp.asarray(actions[:, 1]), x_T, jax.random.key(int(row)))
        truth = to_signed_unit(target)[None]
        at_true = views[4:5]
        scores["psnr_true"].append(float(fidelity.psnr_db(at_true, truth)[0]))
        scores["ssim_true"].append(float(fidelity.ssim(at_true, truth)[0]))
        copy = to_signed_unit(source)[None]
        scores["psnr_copy"].append(float(fidelity.psnr_db(copy, truth)[0]))
        scores["ssim_copy"].append(float(fidelity.ssim(copy, truth)[0]))
        recon = autoencoder.reconstruct(vae.graphdef, vae.params, truth)
        scores["psnr_vae"].append(float(fidelity.psnr_db(recon, truth)[0]))
        scores["ssim_vae"].append(float(fidelity.ssim(recon, truth)[0]))
        building = index.buildings[index.building[row]]
        rendered = true_views(Path(config.data_root), split, building, int(index.frame_a[row]), actions[:9], render_px,
                              config.image_px)
        rendered_signed = to_signed_unit(rendered)
        scores["psnr_grid"].append(float(jnp.mean(fidelity.psnr_db(views[:9], rendered_signed))))
        scores["ssim_grid"].append(float(jnp.mean(fidelity.ssim(views[:9], rendered_signed))))
        # references for the grid: a model that ignores the pose (its true-action view for every candidate),
        # and the target itself copied to every candidate; the ±10°, ±1.5 m renders are all near the target
        scores["psnr_grid_pose_ignored"].append(float(jnp.mean(fidelity.psnr_db(
            jnp.broadcast_to(views[4:5], (9,) + views.shape[1:]), rendered_signed))))
        scores["psnr_grid_target_copy"].append(float(jnp.mean(fidelity.psnr_db(
            jnp.broadcast_to(truth, (9,) + truth.shape[1:]), rendered_signed))))
        errors = np.asarray(fidelity.mse(views, jnp.broadcast_to(truth, views.shape)))
        others = np.delete(errors, 4)
        # a tie (views that do not depend on the pose at all are identical) counts half, as a coin would
        sensitive.append(np.mean((errors[4] < others) + 0.5 * (errors[4] == others)))
        best = np.flatnonzero(errors[:9] == errors[:9].min())
        grid_picks_truth.append(float(4 in best) / len(best))
        if len(shown) < pictures:
            shown.append({"source": source, "target": target, "views": np.asarray(from_signed_unit(views[:9])),
                          "rendered": rendered, "recon": np.asarray(from_signed_unit(recon[0])),
                          "label": label, "building": building, "frame": int(index.frame_a[row])})
    result = {name: float(np.mean(v)) for name, v in scores.items()}
    sensitive = np.asarray(sensitive)  # one value per pair: pairs are the independent units
    boot = np.random.default_rng(seed).choice(len(sensitive), (2000, len(sensitive)))
    result["pose_sensitivity_95"] = [float(v) for v in np.percentile(sensitive[boot].mean(axis=1), [2.5, 97.5])]
    latents = autoencoder.latent_cache(vae, index, progress=progress)
    fns = make_functions(graphdef, None, vae.scaling_factor, config.world.diffusion)
    # in random order: the pair a condition is borrowed from (the next in the batch) is then another source
    # frame and another action, not the index's neighbour (the same source, the next target)
    loss_rows = rng.choice(len(index), size=min(256, len(index)), replace=False)
    result.update(conditioning_losses(fns, params, loader.PairSource(index, images, latents=latents), loss_rows,
                                      config.batch_size, seed + 1))
    result.update(pose_sensitivity=float(np.mean(sensitive)), grid_argmin_is_truth=float(np.mean(grid_picks_truth)),
                  pairs=len(rows), ddim_steps=ddim_steps, split=split)
    write_text_atomic(workdir / f"world-{split}.json", json.dumps(result, indent=2) + "\n")
    plot_world(shown, workdir / f"world-{split}.png", offsets)
    print(format_report(result))
    return result


def format_report(result: dict) -> str:
    lines = [f"world model on {result['pairs']} pairs of {result['split']} (DDIM {result['ddim_steps']} steps):",
             f"  PSNR / SSIM at the true action   {result['psnr_true']:6.2f} dB / {result['ssim_true']:.3f}",
             f"  copy the source (floor)          {result['psnr_copy']:6.2f} dB / {result['ssim_copy']:.3f}",
             f"  VAE reconstruction (ceiling)     {result['psnr_vae']:6.2f} dB / {result['ssim_vae']:.3f}",
             f"  3x3 grid vs true renders         {result['psnr_grid']:6.2f} dB / {result['ssim_grid']:.3f}",
             f"    if the pose were ignored       {result['psnr_grid_pose_ignored']:6.2f} dB; the target copied "
             f"{result['psnr_grid_target_copy']:6.2f} dB",
             f"  pose sensitivity                 {100 * result['pose_sensitivity']:5.1f} % (95 % interval "
             f"{100 * result['pose_sensitivity_95'][0]:.0f}–{100 * result['pose_sensitivity_95'][1]:.0f} %; "
             "50 % = pose ignored)",
             f"  grid argmin is the true action   {100 * result['grid_argmin_is_truth']:5.1f} % (11 % = chance)",
             f"  L_diff own / other hint / other pose  {result['loss_own']:.4f} / {result['loss_other_hint']:.4f} / "
             f"{result['loss_other_pose']:.4f} (x{result['hint_gain']:.3f}, x{result['pose_gain']:.3f})"]
    return "\n".join(lines)


def plot_world(shown: list[dict], path: Path, offsets: np.ndarray) -> None:
    """Per pair: source, target, imagined at the true action, VAE reconstruction; then the 3×3 imagined grid
    beside the 3×3 true renders."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not shown:
        return
    fig, axes = plt.subplots(len(shown) * 3, 10, figsize=(20, 6.3 * len(shown)), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for p, item in enumerate(shown):
        top = 3 * p
        first = [("source", item["source"]), ("target", item["target"]), ("imagined, true action", item["views"][4]),
                 ("VAE(target)", item["recon"])]
        for j, (title, image) in enumerate(first):
            axes[top, j].imshow(np.asarray(image).astype(np.uint8))
            axes[top, j].set_title(title, fontsize=9)
        axes[top, 0].set_title(f"{item['building']} frame {item['frame']}: source\n"
                               f"true action {item['label'][0]:.0f} deg, {item['label'][1]:.1f} m", fontsize=9)
        for c in range(9):
            r, col = divmod(c, 3)
            for first_column, key, name in ((4, "views", "imagined"), (7, "rendered", "true")):
                ax = axes[top + r, first_column + col]
                ax.imshow(np.asarray(item[key][c]).astype(np.uint8))
                ax.set_title(f"{name} {offsets[c, 0]:+.0f} deg {offsets[c, 1]:+.1f} m", fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=72)
    plt.close(fig)
