"""The protocol's warp: a source view moved to the view after an action, by the ground plane's homography.

Every PairUAV view looks at the same aim point from the orbit (pitch 45°, a fixed field of view), so the ground
plane z = 0 seen from the source pose maps to the target pose by a homography known in closed form
(`action_homography`): the plane at the aim point seen from azimuth 0 at the source's distance, and from azimuth
`heading` at the source's distance + `range`. `warp_image` resamples the source through it (bilinear, with a
validity mask: where the target's pixel comes from inside the source image). It is exact for a flat scene; the
buildings' parallax, what the source never saw and the light are what it gets wrong.

The source's distance is not in a pair's label, and a masked test split hides its frame, so nothing here reads it
from an answer key:
  - `source_frames` lists the source frames consistent with a candidate action (the exact frame pairs of a legal
    label; for any other action, every frame whose moved distance stays on the orbit): a scorer takes the best
    over them (`warp_scores`), which only needs the two images;
  - `estimated_source_distance` is the middle of the consistent distances, for a world model that must warp
    before it sees the target.
The field of view (not published for the real renders) is fitted from labelled training pairs by `coarse.fov`.

Everything is pure JAX (jit- and vmap-able) over images (H, W, C) of any size; shapes are in the docstrings.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import geometry

MIN_HFOV_DEG, MAX_HFOV_DEG = 10.0, 120.0
_STEPS = np.asarray(geometry.frame_step(np.arange(1, geometry.NUM_FRAMES + 1)), np.float32)  # (54,)
_ORBIT_STEPS = (float(_STEPS.min()), float(_STEPS.max()))


def check_hfov(hfov_deg: float, name: str = "hfov_deg") -> float:
    """The field of view as a float, or a UserError naming `name` when it lies outside (10°, 120°)."""
    value = float(hfov_deg)
    if not MIN_HFOV_DEG < value < MAX_HFOV_DEG:
        raise UserError(f"{name}={hfov_deg!r} is outside ({MIN_HFOV_DEG:.0f}, {MAX_HFOV_DEG:.0f}) degrees: the warp "
                        "needs the cameras' horizontal field of view (fit it on the training split: dreamnav fit-fov)")
    return value


def check_action(heading_deg, range_m) -> None:
    """A UserError when concrete (not traced) actions lie outside the protocol's (|heading| ≤ 180°, |range| ≤ 132 m)."""
    if isinstance(heading_deg, jax.core.Tracer) or isinstance(range_m, jax.core.Tracer):
        return
    h, r = np.abs(np.asarray(heading_deg, np.float64)), np.abs(np.asarray(range_m, np.float64))
    bad_h = h[np.isfinite(h)] > geometry.MAX_ABS_HEADING_DEG + 1e-4
    bad_r = r[np.isfinite(r)] > geometry.MAX_ABS_RANGE_M + 1e-4
    if bad_h.any() or bad_r.any():
        raise UserError(f"warp: heading_deg up to {h.max():.1f} and range_m up to {r.max():.1f} are outside the "
                        f"protocol's actions (|heading| <= {geometry.MAX_ABS_HEADING_DEG:.0f} deg, |range| <= "
                        f"{geometry.MAX_ABS_RANGE_M:.0f} m)")


def _check_concrete(hfov_deg, heading_deg, range_m) -> None:
    """The checks that need values: skipped for traced arguments (inside jit the caller has checked)."""
    if not isinstance(hfov_deg, jax.core.Tracer):
        check_hfov(hfov_deg)
    check_action(heading_deg, range_m)


def _intrinsics(size_px: int, hfov_deg):
    """K (3, 3) of a square image with the principal point at its centre, jnp (hfov may be traced)."""
    focal = 0.5 * size_px / jnp.tan(jnp.deg2rad(jnp.asarray(hfov_deg, jnp.float32)) / 2)
    zero, one, half = jnp.zeros_like(focal), jnp.ones_like(focal), jnp.full_like(focal, size_px / 2)
    return jnp.stack([jnp.stack([focal, zero, half]), jnp.stack([zero, focal, half]), jnp.stack([zero, zero, one])])


