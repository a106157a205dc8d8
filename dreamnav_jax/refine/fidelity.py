"""How good the world model's imagination is, measured against the truth the synthetic world can render.

    dreamnav eval-world --config experiments/synth_world_finetune.py [--split test_labelled] [--pairs 32]

On seeded pairs (never a self-pair) of each split — the unseen test campuses (`test_labelled`) and the held-out
buildings of the training campuses (`train_heldout`), which separates "cannot use its conditions" from "cannot
generalise to unseen styles" — it imagines (DDIM, η = 0, one initial noise per pair shared by all its actions)
the view after
  (a) the true action, scored against the target (PSNR, SSIM, with bootstrap intervals over pairs), beside three
      references on the same pairs: "copy the source" (the floor), the protocol's warp (`pairuav.warp`, from the
      estimated source distance: the zero-learning world model to beat), the warp through the VAE (what a latent
      model that copied the warp exactly would show) and the VAE's reconstruction of the target (the ceiling: what
      the decoder can show at all);
  (b) eight wrong actions a model can see (`WRONG_ACTIONS`: ±10° and ±30° of heading, the neighbouring frame, the
      look-alike a turn apart), each scored against its true render;
and measures pose sensitivity: the fraction of wrong actions whose imagined view is farther (MSE) from the target
than the true action's (50 % for a model that ignores the pose), per kind, beside the warp's. The conditioning
gains (the denoising error with another pair's hint or pose over the own) are given in ε space and, per noise
band, in x₀ space. Writes `<workdir>/world-eval.json` (per split: `psnr_db`, `ssim`, `pose_sensitivity`, each
per reference with its interval; `gains`) and `<workdir>/world-<split>.png`.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax.coarse.fov import camera_hfov, with_fitted_camera
from dreamnav_jax.data import loader
from dreamnav_jax.data.images import from_signed_unit, image_cache, to_signed_unit
from dreamnav_jax.errors import DataError
from dreamnav_jax.fileio import atomic_path, write_text_atomic
from dreamnav_jax.pairuav import dataset, geometry, image_files
from dreamnav_jax.pairuav.splits import sample_moving_pairs, split_by_building
from dreamnav_jax.refine import autoencoder, image_similarity
from dreamnav_jax.refine.inference import imagine_views, load_world_params
from dreamnav_jax.refine.model import make_functions
from dreamnav_jax.refine.train import WorldTrainConfig, load_vae

# the wrong actions of the pose test, by kind: offsets (heading_deg, range_m) from the true action, each one a model
# can see at 64 px (a ±1.5 m range step rescales the view by under 0.4 px there, so none is that small)
WRONG_ACTIONS = {
    "heading ±10°": ((-10.0, 0.0), (10.0, 0.0)),
    "heading ±30°": ((-30.0, 0.0), (30.0, 0.0)),
    "next frame (lattice neighbour)": ((-20.0, 2.5), (20.0, -2.5)),  # D ∓ 5: the neighbouring target frame
    "a turn apart (look-alike)": ((0.0, 45.0), (0.0, -45.0)),  # D ∓ 90: the same heading, 45 m nearer or farther
}
# noise-level bands (fractions of the schedule) of the conditioning gains
BANDS = ((0.0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.0))
HELDOUT = "train_heldout"  # the name of the training split's held-out buildings in the report


def make_imagine(*, steps: int, eta: float = 0.0, composite: bool | None = None):
    """imagine(params: WorldParams, hint (B, H, W, 3) uint8, heading_deg (B,), range_m (B,), x_T (B, h, w, C), key)
    → views (B, H, W, 3) in [−1, 1]: `refine.imagine_views`, jitted (the weights are arguments, not constants
    baked into the compiled function)."""
    return jax.jit(functools.partial(imagine_views, steps=steps, eta=eta, composite=composite))


@functools.lru_cache(maxsize=4)
def _device_scene(scene_path: str):
    """(the scene on the device, its capture) of a building's scene.json."""
    from dreamnav_jax.synth import world

    scene, record = world.load_scene(scene_path)
    return world.to_device(scene), world.load_capture(scene_path, record)


