"""A classical geometric baseline with no training: OpenCV homography → the nearest orbit pose pair.

From the same matches Stage I uses (cached SIFT features, mutual nearest neighbours with the ratio
test, in JAX), OpenCV fits the ground-plane homography between the two views with RANSAC. The orbit
model predicts that homography exactly for every pair of orbit frames (a, b): the plane z = 0 seen
from the two camera poses. The prediction is the label of the frame pair whose model homography moves
a grid of image points closest to where the fitted one moves them.

It leans on the capture protocol as a strong competitor should: the camera's field of view (60° in
the synthetic world; not published for the real renders, so an argument), the orbit's distances, and
the lattice of legal labels. Pairs with too few matches for a homography fall back to "no motion".
"""

from __future__ import annotations

import functools

import numpy as np

from dreamnav_jax.pairuav import geometry

MIN_MATCHES = 8


def orbit_homographies(width_px: int, height_px: int, hfov_deg: float):
    """Ground-plane homographies (2916, 3, 3) from frame a's image to frame b's, for every ordered pair.

    Only the relative azimuth matters (the plane is symmetric about the aim point), so frame a sits at
    azimuth 0 and frame b at the pair's heading. Returns (frame_a (2916,), frame_b (2916,), H).
    """
    frame_a, frame_b = geometry.ordered_frame_pairs()
    heading, _ = geometry.pair_label(frame_a, frame_b)
    K = geometry.camera_intrinsics(width_px, height_px, hfov_deg)

    m_a = geometry.plane_to_image(np.zeros_like(heading), geometry.orbit_state(frame_a)[1], K)
    m_b = geometry.plane_to_image(heading, geometry.orbit_state(frame_b)[1], K)
    return frame_a, frame_b, m_b @ np.linalg.inv(m_a)


class GeometricBaseline:
    """Predicts (heading_deg, range_m) of a pair from its matched keypoints."""

    def __init__(self, width_px: int, height_px: int, hfov_deg: float, ransac_px: float | None = None):
        self.frame_a, self.frame_b, self.model_h = orbit_homographies(width_px, height_px, hfov_deg)
        heading, range_m = geometry.pair_label(self.frame_a, self.frame_b)
        self.labels = np.stack([heading, range_m], axis=1)
        # where the scene is: a grid over the central part of the image, where the ground dominates
        u = np.linspace(0.2, 0.8, 7)
        self.grid = np.stack(np.meshgrid(u * width_px, u * height_px), -1).reshape(-1, 2)
        self.model_grid = geometry.apply_homography(self.model_h, self.grid)  # (2916, G, 2)
        self.ransac_px = ransac_px if ransac_px is not None else 0.015 * max(width_px, height_px)

    def predict(self, points_src, points_tgt):
        """points (M, 2) matched pixel positions → ((heading_deg, range_m), ok: whether a fit was found)."""
        import cv2

        if len(points_src) < MIN_MATCHES:
            return np.zeros(2), False
        H, inliers = cv2.findHomography(points_src.astype(np.float64), points_tgt.astype(np.float64),
                                        cv2.RANSAC, self.ransac_px)
        if H is None or inliers is None or int(inliers.sum()) < MIN_MATCHES:
            return np.zeros(2), False
        fitted = geometry.apply_homography(H, self.grid)  # (G, 2)
        cost = np.median(np.linalg.norm(self.model_grid - fitted[None], axis=-1), axis=-1)
        return self.labels[int(np.argmin(cost))], True


@functools.lru_cache(maxsize=4)
def pair_matcher(ratio: float):
    import jax

    from dreamnav_jax import compiles
    from dreamnav_jax.coarse.cues import match_mutual_nn

    return jax.jit(jax.vmap(lambda da, va, db, vb: match_mutual_nn(da, va, db, vb, ratio=ratio)),
                   compiler_options=compiles.COMPUTE_BOUND)


def predict_features(baseline: GeometricBaseline, cue_config, kp_a, desc_a, valid_a, kp_b, desc_b, valid_b):
    """Predictions (B, 2) and whether each had a verified fit (B,) bool, from the padded features of B image
    pairs (keypoints (B, K, 2), descriptors (B, K, D), valid (B, K); numpy), matched as Stage I matches them."""
    import jax.numpy as jnp

    idx, confidence, matched = (np.asarray(x) for x in pair_matcher(cue_config.ratio)(
        jnp.asarray(desc_a), jnp.asarray(valid_a), jnp.asarray(desc_b), jnp.asarray(valid_b)))
    keep = matched & (confidence > cue_config.tau)
    out, fitted = np.zeros((len(kp_a), 2)), np.zeros(len(kp_a), bool)
    for j in range(len(kp_a)):
        out[j], fitted[j] = baseline.predict(kp_a[j][keep[j]], kp_b[j][idx[j][keep[j]]])
    return out, fitted


def predict_pairs(index, features, cue_config, rows=None, *, hfov_deg: float, batch_size: int = 256,
                  progress: bool = True):
    """Predictions (N, 2) for `rows` of a PairIndex, and whether each had a verified fit (N,) bool (the others
    are predicted as no motion). `hfov_deg`: the cameras' field of view the model homographies assume (fit it:
    `dreamnav fit-fov`)."""
    from tqdm.auto import tqdm

    rows = np.arange(len(index)) if rows is None else np.asarray(rows)
    width, height = (int(v) for v in np.unique(features.image_size_px, axis=0)[0])
    baseline = GeometricBaseline(width, height, hfov_deg)
    out, fitted = np.zeros((len(rows), 2)), np.zeros(len(rows), bool)
    f = features
    for start in tqdm(range(0, len(rows), batch_size), desc="geometric baseline", disable=not progress, leave=False):
        chunk = rows[start:start + batch_size]
        a, b = index.image_a[chunk], index.image_b[chunk]
        out[start:start + len(chunk)], fitted[start:start + len(chunk)] = predict_features(
            baseline, cue_config, f.keypoints_px[a], f.descriptors[a], f.valid[a], f.keypoints_px[b], f.descriptors[b],
            f.valid[b])
    return out, fitted