def _plane_maps(heading_deg, range_m, source_distance_m, size_px: int, hfov_deg):
    """(source's plane → image, target's plane → image), (…, 3, 3) each."""
    K = _intrinsics(size_px, hfov_deg)
    heading = jnp.asarray(heading_deg, jnp.float32)
    source = jnp.asarray(source_distance_m, jnp.float32)
    heading, source, target = jnp.broadcast_arrays(heading, source, source + jnp.asarray(range_m, jnp.float32))
    return geometry.plane_to_image(jnp.zeros_like(heading), source, K), geometry.plane_to_image(heading, target, K)


def action_homography(heading_deg, range_m, source_distance_m, size_px: int, hfov_deg):
    """H (…, 3, 3) mapping source pixels to target pixels (pixel-corner coordinates, `geometry.project`'s) for
    the action (heading_deg, range_m) (…) from a source at `source_distance_m` (…). Only the relative azimuth
    matters: the plane is symmetric about the aim point."""
    m_a, m_b = _plane_maps(heading_deg, range_m, source_distance_m, size_px, hfov_deg)
    return m_b @ jnp.linalg.inv(m_a)


def _bilinear(image, rows, cols):
    """image (H, W, C) sampled at fractional index positions rows, cols (H', W') → (H', W', C); edges clamped."""
    h, w = image.shape[:2]
    r0, c0 = jnp.floor(rows), jnp.floor(cols)
    fr, fc = (rows - r0)[..., None], (cols - c0)[..., None]
    r0, c0 = r0.astype(jnp.int32), c0.astype(jnp.int32)

    def at(r, c):
        return image[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]

    top = at(r0, c0) * (1 - fc) + at(r0, c0 + 1) * fc
    bottom = at(r0 + 1, c0) * (1 - fc) + at(r0 + 1, c0 + 1) * fc
    return top * (1 - fr) + bottom * fr


def warp_image(image, heading_deg, range_m, source_distance_m, *, hfov_deg, fill=0.0):
    """The source image (H, H, C) (float, any range) seen after an action, by the ground plane's homography.

    heading_deg, range_m, source_distance_m: scalars (vmap for batches). Returns (warped (H, H, C) float32, valid
    (H, H) float32 in {0, 1}: 1 where the target pixel's ground point is in front of both cameras and inside the
    source image). Invalid pixels hold `fill` (a scalar or a (C,) colour). Bilinear between pixel centres; pure,
    jit- and vmap-able (hfov_deg may be traced too).
    """
    image = jnp.asarray(image, jnp.float32)
    size = image.shape[0]
    if image.ndim != 3 or image.shape[1] != size:
        raise UserError(f"warp: the image has shape {tuple(image.shape)}, not a square (H, H, C)")
    _check_concrete(hfov_deg, heading_deg, range_m)
    m_a, m_b = _plane_maps(heading_deg, range_m, source_distance_m, size, hfov_deg)
    centres = jnp.arange(size, dtype=jnp.float32) + 0.5
    u, v = jnp.meshgrid(centres, centres, indexing="xy")
    target_px = jnp.stack([u, v, jnp.ones_like(u)], -1)  # (H, H, 3)
    # through the plane explicitly, so that both cameras' sides of it can be checked
    plane = jnp.einsum("ij,hwj->hwi", jnp.linalg.inv(m_b), target_px)  # (x, y, 1)/depth_b
    source_px = jnp.einsum("ij,hwj->hwi", m_a, plane)
    depth_ok = (plane[..., 2] > 0) & (source_px[..., 2] > 0)
    w = jnp.where(jnp.abs(source_px[..., 2]) < 1e-9, 1e-9, source_px[..., 2])
    x, y = source_px[..., 0] / w, source_px[..., 1] / w
    inside = (x >= 0) & (x <= size) & (y >= 0) & (y <= size)
    valid = depth_ok & inside
    sampled = _bilinear(image, y - 0.5, x - 0.5)
    fill = jnp.broadcast_to(jnp.asarray(fill, jnp.float32), sampled.shape)
    return jnp.where(valid[..., None], sampled, fill), valid.astype(jnp.float32)