def true_views(root: Path, split: str, building: str, source_frame: int, actions: np.ndarray, size_px: int,
               out_px: int) -> np.ndarray:
    """The synthetic world's renders after `actions` (K, 2) from a source frame's nominal orbit state: (K, out_px,
    out_px, 3) uint8, with the data set's camera (not its per-frame pose noise or gains), rendered at the data's size
    and resized as the image cache resizes."""
    import cv2

    from dreamnav_jax.synth.render import render_orbit, to_uint8

    scene_path = root / f"{split}{dataset.TOUR_SUFFIX}" / building / "scene.json"
    if not scene_path.is_file():
        raise DataError(f"{scene_path} does not exist: eval-world needs the synthetic world's scene files "
                        "(a real PairUAV split has none)")
    scene, capture = _device_scene(str(scene_path))
    azimuth, distance = geometry.apply_action(geometry.orbit_state(source_frame), actions[:, 0], actions[:, 1])
    images = to_uint8(render_orbit(scene, azimuth, distance, size_px=size_px, capture=capture))
    interpolation = cv2.INTER_AREA if size_px > out_px else cv2.INTER_LINEAR  # as data.images.image_cache
    return np.stack([cv2.resize(im, (out_px, out_px), interpolation=interpolation) for im in images])


def _band_errors(fns, schedule, scaling_factor: float, prediction_type: str):
    """errors(params, batch, key, lo, hi) → per-pair (ε error, x₀ error) (B,) each at t uniform in [lo, hi) steps, for
    the pair's own conditions, another pair's hint and another pair's pose (rolled by one): six arrays."""
    from dreamnav_jax.data.images import to_unit_interval
    from dreamnav_jax.models.vae import sample_posterior
    from dreamnav_jax.refine import diffusion

    @jax.jit
    def errors(params, batch, key, lo, hi):
        k_z, k_t, k_eps = jax.random.split(key, 3)
        mean, logvar = jnp.split(jnp.asarray(batch["tgt_latent"], jnp.float32), 2, axis=-1)
        z0 = scaling_factor * sample_posterior(k_z, mean, logvar)
        t = jax.random.randint(k_t, (z0.shape[0],), lo, hi)
        noise = jax.random.normal(k_eps, z0.shape, z0.dtype)
        z_t = diffusion.add_noise(schedule, z0, noise, t)
        hint, heading, range_m = to_unit_interval(batch["src_rgb"]), batch["heading_deg"], batch["range_m"]
        roll = lambda x: jnp.roll(x, 1, axis=0)  # noqa: E731
        out = []
        for h, hd, r in ((hint, heading, range_m), (roll(hint), heading, range_m), (hint, roll(heading), roll(range_m))):
            x0, eps = diffusion.clean_and_noise(prediction_type, schedule, z_t, fns.predict(params, z_t, t, hd, r, h), t)
            out += [jnp.mean((eps - noise) ** 2, axis=(1, 2, 3)), jnp.mean((x0 - z0) ** 2, axis=(1, 2, 3))]
        return tuple(out)

    return errors


