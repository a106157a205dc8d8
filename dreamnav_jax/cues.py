"""Matching, splatting and dual-cue fusion (paper eqs. 1–2), as pure JAX functions of padded arrays.

Single-pair functions; `jax.vmap` them over a batch (as `dual_cue_batch` does). Keypoints are (x, y)
pixels with (0, 0) the image's top-left corner (`features.py`), so pixel (i, j) is centred at
(j + 0.5, i + 0.5).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class CueConfig:
    ratio: float = 0.9  # Lowe's ratio test on descriptor distances (best / second best)
    tau: float = 0.2  # keep matches whose confidence w = 1 − ratio exceeds τ
    sigma_px: float = 8.0  # Gaussian bandwidth of eq. 1, in pixels of the output grid
    eps: float = 1e-3  # ε of eq. 1
    displacement_scale: float = 1.0  # λ of eq. 2


def normalize_descriptors(descriptors):
    """RootSIFT: L1-normalise, then square-root, so that dot products are Hellinger similarities.

    descriptors (..., K, D) non-negative → float32 (..., K, D) with unit L2 norm (zero rows stay zero).
    """
    d = jnp.asarray(descriptors, jnp.float32)
    return jnp.sqrt(d / jnp.maximum(jnp.sum(d, axis=-1, keepdims=True), 1e-12))


def match_mutual_nn(desc_a, valid_a, desc_b, valid_b, *, ratio: float = 0.9):
    """Mutual nearest neighbours from a (K, D) to b (M, D), with Lowe's ratio test.

    Returns (index_in_b (K,) int32, confidence (K,) float32 = 1 − d1/d2 in [0, 1], matched (K,) bool).
    """
    da, db = normalize_descriptors(desc_a), normalize_descriptors(desc_b)
    # Similarities, reduced with max/argmax: XLA's CPU backend turns a sliced top_k into a full sort,
    # which made matching 10x slower than this.
    similarity = jnp.where(valid_a[:, None] & valid_b[None, :], da @ db.T, -jnp.inf)  # (K, M)
    index_in_b = jnp.argmax(similarity, axis=1)
    best_sim = jnp.max(similarity, axis=1)
    columns = jnp.arange(similarity.shape[1])
    second_sim = jnp.max(jnp.where(columns[None, :] == index_in_b[:, None], -jnp.inf, similarity), axis=1)
    to_distance = lambda sim: jnp.sqrt(jnp.maximum(2.0 - 2.0 * sim, 0.0))  # noqa: E731  unit vectors
    best, second = to_distance(best_sim), to_distance(second_sim)
    best_in_a = jnp.argmax(similarity, axis=0)  # (M,)
    mutual = best_in_a[index_in_b] == jnp.arange(similarity.shape[0])
    ratio_ab = jnp.where(jnp.isfinite(second_sim), best / jnp.maximum(second, 1e-12), 0.0)
    matched = valid_a & jnp.isfinite(best_sim) & mutual & (ratio_ab < ratio)
    confidence = jnp.where(matched, jnp.clip(1.0 - ratio_ab, 0.0, 1.0), 0.0)
    return index_in_b.astype(jnp.int32), confidence, matched


def splat_displacements(points_px, displacements_px, weights, height: int, width: int, *, sigma_px: float,
                        eps: float = 1e-3):
    """The dense displacement field of eq. 1 on the pixel centres of an (height, width) grid.

    D(p) = Σ w_i κ(‖p − u_i‖) Δu_i / (Σ w_i κ(‖p − u_i‖) + ε), κ(r) = exp(−r²/2σ²).
    The Gaussian is separable, so the sums are two matrix products per channel, (H, K)·(K, W): exact
    for sub-pixel keypoints, with no truncation, and fast on any accelerator.
    points_px (K, 2), displacements_px (K, 2), weights (K,) (0 for dropped matches) → (H, W, 2).
    """
    xs = jnp.arange(width, dtype=jnp.float32) + 0.5
    ys = jnp.arange(height, dtype=jnp.float32) + 0.5
    kx = jnp.exp(-((xs[:, None] - points_px[None, :, 0]) ** 2) / (2 * sigma_px ** 2))  # (W, K)
    ky = jnp.exp(-((ys[:, None] - points_px[None, :, 1]) ** 2) / (2 * sigma_px ** 2))  # (H, K)
    weighted = weights[:, None] * jnp.concatenate([displacements_px, jnp.ones_like(displacements_px[:, :1])], -1)
    # (H, K) x (K, 3, W) -> (H, 3, W): numerators of D_x, D_y and the normaliser α together
    sums = jnp.einsum("hk,kc,wk->hwc", ky, weighted, kx)
    return sums[..., :2] / (sums[..., 2:3] + eps)


def splat_displacements_reference(points_px, displacements_px, weights, height, width, *, sigma_px, eps=1e-3):
    """Eq. 1 evaluated directly in numpy, pixel by pixel: the reference for tests and benchmarks."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64) + 0.5
    r2 = (xs[..., None] - points_px[:, 0]) ** 2 + (ys[..., None] - points_px[:, 1]) ** 2  # (H, W, K)
    kernel = weights * np.exp(-r2 / (2 * sigma_px ** 2))
    alpha = kernel.sum(-1) + eps
    return np.einsum("hwk,kc->hwc", kernel, displacements_px) / alpha[..., None]