def source_frames(range_m):
    """The source frames consistent with a candidate action's range (…): (valid (…, 54) bool over frames 1..54, their
    orbit distances (54,) metres). For a legal label (D = −2·range a step difference some frame pair has), the frames a
    with a frame b at exactly step(a) + D; for any other action, every frame whose step moved by D stays on the
    orbit (0 … 264). Pure JAX. The heading is not an argument: it does not constrain the source (it fixes D only
    modulo a turn)."""
    d_step = -jnp.asarray(range_m, jnp.float32)[..., None] / geometry.DISTANCE_M_PER_STEP  # (…, 1)
    moved = jnp.asarray(_STEPS) + d_step  # (…, 54) the target's step for each source frame
    exact = jnp.any(jnp.abs(moved[..., None] - jnp.asarray(_STEPS)) < 0.25, axis=-1)
    on_orbit = (moved >= _ORBIT_STEPS[0] - 0.25) & (moved <= _ORBIT_STEPS[1] + 0.25)
    legal = jnp.any(exact, axis=-1, keepdims=True)
    distances = geometry.START_DISTANCE_M - geometry.DISTANCE_M_PER_STEP * jnp.asarray(_STEPS)
    return jnp.where(legal, exact, on_orbit), distances


def estimated_source_distance(range_m):
    """The middle of the source distances (metres, …) from which `range_m` keeps the target on the orbit: the
    world model's guess, made before it sees the target."""
    r = jnp.asarray(range_m, jnp.float32)
    near, far = geometry.START_DISTANCE_M - geometry.DISTANCE_M_PER_STEP * _ORBIT_STEPS[1], geometry.START_DISTANCE_M
    lo, hi = jnp.maximum(near, near - r), jnp.minimum(far, far - r)
    return jnp.where(lo <= hi, 0.5 * (lo + hi), 0.5 * (near + far))


def warp_to_action(image, heading_deg, range_m, *, hfov_deg):
    """`warp_image` from the estimated source distance, invalid pixels filled with the source's mean colour:
    the protocol's warp as a world model (what the geometry-aware one is conditioned on). image (H, H, C)."""
    image = jnp.asarray(image, jnp.float32)
    return warp_image(image, heading_deg, range_m, estimated_source_distance(range_m), hfov_deg=hfov_deg,
                      fill=jnp.mean(image, axis=(0, 1)))


def _fill_mse(source, target, heading_deg, range_m, source_distance_m, hfov_deg):
    warped, _ = warp_image(source, heading_deg, range_m, source_distance_m, hfov_deg=hfov_deg,
                           fill=jnp.mean(source, axis=(0, 1)))
    return jnp.mean((warped - target) ** 2)


ROBUST_TRUNCATION = 0.1  # of the intensity range's half (13 grey levels in [-1, 1]): beyond it, a pixel is an outlier
ROBUST_REFIT = 2.0  # the robust affine's inliers: residuals within this many times the mean one


def _fit_affine(warped, target, weight):
    """Per channel (a, b) of the least-squares a·warped + b ≈ target over pixels weighted by `weight` (H, H, 1)."""
    count = jnp.maximum(jnp.sum(weight), 1.0)
    mean_w = jnp.sum(weight * warped, axis=(0, 1)) / count
    mean_t = jnp.sum(weight * target, axis=(0, 1)) / count
    cov = jnp.sum(weight * (warped - mean_w) * (target - mean_t), axis=(0, 1)) / count
    var = jnp.sum(weight * (warped - mean_w) ** 2, axis=(0, 1)) / count
    gain = jnp.clip(cov / jnp.maximum(var, 1e-6), 0.0, 4.0)  # a negative or huge gain is no exposure change
    return gain, mean_t - gain * mean_w


def _affine_corrected(source, target, heading_deg, range_m, source_distance_m, hfov_deg, robust: bool = False):
    """The source warped (uncovered pixels: its mean colour) and mapped per channel by the affine a·x + b that best
    fits the target over the covered pixels (least squares): a flight's auto exposure and white balance undone, in
    any intensity range. `robust`: fitted again twice over the covered pixels whose residual is within
    `ROBUST_REFIT` times the mean one, so that what the plane cannot explain does not bend the fit. Returns
    (corrected (H, H, C), valid (H, H))."""
    warped, valid = warp_image(source, heading_deg, range_m, source_distance_m, hfov_deg=hfov_deg,
                               fill=jnp.mean(source, axis=(0, 1)))
    weight = valid[..., None]
    gain, offset = _fit_affine(warped, target, weight)
    for _ in range(2 if robust else 0):
        residual = jnp.mean(jnp.abs(gain * warped + offset - target), axis=-1)
        typical = jnp.sum(valid * residual) / jnp.maximum(jnp.sum(valid), 1.0)  # a median costs 20x the warp
        inlier = (residual <= ROBUST_REFIT * typical + 1e-6)[..., None]
        gain, offset = _fit_affine(warped, target, weight * inlier)
    return gain * warped + offset, valid


