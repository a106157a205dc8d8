"""Test-only references: slow, obviously correct versions of what the package does fast, and writers of
files the package only reads. The benchmarks import them too (`sys.path` gains `tests/`)."""

from __future__ import annotations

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