def conditioning_gains(fns, params, source, rows, batch_size: int, seed: int, *, schedule, scaling_factor: float,
                       prediction_type: str, bands=BANDS) -> dict:
    """How much the model uses each condition: its denoising error with another pair's hint, or another pair's pose
    (rolled by one within the batch; give `rows` in random order, so that the next pair is an unrelated one), over
    its error with its own, at the same (t, ε) draws (1.0: the condition is not used at all). In ε space over the
    whole schedule (what L_diff sees), and in x₀ space per noise band: ε space hides the high-noise steps, where √ᾱ
    scales the conditions' effect on ε away and where the layout is decided. Returns {"eps": {...}, "x0_by_band":
    [{"t": [lo, hi], "loss_own", "hint", "pose"}, ...]}."""
    num = schedule.alphas_cumprod.shape[0]
    errors = _band_errors(fns, schedule, scaling_factor, prediction_type)
    sums = np.zeros((len(bands), 6))
    count = 0.0
    for i, batch in enumerate(loader.eval_batches(source, batch_size, rows)):
        weight = np.asarray(batch["weight"])
        batch = {k: jnp.asarray(v) for k, v in batch.items() if k in ("src_rgb", "tgt_latent", "heading_deg", "range_m")}
        for j, (lo, hi) in enumerate(bands):
            key = jax.random.fold_in(jax.random.key(seed), i * len(bands) + j)
            out = errors(params, batch, key, int(lo * num), max(int(hi * num), int(lo * num) + 1))
            sums[j] += [float(np.sum(np.asarray(e) * weight)) for e in out]
        count += float(weight.sum())
    means = sums / max(count, 1.0)  # (bands, [eps own, x0 own, eps hint, x0 hint, eps pose, x0 pose])
    eps_own, eps_hint, eps_pose = means[:, 0].mean(), means[:, 2].mean(), means[:, 4].mean()
    return {"eps": {"loss_own": float(eps_own), "hint": float(eps_hint / eps_own), "pose": float(eps_pose / eps_own)},
            "x0_by_band": [{"t": [int(lo * num), int(hi * num)], "loss_own": float(m[1]), "hint": float(m[3] / m[1]),
                            "pose": float(m[5] / m[1])} for (lo, hi), m in zip(bands, means)]}


def _mean_interval(values: np.ndarray, seed: int, resamples: int = 2000) -> dict:
    """{"mean", "interval_95"} of per-pair values (pairs are the independent units): a percentile bootstrap."""
    values = np.asarray(values, np.float64)
    boot = values[np.random.default_rng(seed).integers(0, len(values), (resamples, len(values)))].mean(axis=1)
    return {"mean": float(values.mean()), "interval_95": [float(v) for v in np.percentile(boot, [2.5, 97.5])]}


def wrong_actions(label: np.ndarray, source_distance_m: float) -> np.ndarray:
    """The pose test's wrong actions for one pair (2 per kind of `WRONG_ACTIONS`, in its order) (8, 2): the truth
    plus each offset, the heading wrapped; an offset that would leave the protocol's actions or the orbit's
    distances is replaced by the kind's other one."""
    out = []
    near, far = geometry.START_DISTANCE_M - geometry.MAX_ABS_RANGE_M, geometry.START_DISTANCE_M
    for offsets in WRONG_ACTIONS.values():
        moved = [np.array([geometry.wrap180(label[0] + h), label[1] + r], np.float32) for h, r in offsets]
        ok = [abs(m[1]) <= geometry.MAX_ABS_RANGE_M and near <= source_distance_m + m[1] <= far for m in moved]
        out += [m if ok[i] else moved[1 - i] for i, m in enumerate(moved)]
    return np.stack(out)


def _sensitivity(errors: np.ndarray) -> np.ndarray:
    """errors (9,) MSE to the target of the views at the truth (first) and the 8 wrong actions → per wrong action
    1 if the truth's view is closer, 0.5 for a tie (views that ignore the pose are identical), else 0."""
    return (errors[0] < errors[1:]) + 0.5 * (errors[0] == errors[1:])