def _gain_mse(source, target, heading_deg, range_m, source_distance_m, hfov_deg):
    corrected, _ = _affine_corrected(source, target, heading_deg, range_m, source_distance_m, hfov_deg)
    return jnp.mean((corrected - target) ** 2)


def _robust_error(source, target, heading_deg, range_m, source_distance_m, hfov_deg):
    """The mean over every pixel of the affine-corrected absolute error (mean over channels), truncated at
    `ROBUST_TRUNCATION` · the target's half-range: a pixel the plane's warp gets wrong (a tower's parallax, what the
    source never saw) costs the same under every candidate, so the others decide; uncovered pixels still count. (A
    median over every pixel failed the test's flat scene once the uncovered and the overwritten pixels passed half.)"""
    corrected, _ = _affine_corrected(source, target, heading_deg, range_m, source_distance_m, hfov_deg, robust=True)
    scale = 0.5 * (jnp.max(target) - jnp.min(target))
    error = jnp.mean(jnp.abs(corrected - target), axis=-1)
    return jnp.mean(jnp.minimum(error, ROBUST_TRUNCATION * jnp.maximum(scale, 1e-6)))


# the warp scorer's per-candidate error (lower is better): "mse" the protocol's plain pixel MSE; "gain" the MSE after
# a per-channel affine fitted over the covered pixels (light); "robust" the truncated absolute error after it (light
# and parallax)
WARP_ERRORS = {"mse": _fill_mse, "gain": _gain_mse, "robust": _robust_error}


def _error_fn(error: str):
    if error not in WARP_ERRORS:
        raise UserError(f"warp: error={error!r} is not one of {tuple(WARP_ERRORS)}")
    return WARP_ERRORS[error]


def _pair(source, target):
    source, target = jnp.asarray(source, jnp.float32), jnp.asarray(target, jnp.float32)
    if source.ndim != 3 or source.shape[0] != source.shape[1]:
        raise UserError(f"warp: the source has shape {tuple(source.shape)}, not a square (H, H, C)")
    if target.shape != source.shape:
        raise UserError(f"warp: the target has shape {tuple(target.shape)}, the source {tuple(source.shape)}: "
                        "give both at one size (resize them as the image cache does)")
    return source, target


def warp_scores(source, target, candidates, *, hfov_deg, error: str = "mse"):
    """The warp as a scorer (lower is better): for each candidate (K, 2) (heading_deg, range_m), the least error
    (`WARP_ERRORS[error]`, default the pixel MSE) between the target and the source warped under it, over the source
    frames consistent with it (`source_frames`); uncovered pixels count as the source's mean colour. source, target
    (H, H, 3) float in one range. Returns (scores (K,), the best source frame per candidate (K,) int, 1-based)."""
    source, target = _pair(source, target)
    error_fn = _error_fn(error)
    if candidates.ndim != 2 or candidates.shape[-1] != 2:
        raise UserError(f"warp_scores: candidates have shape {tuple(candidates.shape)}, not (K, 2) (heading_deg, "
                        "range_m)")
    _check_concrete(hfov_deg, candidates[:, 0], candidates[:, 1])
    valid, distances = source_frames(candidates[:, 1])  # (K, 54), (54,)

    def per_candidate(action, ok):
        errors = jax.vmap(lambda d: error_fn(source, target, action[0], action[1], d, hfov_deg))(distances)
        errors = jnp.where(ok, errors, jnp.inf)
        return jnp.min(errors), jnp.argmin(errors) + 1

    return jax.vmap(per_candidate)(candidates, valid)