def normalize_field(field_px, height: int, width: int, scale: float = 1.0):
    """Eq. 2: λ·(D_x / W, D_y / H). field (..., H, W, 2) pixels → unitless."""
    return scale * field_px / jnp.array([width, height], jnp.float32)


def dual_cue(source_rgb, points_src_px, points_tgt_px, weights, *, config: CueConfig = CueConfig(),
             feature_size_px=None):
    """The 5-channel dual-cue tensor X (H, W, 5) of one pair: source RGB in [−1, 1], then D̂ (eq. 2).

    source_rgb (H, W, 3) uint8 or [0, 255] float, the source image at the model's resolution.
    points_src_px, points_tgt_px (K, 2): matched keypoints in the images the features came from,
    of size `feature_size_px` (width, height; default the model's), rescaled here to (W, H).
    weights (K,): match confidences, 0 for unmatched slots; those at or below τ are dropped.
    """
    height, width = source_rgb.shape[0], source_rgb.shape[1]
    to_model = 1.0 if feature_size_px is None else jnp.array([width, height], jnp.float32) / feature_size_px
    src = points_src_px * to_model
    displacement = (points_tgt_px - points_src_px) * to_model
    w = jnp.where(weights > config.tau, weights, 0.0)
    field = splat_displacements(src, displacement, w, height, width, sigma_px=config.sigma_px, eps=config.eps)
    image = jnp.asarray(source_rgb, jnp.float32) / 127.5 - 1.0
    return jnp.concatenate([image, normalize_field(field, height, width, config.displacement_scale)], axis=-1)


def pair_dual_cue(source_rgb, kp_src, desc_src, valid_src, kp_tgt, desc_tgt, valid_tgt, *,
                  config: CueConfig = CueConfig(), feature_size_px=None):
    """Match one pair's padded features and fuse them with the source image: X (H, W, 5)."""
    index_in_tgt, confidence, _ = match_mutual_nn(desc_src, valid_src, desc_tgt, valid_tgt, ratio=config.ratio)
    return dual_cue(source_rgb, kp_src, kp_tgt[index_in_tgt], confidence, config=config,
                    feature_size_px=feature_size_px)


def dual_cue_batch(source_rgb, kp_src, desc_src, valid_src, kp_tgt, desc_tgt, valid_tgt, *,
                   config: CueConfig = CueConfig(), feature_size_px=None):
    """`pair_dual_cue` over a batch: every argument gains a leading B axis; returns (B, H, W, 5)."""
    fn = lambda *a: pair_dual_cue(*a, config=config, feature_size_px=feature_size_px)  # noqa: E731
    return jax.vmap(fn)(source_rgb, kp_src, desc_src, valid_src, kp_tgt, desc_tgt, valid_tgt)