def evaluate_split(config: WorldTrainConfig, world_params, vae, index, rows: np.ndarray, images, split_name: str, *,
                   tour_split: str, ddim_steps: int, seed: int, pictures: int, progress: bool,
                   hfov_deg: float) -> tuple[dict, list]:
    """The fidelity figures of one sample of pairs (see `evaluate_world`) and the pairs to draw; `hfov_deg`: the
    cameras' field of view the reference warp assumes (`coarse.fov.camera_hfov`)."""
    from tqdm.auto import tqdm

    from dreamnav_jax.pairuav import warp

    imagine = make_imagine(steps=ddim_steps, composite=False)  # the decoded views; the composite is made below
    warp_views = jax.jit(jax.vmap(lambda s, h, r: warp.warp_to_action(s, h, r, hfov_deg=hfov_deg), (None, 0, 0)))
    side = config.image_px // config.vae.vae.downsample_factor
    channels = config.vae.vae.latent_channels
    render_px = int(np.asarray(image_files.load_image(index.image_path(int(index.image_a[rows[0]])))).shape[0])
    per_pair = {name: [] for name in ("psnr_model", "ssim_model", "psnr_copy", "ssim_copy", "psnr_warp", "ssim_warp",
                                      "psnr_vae", "ssim_vae", "psnr_warp_vae", "ssim_warp_vae", "psnr_decoded", "ssim_decoded",
                                      "psnr_wrong_model",
                                      "psnr_wrong_warp", "psnr_wrong_copy")}
    sensitive = {"model": [], "warp": []}
    shown = []
    for row in tqdm(rows, desc=f"eval-world {split_name}", disable=not progress, leave=False):
        a, b = int(index.image_a[row]), int(index.image_b[row])
        label = np.array([index.heading_deg[row], index.range_m[row]], np.float32)
        source_distance = float(geometry.orbit_state(int(index.frame_a[row]))[1])
        actions = np.concatenate([label[None], wrong_actions(label, source_distance)])  # (9, 2): truth first
        k = len(actions)
        source, target = np.asarray(images[a]), np.asarray(images[b])
        x_T = jnp.broadcast_to(jax.random.normal(jax.random.key(seed * 100_003 + int(row)), (side, side, channels)),
                               (k, side, side, channels))
        views = imagine(world_params, jnp.broadcast_to(source, (k,) + source.shape), jnp.asarray(actions[:, 0]),
                        jnp.asarray(actions[:, 1]), x_T, jax.random.key(int(row)))
        warped, valid = warp_views(to_signed_unit(source), jnp.asarray(actions[:, 0]), jnp.asarray(actions[:, 1]))
        decoded = views
        if config.world.composite:  # warp and inpaint: what the build imagines (imagine_views' composite)
            views = valid[..., None] * warped + (1 - valid[..., None]) * decoded
        truth = to_signed_unit(target)[None]
        copy = to_signed_unit(source)[None]
        recon = autoencoder.reconstruct(vae.graphdef, vae.params, truth)
        warp_vae = autoencoder.reconstruct(vae.graphdef, vae.params, warped[:1])  # the warp as a latent model shows it
        for name, image in (("model", views[:1]), ("copy", copy), ("warp", warped[:1]), ("vae", recon),
                            ("warp_vae", warp_vae), ("decoded", decoded[:1])):
            per_pair[f"psnr_{name}"].append(float(image_similarity.psnr_db(image, truth)[0]))
            per_pair[f"ssim_{name}"].append(float(image_similarity.ssim(image, truth)[0]))
        building = index.buildings[index.building[row]]
        rendered = true_views(Path(config.data_root), tour_split, building, int(index.frame_a[row]), actions[1:],
                              render_px, config.image_px)
        rendered_signed = to_signed_unit(rendered)
        for name, image in (("model", views[1:]), ("warp", warped[1:]),
                            ("copy", jnp.broadcast_to(copy, rendered_signed.shape))):
            per_pair[f"psnr_wrong_{name}"].append(float(jnp.mean(image_similarity.psnr_db(image, rendered_signed))))
        for name, image in (("model", views), ("warp", warped)):
            sensitive[name].append(_sensitivity(np.asarray(image_similarity.mse(image, jnp.broadcast_to(truth, image.shape)))))
        if len(shown) < pictures:
            shown.append({"source": source, "target": target, "views": np.asarray(from_signed_unit(views)),
                          "warped": np.asarray(from_signed_unit(warped)), "rendered": rendered,
                          "recon": np.asarray(from_signed_unit(recon[0])), "actions": actions, "label": label,
                          "building": building, "frame": int(index.frame_a[row])})
    refs = ("model", "copy", "warp", "vae", "warp_vae", "decoded")
    result = {"split": split_name, "pairs": int(len(rows)), "self_pairs": 0, "ddim_steps": ddim_steps,
              "psnr_db": {r: _mean_interval(per_pair[f"psnr_{r}"], seed) for r in refs},
              "ssim": {r: _mean_interval(per_pair[f"ssim_{r}"], seed) for r in refs},
              "psnr_db_wrong_actions": {r: float(np.mean(per_pair[f"psnr_wrong_{r}"])) for r in ("model", "warp", "copy")},
              "model_minus_warp_psnr_db": _mean_interval(np.subtract(per_pair["psnr_model"], per_pair["psnr_warp"]), seed),
              "model_minus_copy_psnr_db": _mean_interval(np.subtract(per_pair["psnr_model"], per_pair["psnr_copy"]), seed),
              "pose_sensitivity": {}}
    for name, values in sensitive.items():
        values = np.asarray(values)  # (pairs, 8): two wrong actions per kind
        entry = _mean_interval(values.mean(axis=1), seed)
        entry["per_kind"] = {kind: _mean_interval(values[:, 2 * i:2 * i + 2].mean(axis=1), seed)
                             for i, kind in enumerate(WRONG_ACTIONS)}
        result["pose_sensitivity"][name] = entry
    return result, shown


