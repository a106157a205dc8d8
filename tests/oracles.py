"""Test-only references: slow, obviously correct versions of what the package does fast, and writers of
files the package only reads. The benchmarks import them too (`sys.path` gains `tests/`)."""

from __future__ import annotations

import functools
import os

import numpy as np
from flax import nnx

from dreamnav_jax.fileio import save_npz_atomic
from dreamnav_jax.models import vit


def splat_displacements_reference(points_px, displacements_px, weights, height, width, *, sigma_px, eps=1e-3):
    """Eq. 1 evaluated directly in numpy, pixel by pixel: the reference for tests and benchmarks."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64) + 0.5
    r2 = (xs[..., None] - points_px[:, 0]) ** 2 + (ys[..., None] - points_px[:, 1]) ** 2  # (H, W, K)
    kernel = weights * np.exp(-r2 / (2 * sigma_px ** 2))
    alpha = kernel.sum(-1) + eps
    return np.einsum("hwk,kc->hwc", kernel, displacements_px) / alpha[..., None]


def export_big_vision_npz(model, path: str | os.PathLike) -> None:
    """Writes the model's parameters under big_vision names (the inverse of `load_big_vision_npz`)."""
    _, state = nnx.split(model, nnx.Param)
    save_npz_atomic(path, **{vit.big_vision_name(k): np.asarray(v.get_value()) for k, v in nnx.to_flat_state(state)})


def ddim_reference(predict_noise, alphas_cumprod, x_T, noise, *, num_inference_steps, eta, num_train_steps=1000,
                   steps_offset=1):
    """DDIM as diffusers' `DDIMScheduler.step` writes it (set_alpha_to_one=False, "leading" spacing), in
    float64 numpy, one loop iteration per step: noise (steps, *x_T.shape) is step i's η-noise."""
    ratio = num_train_steps // num_inference_steps
    timesteps = (np.arange(0, num_inference_steps) * ratio).round()[::-1].astype(np.int64) + steps_offset
    alphas_cumprod = np.asarray(alphas_cumprod, np.float64)
    final_alpha_cumprod = alphas_cumprod[0]
    sample = np.asarray(x_T, np.float64)
    for i, t in enumerate(timesteps):
        model_output = np.asarray(predict_noise(sample, int(t)), np.float64)
        prev_timestep = t - ratio
        alpha_prod_t = alphas_cumprod[t]
        alpha_prod_t_prev = alphas_cumprod[prev_timestep] if prev_timestep >= 0 else final_alpha_cumprod
        beta_prod_t = 1 - alpha_prod_t
        pred_original_sample = (sample - beta_prod_t ** 0.5 * model_output) / alpha_prod_t ** 0.5
        variance = (1 - alpha_prod_t_prev) / (1 - alpha_prod_t) * (1 - alpha_prod_t / alpha_prod_t_prev)
        std_dev_t = eta * variance ** 0.5
        pred_sample_direction = (1 - alpha_prod_t_prev - std_dev_t ** 2) ** 0.5 * model_output
        sample = alpha_prod_t_prev ** 0.5 * pred_original_sample + pred_sample_direction
        if eta > 0:
            sample = sample + std_dev_t * np.asarray(noise[i], np.float64)
    return sample


def plane_warp_source_px(heading_deg, range_m, source_distance_m, size_px, hfov_deg):
    """The protocol's warp by ray casting, in float64: for each target pixel centre (H, H), the source pixel
    (x, y) (pixel-corner coordinates, (H, H, 2)) that sees the same point of the ground plane z = 0, and where that
    point lies in front of both cameras (H, H) bool. No homography and no inverse: the reference for the warp's
    coordinates (`pairuav.warp.warp_image`)."""
    from dreamnav_jax.pairuav import geometry

    source_position, source_rotation = geometry.camera_pose(0.0, float(source_distance_m))
    target_position, target_rotation = geometry.camera_pose(float(heading_deg),
                                                            float(source_distance_m) + float(range_m))
    intrinsics = geometry.camera_intrinsics(size_px, size_px, hfov_deg)
    centres = np.arange(size_px) + 0.5
    u, v = np.meshgrid(centres, centres, indexing="xy")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(intrinsics).T @ target_rotation.T  # world
    along = -target_position[2] / rays[..., 2]
    ground = target_position + along[..., None] * rays
    source_px, source_depth = geometry.project(ground, source_position, source_rotation, intrinsics)
    return source_px, (along > 0) & (source_depth > 0)


def assert_drawn_figure(path, *, min_coloured_px: int = 50) -> np.ndarray:
    """A PNG that matplotlib drew with data on it: it decodes, and it holds coloured pixels (a curve, a bar, an
    image), not only the white canvas and the grey and black of empty axes. Returns its pixels (H, W, 3) uint8."""
    import cv2

    pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert pixels is not None, f"{path} is not an image"
    assert min(pixels.shape[:2]) >= 100, f"{path} is {pixels.shape[1]}x{pixels.shape[0]} px"
    chroma = pixels.max(axis=2).astype(int) - pixels.min(axis=2)
    coloured = int(np.sum(chroma > 40))
    assert coloured >= min_coloured_px, f"{path} holds {coloured} coloured pixels: nothing was drawn on its axes"
    return pixels


@functools.cache
def jitted_refine():
    """`refine.inference.refine` jitted with its settings static (its docstring's recipe), one wrapper per process so
    that every test's reference calls of one shape share a program: called eagerly, it dispatches, and in a fresh
    process compiles, each of its hundreds of operations one at a time (875 in one test)."""
    import jax

    from dreamnav_jax.refine.inference import refine

    return jax.jit(refine, static_argnames=("score", "steps", "eta", "draws", "t_range", "return_images", "hfov_deg",
                                            "space", "bidirectional", "prune_keep", "prune_draws"))