@functools.lru_cache(maxsize=1)
def _frame_pairs():
    frame_a, frame_b = geometry.ordered_frame_pairs()
    heading, range_m = geometry.pair_label(frame_a, frame_b)
    d_step = geometry.frame_step(frame_b) - geometry.frame_step(frame_a)
    label = np.searchsorted(geometry.legal_step_differences(), d_step)  # (2916,) index into the 211 labels
    distance = geometry.orbit_state(frame_a)[1]
    return (np.asarray(heading, np.float32), np.asarray(range_m, np.float32), np.asarray(distance, np.float32),
            label.astype(np.int32))


def lattice_labels() -> np.ndarray:
    """The 211 legal labels (211, 2) (heading_deg, range_m), in the order of `geometry.legal_step_differences`."""
    d_step = geometry.legal_step_differences()
    heading, range_m = geometry.wrap180(geometry.AZIMUTH_DEG_PER_STEP * d_step), -geometry.DISTANCE_M_PER_STEP * d_step
    return np.stack([heading, range_m], axis=1).astype(np.float32)


def _frame_pair_errors(source, target, hfov_deg, error: str, chunk: int):
    """The warp's error (2,916,) of every ordered frame pair (a source at frame a warped to frame b), and the label
    index (2,916,) of each pair."""
    source, target = _pair(source, target)
    error_fn = _error_fn(error)
    _check_concrete(hfov_deg, 0.0, 0.0)
    if not (isinstance(chunk, (int, np.integer)) and chunk >= 1):
        raise UserError(f"warp: chunk={chunk!r} must be a positive whole number of frame pairs")
    heading, range_m, distance, label = _frame_pairs()
    pairs = len(label)
    padded = np.minimum(np.arange(-(-pairs // chunk) * chunk), pairs - 1)  # the last chunk filled with the last pair
    one = lambda h, r, d: error_fn(source, target, h, r, d, hfov_deg)  # noqa: E731
    errors = jax.lax.map(lambda hrd: jax.vmap(one)(*hrd), tuple(jnp.asarray(x[padded]).reshape(-1, chunk)
                                                                for x in (heading, range_m, distance)))
    return errors.reshape(-1)[:pairs], jnp.asarray(label)


def lattice_warp_scores(source, target, *, hfov_deg, error: str = "mse", chunk: int = 243):
    """`warp_scores` of all 211 legal labels at once (211,), from the 2,916 ordered frame pairs (a source at frame
    a warped to frame b; each label's score is the best over its pairs): a quarter of the warps that 211 × 54
    masked candidates would take. source, target (H, H, 3) float in one range. `chunk` pairs are warped at a time
    (memory)."""
    errors, label = _frame_pair_errors(source, target, hfov_deg, error, chunk)
    return jax.ops.segment_min(errors, label, num_segments=len(geometry.legal_step_differences()))


def lattice_best_sources(source, target, *, hfov_deg, error: str = "mse", chunk: int = 243):
    """`lattice_warp_scores` (211,) with each label's best source distance (211,) metres (that of the frame pair
    whose warp scored it): what `warp_scores` gives for the 211 labels as candidates (its best frame's distance), at a
    quarter of the warps."""
    errors, label = _frame_pair_errors(source, target, hfov_deg, error, chunk)
    labels = len(geometry.legal_step_differences())
    per_label = jnp.where(label[None, :] == jnp.arange(labels)[:, None], errors[None, :], jnp.inf)  # (211, 2916)
    best = jnp.argmin(per_label, axis=1)
    return per_label[jnp.arange(labels), best], jnp.asarray(_frame_pairs()[2])[best]


def frame_distance(frame):
    """The orbit distance (metres, …) of 1-based frame numbers (…): `warp_scores`'s best frames as distances."""
    return jnp.asarray(geometry.START_DISTANCE_M - geometry.DISTANCE_M_PER_STEP * _STEPS)[jnp.asarray(frame) - 1]


def gain_corrected_warp(source, target, heading_deg, range_m, source_distance_m, *, hfov_deg):
    """The source (H, H, C) warped by an action from a source distance, with the per-channel affine that best fits
    the target over the covered pixels applied (what the "gain" error measures): (corrected (H, H, C), valid (H, H))."""
    return _affine_corrected(source, target, heading_deg, range_m, source_distance_m, hfov_deg)