def evaluate_world(config: WorldTrainConfig, workdir: str | Path, splits=("test_labelled", HELDOUT), *,
                   pairs: int = 32, ddim_steps: int = 20, seed: int = 0, pictures: int = 3, loss_pairs: int = 256,
                   progress: bool = True) -> dict:
    """The fidelity report of a trained world model (see the module) on `pairs` seeded pairs (no self-pair) of each
    split: a labelled split with scene files, or `HELDOUT`, the held-out buildings of the run's training split
    (its campus styles, buildings it never saw). Writes `<workdir>/world-eval.json` ({"splits": {name: figures}})
    and `world-<split>.png`; returns the JSON's content."""
    workdir = Path(workdir)
    config = with_fitted_camera(config)
    hfov_deg = camera_hfov(config)  # the model's own, or the training split's fit: read once
    vae = load_vae(config)
    world_params = load_world_params(config, workdir)
    fns = make_functions(world_params.world_graphdef, None, vae.scaling_factor, config.world.diffusion)
    from dreamnav_jax.refine import diffusion

    schedule = diffusion.make_schedule(config.world.diffusion)
    report = {"splits": {}, "wrong_actions": {k: [list(o) for o in v] for k, v in WRONG_ACTIONS.items()},
              "build": {"hint": config.world.hint, "concat": config.world.concat,
                        "warp_hfov_deg": hfov_deg, "composite": config.world.composite,
                        "guidance_scale": config.world.guidance_scale}}
    for split in splits:
        tour_split = config.train_split if split == HELDOUT else split
        index = dataset.load_index(config.data_root, tour_split, progress=progress)
        if not index.labelled:
            raise DataError(f"split {split!r} of {config.data_root} is unlabelled; eval-world needs labels "
                            "(the synthetic masked test split has a labelled copy, test_labelled)")
        if split == HELDOUT:
            held_out = split_by_building(index, val_buildings=config.val_buildings)[1]
            candidates = np.flatnonzero(np.isin(index.building, np.unique(held_out.building)))
        else:
            candidates = np.arange(len(index))
        sub = index.select(candidates)
        rows = candidates[sample_moving_pairs(sub, pairs, seed)]
        images = image_cache(index, config.image_px, progress=progress)
        result, shown = evaluate_split(config, world_params, vae, index, rows, images, split, tour_split=tour_split,
                                       ddim_steps=ddim_steps, seed=seed, pictures=pictures, progress=progress,
                                       hfov_deg=hfov_deg)
        latents = autoencoder.latent_cache(vae, index, progress=progress)
        # in random order: the pair a condition is borrowed from (the next in the batch) is then another source
        # frame and another action, not the index's neighbour (the same source, the next target)
        loss_rows = np.random.default_rng(seed + 1).choice(candidates, size=min(loss_pairs, len(candidates)),
                                                           replace=False)
        result["gains"] = conditioning_gains(fns, world_params.world, loader.PairSource(index, images, latents=latents),
                                             loss_rows, config.batch_size, seed + 1, schedule=schedule,
                                             scaling_factor=vae.scaling_factor,
                                             prediction_type=config.world.diffusion.prediction_type)
        report["splits"][split] = result
        plot_world(shown, workdir / f"world-{split}.png")
        print(format_report(result))
    write_text_atomic(workdir / "world-eval.json", json.dumps(report, indent=2) + "\n")
    return report


