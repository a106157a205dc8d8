"""Matching, splatting and dual-cue fusion (paper eqs. 1–2), as pure JAX functions of padded arrays.

Single-pair functions; `jax.vmap` them over a batch (as `dual_cue_batch` does). Keypoints are (x, y)
pixels with (0, 0) the image's top-left corner (`data/features.py`), so pixel (i, j) is centred at
(j + 0.5, i + 0.5).
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax.data.images import to_signed_unit
from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.pairuav.geometry import apply_homography


@dataclasses.dataclass(frozen=True)
class CueConfig:
    ratio: float = 0.9  # Lowe's ratio test on descriptor distances (best / second best)
    tau: float = 0.2  # keep matches whose confidence w = 1 − ratio exceeds τ
    sigma_px: float = 8.0  # Gaussian bandwidth of eq. 1, in pixels of the output grid
    eps: float = 1e-3  # ε of eq. 1
    displacement_scale: float = 1.0  # λ of eq. 2
    # Geometric verification of the matches before splatting. SuperGlue's confidences already reject
    # most outliers; SIFT's ratio test does not, so far pairs splat mostly wrong matches. "homography"
    # keeps the largest set of matches that one homography explains (RANSAC in JAX, `verify_homography`).
    verify: str = "none"  # "none" (the paper's pipeline) | "homography"
    verify_px: float = 4.0  # inlier threshold, in pixels of the images the features came from
    verify_min_inliers: int = 8  # fewer consistent matches than this: the pair has no verified model
    # what a pair without a verified model splats: "drop" (an empty field) or "keep" (all its matches, as
    # without verification, so the few true matches among the outliers still reach the model)
    verify_fallback: str = "drop"
    verify_hypotheses: int = 256

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        if self.verify not in ("none", "homography"):
            raise UserError(f"CueConfig.verify={self.verify!r} is not one of ('none', 'homography')")
        if self.verify_fallback not in ("drop", "keep"):
            raise UserError(f"CueConfig.verify_fallback={self.verify_fallback!r} is not one of ('drop', 'keep')")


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
    chex.assert_rank([desc_a, valid_a, desc_b, valid_b], [2, 1, 2, 1])
    chex.assert_equal_shape_prefix([desc_a, valid_a], 1)
    chex.assert_equal_shape_prefix([desc_b, valid_b], 1)
    chex.assert_equal_shape_suffix([desc_a, desc_b], 1)
    da, db = normalize_descriptors(desc_a), normalize_descriptors(desc_b)
    # Similarities, reduced with max/argmax: XLA's CPU backend turns a sliced top_k into a full sort.
    similarity = jnp.where(valid_a[:, None] & valid_b[None, :], da @ db.T, -jnp.inf)  # (K, M)
    index_in_b = jnp.argmax(similarity, axis=1)
    best_sim = jnp.max(similarity, axis=1)
    columns = jnp.arange(similarity.shape[1])
    second_sim = jnp.max(jnp.where(columns[None, :] == index_in_b[:, None], -jnp.inf, similarity), axis=1)
    to_distance = lambda sim: jnp.sqrt(jnp.maximum(2.0 - 2.0 * sim, 0.0))  # noqa: E731  unit vectors
    best, second = to_distance(best_sim), to_distance(second_sim)
    best_in_a = jnp.argmax(similarity, axis=0)  # (M,)
    mutual = best_in_a[index_in_b] == jnp.arange(similarity.shape[0])
    # with no runner-up (b holds one valid keypoint), or a runner-up as close as the best (a tie, 0/0 when
    # both are exact), the ratio test is undefined: no match
    has_runner_up = jnp.isfinite(second_sim) & (second > 0)
    ratio_ab = jnp.where(has_runner_up, best / jnp.where(has_runner_up, second, 1.0), 1.0)
    matched = valid_a & jnp.isfinite(best_sim) & has_runner_up & mutual & (ratio_ab < ratio)
    confidence = jnp.where(matched, jnp.clip(1.0 - ratio_ab, 0.0, 1.0), 0.0)
    return index_in_b.astype(jnp.int32), confidence, matched


def _square_to_quad(quad):
    """The homography (3, 3) taking the unit square's corners (0,0), (1,0), (1,1), (0,1) to quad (4, 2).

    Closed form (Heckbert 1989): elementwise arithmetic only, no linear solve, so thousands of
    hypotheses vectorise cheaply. Degenerate quads give non-finite entries.
    """
    x, y = quad[:, 0], quad[:, 1]
    dx1, dx2, dx3 = x[1] - x[2], x[3] - x[2], x[0] - x[1] + x[2] - x[3]
    dy1, dy2, dy3 = y[1] - y[2], y[3] - y[2], y[0] - y[1] + y[2] - y[3]
    den = dx1 * dy2 - dx2 * dy1
    g = (dx3 * dy2 - dx2 * dy3) / den
    h = (dx1 * dy3 - dx3 * dy1) / den
    return jnp.array([[x[1] - x[0] + g * x[1], x[3] - x[0] + h * x[3], x[0]],
                      [y[1] - y[0] + g * y[1], y[3] - y[0] + h * y[3], y[0]],
                      [g, h, 1.0]])


def _adjugate3(m):
    """The adjugate of a 3×3 matrix: its inverse times its determinant (enough for a homography)."""
    c = lambda i, j: m[(i + 1) % 3, (j + 1) % 3] * m[(i + 2) % 3, (j + 2) % 3] - m[(i + 1) % 3, (j + 2) % 3] * m[(i + 2) % 3, (j + 1) % 3]  # noqa: E731
    return jnp.array([[c(j, i) for j in range(3)] for i in range(3)])


def homography_from_4(src, dst):
    """The homography (3, 3), up to scale, that maps 4 points src (4, 2) onto dst (4, 2).

    Non-finite or singular when three of the points are collinear."""
    chex.assert_shape([src, dst], (4, 2))
    return _square_to_quad(dst) @ _adjugate3(_square_to_quad(src))


def _hypothesis_table(num_hypotheses: int, pool: int) -> np.ndarray:
    """Fixed 4-subsets (num_hypotheses, 4) of range(pool), drawn once: deterministic and pure."""
    rng = np.random.default_rng(0)
    return np.stack([rng.choice(pool, 4, replace=False) for _ in range(num_hypotheses)]).astype(np.int32)


def verify_homography(points_src_px, points_tgt_px, weights, *, threshold_px: float, min_inliers: int,
                      num_hypotheses: int = 256, pool: int = 48, fallback: str = "drop"):
    """RANSAC in JAX: the weights (K,) of the matches one homography explains, the others set to 0.

    Hypotheses are fixed 4-subsets of the `pool` most confident matches (a deterministic, PROSAC-like
    sampling, so training and evaluation see the same field for a pair); the winner is the hypothesis
    with the most matches within `threshold_px`. With fewer than `min_inliers` inliers, every weight is 0
    (`fallback="drop"`) or every weight is returned unchanged (`fallback="keep"`).
    points (K, 2) in pixels, weights (K,) with 0 for dropped matches → weights (K,).
    """
    if fallback not in ("drop", "keep"):
        raise ValueError(f"verify_homography: fallback={fallback!r} is not one of ('drop', 'keep')")
    chex.assert_rank(weights, 1)
    chex.assert_shape([points_src_px, points_tgt_px], (weights.shape[0], 2))
    pool = min(pool, weights.shape[0])
    order = jnp.argsort(-weights)[:pool]
    chosen = order[jnp.asarray(_hypothesis_table(num_hypotheses, pool))]  # (N, 4) match indices
    # conditioning: solve in coordinates of about unit size
    centre = jnp.mean(points_src_px, axis=0)
    scale = 1.0 / jnp.maximum(jnp.std(points_src_px), 1.0)
    src, tgt = (points_src_px - centre) * scale, (points_tgt_px - centre) * scale
    H = jax.vmap(homography_from_4)(src[chosen], tgt[chosen])  # (N, 3, 3)
    error_px = jnp.linalg.norm(apply_homography(H, src) - tgt[None], axis=-1) / scale  # (N, K)
    usable = jnp.all(weights[chosen] > 0, axis=1) & jnp.all(jnp.isfinite(H), axis=(1, 2))
    inliers = (error_px < threshold_px) & (weights > 0)[None] & usable[:, None]
    counts = jnp.sum(inliers, axis=1)
    best = jnp.argmax(counts)
    verified = counts[best] >= min_inliers
    keep = jnp.where(verified, inliers[best], fallback == "keep")
    return jnp.where(keep, weights, 0.0)


def splat_displacements(points_px, displacements_px, weights, height: int, width: int, *, sigma_px: float,
                        eps: float = 1e-3):
    """The dense displacement field of eq. 1 on the pixel centres of an (height, width) grid.

    D(p) = Σ w_i κ(‖p − u_i‖) Δu_i / (Σ w_i κ(‖p − u_i‖) + ε), κ(r) = exp(−r²/2σ²).
    The Gaussian is separable, so the sums are two matrix products per channel, (H, K)·(K, W): exact
    for sub-pixel keypoints, with no truncation, and fast on any accelerator.
    points_px (K, 2), displacements_px (K, 2), weights (K,) (0 for dropped matches) → (H, W, 2).
    """
    chex.assert_rank(weights, 1)
    chex.assert_shape([points_px, displacements_px], (weights.shape[0], 2))
    xs = jnp.arange(width, dtype=jnp.float32) + 0.5
    ys = jnp.arange(height, dtype=jnp.float32) + 0.5
    kx = jnp.exp(-((xs[:, None] - points_px[None, :, 0]) ** 2) / (2 * sigma_px ** 2))  # (W, K)
    ky = jnp.exp(-((ys[:, None] - points_px[None, :, 1]) ** 2) / (2 * sigma_px ** 2))  # (H, K)
    weighted = weights[:, None] * jnp.concatenate([displacements_px, jnp.ones_like(displacements_px[:, :1])], -1)
    # (H, K) x (K, 3, W) -> (H, 3, W): numerators of D_x, D_y and the normaliser α together
    sums = jnp.einsum("hk,kc,wk->hwc", ky, weighted, kx)
    return sums[..., :2] / (sums[..., 2:3] + eps)


def normalize_field(field_px, height: int, width: int, scale: float = 1.0):
    """Eq. 2: λ·(D_x / W, D_y / H). field (..., H, W, 2) pixels → unitless."""
    chex.assert_axis_dimension(field_px, -1, 2)
    return scale * field_px / jnp.array([width, height], jnp.float32)


def dual_cue(source_rgb, points_src_px, points_tgt_px, weights, *, config: CueConfig = CueConfig(),
             feature_size_px=None):
    """The 5-channel dual-cue tensor X (H, W, 5) of one pair: source RGB in [−1, 1], then D̂ (eq. 2).

    source_rgb (H, W, 3) uint8 or [0, 255] float, the source image at the model's resolution.
    points_src_px, points_tgt_px (K, 2): matched keypoints in the images the features came from,
    of size `feature_size_px` (width, height; default the model's), rescaled here to (W, H).
    weights (K,): match confidences, 0 for unmatched slots; those at or below τ are dropped.
    """
    chex.assert_rank([source_rgb, weights], [3, 1])
    chex.assert_axis_dimension(source_rgb, 2, 3)
    chex.assert_shape([points_src_px, points_tgt_px], (weights.shape[0], 2))
    height, width = source_rgb.shape[0], source_rgb.shape[1]
    to_model = 1.0 if feature_size_px is None else jnp.array([width, height], jnp.float32) / feature_size_px
    src = points_src_px * to_model
    displacement = (points_tgt_px - points_src_px) * to_model
    w = jnp.where(weights > config.tau, weights, 0.0)
    field = splat_displacements(src, displacement, w, height, width, sigma_px=config.sigma_px, eps=config.eps)
    return jnp.concatenate([to_signed_unit(source_rgb), normalize_field(field, height, width, config.displacement_scale)], axis=-1)


def pair_dual_cue(source_rgb, kp_src, desc_src, valid_src, kp_tgt, desc_tgt, valid_tgt, *,
                  config: CueConfig = CueConfig(), feature_size_px=None):
    """Match one pair's padded features and fuse them with the source image: X (H, W, 5)."""
    chex.assert_rank([kp_src, kp_tgt], 2)
    index_in_tgt, confidence, _ = match_mutual_nn(desc_src, valid_src, desc_tgt, valid_tgt, ratio=config.ratio)
    matched_tgt = kp_tgt[index_in_tgt]
    if config.verify == "homography":
        confidence = verify_homography(kp_src, matched_tgt, jnp.where(confidence > config.tau, confidence, 0.0),
                                       threshold_px=config.verify_px, min_inliers=config.verify_min_inliers,
                                       num_hypotheses=config.verify_hypotheses, fallback=config.verify_fallback)
    return dual_cue(source_rgb, kp_src, matched_tgt, confidence, config=config, feature_size_px=feature_size_px)


def dual_cue_batch(source_rgb, kp_src, desc_src, valid_src, kp_tgt, desc_tgt, valid_tgt, *,
                   config: CueConfig = CueConfig(), feature_size_px=None):
    """`pair_dual_cue` over a batch: every argument gains a leading B axis; returns (B, H, W, 5)."""
    chex.assert_rank([source_rgb, kp_src, desc_src, valid_src, kp_tgt, desc_tgt, valid_tgt], [4, 3, 3, 2, 3, 3, 2])
    chex.assert_equal_shape_prefix([source_rgb, kp_src, desc_src, valid_src, kp_tgt, desc_tgt, valid_tgt], 1)
    fn = lambda *a: pair_dual_cue(*a, config=config, feature_size_px=feature_size_px)  # noqa: E731
    return jax.vmap(fn)(source_rgb, kp_src, desc_src, valid_src, kp_tgt, desc_tgt, valid_tgt)