def format_report(result: dict) -> str:
    psnr, ssim, sens = result["psnr_db"], result["ssim"], result["pose_sensitivity"]

    def pm(entry, scale=1.0, fmt=".1f"):
        lo, hi = entry["interval_95"]
        return f"{scale * entry['mean']:{fmt}} [{scale * lo:{fmt}}, {scale * hi:{fmt}}]"

    lines = [f"world model on {result['pairs']} pairs of {result['split']} (no self-pair; DDIM {result['ddim_steps']} "
             "steps; 95 % bootstrap intervals over pairs):",
             f"  {'view at the true action':28s} {'PSNR (dB)':>20s} {'SSIM':>22s}"]
    for name, title in (("model", "imagined"), ("decoded", "  (decoded, before any composite)"),
                        ("copy", "copy the source (floor)"), ("warp", "the protocol's warp"),
                        ("warp_vae", "VAE(warp)"), ("vae", "VAE(target) (ceiling)")):
        lines.append(f"  {title:28s} {pm(psnr[name], fmt='.2f'):>20s} {pm(ssim[name], fmt='.3f'):>22s}")
    lines.append(f"  imagined − warp {pm(result['model_minus_warp_psnr_db'], fmt='+.2f')} dB; imagined − copy "
                 f"{pm(result['model_minus_copy_psnr_db'], fmt='+.2f')} dB")
    wrong = result["psnr_db_wrong_actions"]
    lines.append(f"  at the wrong actions, vs their true renders: imagined {wrong['model']:.2f} dB, warp "
                 f"{wrong['warp']:.2f}, copy {wrong['copy']:.2f}")
    lines.append("  pose sensitivity (the truth's view nearer the target than a wrong action's; 50 % = pose ignored):")
    for name in ("model", "warp"):
        kinds = "; ".join(f"{kind} {pm(e, 100, '.0f')}" for kind, e in sens[name]["per_kind"].items())
        lines.append(f"    {name:6s} {pm(sens[name], 100)} %  ({kinds})")
    gains = result.get("gains")
    if gains:
        lines.append(f"  conditioning gains (loss with another pair's condition / own; 1 = unused): eps hint "
                     f"x{gains['eps']['hint']:.3f}, pose x{gains['eps']['pose']:.3f}; x0 by noise band "
                     + ", ".join(f"t {b['t'][0]}-{b['t'][1]}: hint x{b['hint']:.2f} pose x{b['pose']:.2f}"
                                 for b in gains["x0_by_band"]))
    return "\n".join(lines)


def plot_world(shown: list[dict], path: Path) -> None:
    """Per pair, two rows: source, the warp at the true action, the imagined view there, the true view, VAE(true);
    then one wrong action of each kind, imagined beside its true render."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not shown:
        return
    fig, axes = plt.subplots(len(shown) * 2, 8, figsize=(16, 4.4 * len(shown)), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for p, item in enumerate(shown):
        top = 2 * p
        h, r = item["label"]
        first = [(f"{item['building']} frame {item['frame']}: source\ntrue action {h:.0f} deg, {r:.1f} m",
                  item["source"]), ("warp, true action", item["warped"][0]), ("imagined, true action", item["views"][0]),
                 ("true view (target)", item["target"]), ("VAE(target)", item["recon"])]
        for j, (title, image) in enumerate(first):
            axes[top, j].imshow(np.asarray(image).astype(np.uint8))
            axes[top, j].set_title(title, fontsize=8)
        for i, kind in enumerate(WRONG_ACTIONS):
            c = 1 + 2 * i  # the kind's first wrong action
            wh, wr = item["actions"][c]
            axes[top + 1, 2 * i].imshow(np.asarray(item["views"][c]).astype(np.uint8))
            axes[top + 1, 2 * i].set_title(f"imagined, {kind}\n{wh:.0f} deg {wr:.1f} m", fontsize=7)
            axes[top + 1, 2 * i + 1].imshow(np.asarray(item["rendered"][c - 1]).astype(np.uint8))
            axes[top + 1, 2 * i + 1].set_title("true view there", fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=72)
    plt.close(fig)
