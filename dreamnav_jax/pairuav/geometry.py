"""The PairUAV capture protocol: orbit steps, labels, camera poses and actions.

University-1652 drone views are 54 frames on a descending helical orbit around one building, the
camera aimed at it. Frame `f` (1-based) is at orbit step `k = frame_step(f)`; at step `k` the orbit
state is azimuth `4·k` degrees and distance `256 − 0.5·k` metres. A pair's label is the change of
azimuth (wrapped) and the change of distance between the two frames (`../shared/pairuav-protocol.md`).

World frame: x east, y north, z up, metres; the aim point (the target building) is the origin.
Azimuth is measured counter-clockwise from +x seen from above, so a positive heading moves the
camera counter-clockwise around the target. Camera frame (OpenCV): x right, y down, z forward.

Every function takes numpy or JAX arrays (or Python numbers) and broadcasts. With numpy inputs it
computes in numpy (exact integers, and bad frames raise `ValueError`); with JAX inputs, or inside
`jax.jit`/`jax.vmap`, it computes in `jax.numpy`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax.errors import UserError

NUM_FRAMES = 54
AZIMUTH_DEG_PER_STEP = 4.0
START_DISTANCE_M = 256.0
DISTANCE_M_PER_STEP = 0.5
PITCH_DEG = 45.0  # below the horizon, fixed for every frame
HFOV_DEG = 60.0  # not published; a reasonable constant for the synthetic stand-in
# What the orbit "distance" means. The public reconstruction reads it as the slant distance from the
# camera to the aim point; University-1652 speaks of altitude. This is the one place to change it.
DISTANCE_MODEL = "slant"  # "slant" | "altitude"

MAX_ABS_HEADING_DEG = 180.0
MAX_ABS_RANGE_M = DISTANCE_M_PER_STEP * (5 * (NUM_FRAMES - 2) + 4)  # 132 m: frame 1 to frame 54


def array_module(*xs):
    """jax.numpy if any input is a JAX array (tracers included), else numpy."""
    return jnp if any(isinstance(x, jax.Array) for x in xs) else np


def _check_frames(frame, name: str) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype.kind not in "iu":
        if frame.dtype.kind != "f" or not np.all(frame == np.round(frame)):
            raise ValueError(f"{name} must hold integer frame numbers 1..{NUM_FRAMES}; got {frame!r}")
        frame = frame.astype(np.int64)
    bad = (frame < 1) | (frame > NUM_FRAMES)
    if np.any(bad):
        raise ValueError(f"{name} must lie in 1..{NUM_FRAMES}; got {np.asarray(frame)[bad].ravel()[:5].tolist()}")
    return frame


def frame_step(frame):
    """Orbit step of a 1-based frame: 0 for frame 1, then `4 + 5·(f − 2)`: 0, 4, 9, 14, …, 264.

    Args: frame: int array (...), values in 1..54.
    Returns: int array (...).
    """
    xp = array_module(frame)
    if xp is np:
        frame = _check_frames(frame, "frame").astype(np.int64)
    else:
        frame = jnp.asarray(frame, jnp.int32)
    # widened first: steps reach 264, which a small integer type (an index's int8 frames) would wrap
    return xp.where(frame == 1, 0, 4 + 5 * (frame - 2))


def step_state(step):
    """Orbit state at a (possibly fractional) step: `(azimuth_deg, distance_m)`, azimuth unwrapped."""
    xp = array_module(step)
    step = xp.asarray(step)
    return AZIMUTH_DEG_PER_STEP * step, START_DISTANCE_M - DISTANCE_M_PER_STEP * step


def orbit_state(frame):
    """`(azimuth_deg, distance_m)` of a frame. Azimuth is unwrapped (0 … 1056°, about 2.9 turns)."""
    return step_state(frame_step(frame))


def wrap180(angle_deg):
    """Wraps degrees into [−180, 180], as an odd function: ±180 keeps the sign of its input.

    wrap180(190) = −170, wrap180(180) = 180, wrap180(−180) = −180, wrap180(540) = 180. Being odd,
    it keeps `label(b, a) = −label(a, b)` exact, and both −180 and +180 occur, as in the published labels.
    """
    xp = array_module(angle_deg)
    a = xp.asarray(angle_deg)
    r = a - 360.0 * xp.floor((a + 180.0) / 360.0)
    # XLA may divide by multiplying with 1/360, which is off by an ulp on the boundaries: clean up with
    # exact comparisons instead of trusting the floor.
    r = xp.where(r >= 180.0, r - 360.0, r)
    r = xp.where(r < -180.0, r + 360.0, r)
    return xp.where((r == -180.0) & (a > 0), 180.0, r)


def pair_label(frame_a, frame_b):
    """The benchmark label of the ordered pair (source `a`, target `b`): `(heading_deg, range_m)`.

    With `D = frame_step(b) − frame_step(a)`: heading = wrap180(4·D) in [−180, 180] degrees, and
    range = −0.5·D in [−132, 132] metres, negative when the target is later (lower, closer) in the flight.
    """
    xp = array_module(frame_a, frame_b)
    d_step = frame_step(frame_b) - frame_step(frame_a)
    return wrap180(AZIMUTH_DEG_PER_STEP * d_step), -DISTANCE_M_PER_STEP * xp.asarray(d_step)


def ordered_frame_pairs(frames=None):
    """All ordered pairs of `frames` (default 1..54), self-pairs included, source-major.

    Returns: (frame_a, frame_b), int arrays (F·F,), in the order of the `<AA>_<BB>.json` files.
    """
    frames = np.arange(1, NUM_FRAMES + 1) if frames is None else _check_frames(frames, "frames")
    frame_a, frame_b = np.meshgrid(frames, frames, indexing="ij")
    return frame_a.ravel(), frame_b.ravel()


def legal_step_differences() -> np.ndarray:
    """The 211 distinct step differences `D = step(b) − step(a)` of the frame pairs, sorted: int (211,)."""
    frame_a, frame_b = ordered_frame_pairs()
    return np.unique(frame_step(frame_b) - frame_step(frame_a))


def label_index(heading_deg, range_m):
    """The index (...) int32 into `legal_step_differences` of labels (heading_deg, range_m) (...), numpy or JAX; −1
    where a label is not one the protocol can give (its range is not −0.5·D of a legal D, or its heading is not
    wrap180(4·D) to within 0.01°, or it is not finite). The class a lattice head is trained on."""
    xp = array_module(heading_deg, range_m)
    heading_deg, range_m = xp.asarray(heading_deg, dtype=xp.float32), xp.asarray(range_m, dtype=xp.float32)
    legal = xp.asarray(legal_step_differences(), dtype=xp.float32)
    finite = xp.isfinite(heading_deg) & xp.isfinite(range_m)
    d_step = xp.round(-xp.where(finite, range_m, 0.0) / DISTANCE_M_PER_STEP)
    index = xp.clip(xp.searchsorted(legal, d_step), 0, len(legal) - 1)
    ok = (finite & (legal[index] == d_step) & (xp.abs(-DISTANCE_M_PER_STEP * d_step - range_m) < 1e-3)
          & (xp.abs(wrap180(AZIMUTH_DEG_PER_STEP * d_step - xp.where(finite, heading_deg, 0.0))) < 1e-2))
    return xp.where(ok, index, -1).astype(xp.int32)


def lattice_classes(heading_deg, range_m, *, what: str) -> np.ndarray:
    """`label_index` (N,) of labels (N,) that a classifier over the 211 legal labels trains on. A label off the lattice
    has no class (−1; its weight is 0): their count is said once, naming `what` (the pairs and who trains on them),
    and none on the lattice is a UserError, since nothing would be learned."""
    index = np.asarray(label_index(np.asarray(heading_deg), np.asarray(range_m)))
    off = int(np.sum(index < 0))
    if off == len(index):
        raise UserError(f"{what}: none of its {len(index)} labels is one the protocol's lattice holds (range −0.5 m × "
                        "a legal step difference, heading 4° × it), so a head over the 211 legal labels learns nothing")
    if off:
        print(f"{what}: {off} of {len(index)} labels are off the protocol's lattice and have no class (weight 0)")
    return index


def _lattice_cost(heading_deg, range_m, heading_sigma_deg, range_sigma_m):
    """(the legal D (211,) as floats, the cost of each for each prediction (..., 211))."""
    xp = array_module(heading_deg, range_m)
    d_step = xp.asarray(legal_step_differences(), dtype=xp.float32)
    heading_deg, range_m = xp.asarray(heading_deg)[..., None], xp.asarray(range_m)[..., None]
    cost = ((wrap180(AZIMUTH_DEG_PER_STEP * d_step - heading_deg) / heading_sigma_deg) ** 2
            + ((-DISTANCE_M_PER_STEP * d_step - range_m) / range_sigma_m) ** 2)
    return d_step, cost


def lattice_hypotheses(heading_deg, range_m, k: int, *, heading_sigma_deg, range_sigma_m):
    """The k legal labels of least snap cost (`snap_to_lattice`'s metric), best first: (..., k) heading_deg
    and (..., k) range_m. k in 1..211; numpy or JAX (jit-safe). Not part of the paper: Stage II's lattice
    candidates, which can fix a wrong turn where a grid of ±10° around the prediction cannot. NaN where the
    prediction is not finite."""
    xp = array_module(heading_deg, range_m)
    if not 1 <= k <= len(legal_step_differences()):
        raise ValueError(f"k={k} must lie in 1..{len(legal_step_differences())}")
    d_step, cost = _lattice_cost(heading_deg, range_m, heading_sigma_deg, range_sigma_m)
    best = d_step[xp.argsort(cost, axis=-1, stable=True)[..., :k]]
    finite = xp.isfinite(xp.asarray(heading_deg)) & xp.isfinite(xp.asarray(range_m))
    best = xp.where(finite[..., None], best, xp.nan)
    return wrap180(AZIMUTH_DEG_PER_STEP * best), -DISTANCE_M_PER_STEP * best


def lattice_log_prior(heading_deg, range_m, *, heading_sigma_deg, range_sigma_m):
    """The snap's metric as a distribution: log-probabilities (..., 211) over `legal_step_differences` of
    independent Gaussian errors around a prediction, log softmax(−cost / 2). numpy or JAX. A regression head's
    prior over the labels (the lattice head gives its own)."""
    xp = array_module(heading_deg, range_m)
    _, cost = _lattice_cost(heading_deg, range_m, heading_sigma_deg, range_sigma_m)
    logits = -0.5 * cost
    top = xp.max(logits, axis=-1, keepdims=True)
    return logits - top - xp.log(xp.sum(xp.exp(logits - top), axis=-1, keepdims=True))


def snap_to_lattice(heading_deg, range_m, *, heading_sigma_deg, range_sigma_m):
    """The legal label nearest to a prediction: `(heading_deg, range_m)` of the best step difference D.

    Every label is `pair_label` of some D (`legal_step_differences`), so heading and range are one
    number seen twice: heading fixes D modulo a turn (90 steps), and range gives D = −2·range to within
    about ±2·σ_r steps, so it picks the turn. The snap takes the D of least
    `(wrap180(4·D − heading) / σ_h)² + ((−0.5·D − range) / σ_r)²`, the maximum-likelihood D under
    independent Gaussian errors. Only the ratio of the sigmas matters (both finite and positive); a
    model's validation MAE_H and MAE_R are a sound choice. This is a decoding of the benchmark protocol,
    not part of the paper, exact for any data captured on the protocol's orbit (the real PairUAV too).
    Args: heading_deg, range_m: arrays (...), numpy or JAX (jit-safe). Returns: the snapped pair, (...) each;
    NaN where the prediction is not finite.
    """
    xp = array_module(heading_deg, range_m)
    d_step, cost = _lattice_cost(heading_deg, range_m, heading_sigma_deg, range_sigma_m)
    best = d_step[xp.argmin(cost, axis=-1)]
    # argmin would turn a NaN prediction into the first lattice point; a NaN stays NaN
    best = xp.where(xp.isfinite(xp.asarray(heading_deg)) & xp.isfinite(xp.asarray(range_m)), best, xp.nan)
    return wrap180(AZIMUTH_DEG_PER_STEP * best), -DISTANCE_M_PER_STEP * best


def apply_action(state, heading_deg, range_m):
    """Moves an orbit state by an action: azimuth + heading, distance + range.

    Args: state: `(azimuth_deg, distance_m)`, arrays (...); heading_deg, range_m: arrays (...).
    Returns: the new `(azimuth_deg, distance_m)`, azimuth unwrapped (not reduced mod 360).
    `apply_action(orbit_state(a), *pair_label(a, b))` lands on frame b's position exactly. The distance
    is not clipped: a range that overshoots the aim point gives a negative distance, which the caller
    must treat as it sees fit.
    """
    azimuth_deg, distance_m = state
    return azimuth_deg + heading_deg, distance_m + range_m


def camera_position(azimuth_deg, distance_m, *, pitch_deg: float = PITCH_DEG, distance_model: str = DISTANCE_MODEL):
    """3-D camera position (..., 3) in metres for an orbit state, aim point at the origin. The protocol's camera by
    default; the synthetic world can render with another (`synth.capture.Capture`), which the pipeline is not told."""
    xp = array_module(azimuth_deg, distance_m)
    az = xp.deg2rad(xp.asarray(azimuth_deg, dtype=float) if xp is np else azimuth_deg)
    distance_m = xp.asarray(distance_m)
    pitch = np.deg2rad(pitch_deg)
    if distance_model == "slant":
        height_m, horizontal_m = distance_m * np.sin(pitch), distance_m * np.cos(pitch)
    elif distance_model == "altitude":
        height_m, horizontal_m = distance_m, distance_m / np.tan(pitch)
    else:
        raise ValueError(f"distance_model must be 'slant' or 'altitude', not {distance_model!r}")
    az, height_m, horizontal_m = xp.broadcast_arrays(az, height_m, horizontal_m)
    return xp.stack([horizontal_m * xp.cos(az), horizontal_m * xp.sin(az), height_m], axis=-1)


def look_at(position, target=(0.0, 0.0, 0.0)):
    """World-from-camera rotation (..., 3, 3) of a camera at `position` (..., 3) aimed at `target`.

    Columns are the camera's x (right), y (down) and z (forward) axes in world coordinates; the camera
    has no roll (its x axis is horizontal). Undefined when looking straight down.
    """
    xp = array_module(position, target)
    position, target = xp.asarray(position, dtype=float), xp.asarray(target, dtype=float)
    forward = target - position
    forward = forward / xp.linalg.norm(forward, axis=-1, keepdims=True)
    up = xp.asarray([0.0, 0.0, 1.0])
    right = xp.cross(forward, up)
    right = right / xp.linalg.norm(right, axis=-1, keepdims=True)
    down = xp.cross(forward, right)
    return xp.stack([right, down, forward], axis=-1)


def camera_pose(azimuth_deg, distance_m, *, pitch_deg: float = PITCH_DEG, distance_model: str = DISTANCE_MODEL):
    """`(position (..., 3), world_from_camera (..., 3, 3))` of an orbit state, aimed at the origin (`camera_position`)."""
    position = camera_position(azimuth_deg, distance_m, pitch_deg=pitch_deg, distance_model=distance_model)
    return position, look_at(position)


def camera_intrinsics(width_px: int, height_px: int, hfov_deg: float) -> np.ndarray:
    """Pinhole matrix K (3, 3) with the principal point at the image centre and square pixels."""
    focal_px = 0.5 * width_px / np.tan(np.deg2rad(hfov_deg) / 2)
    return np.array([[focal_px, 0.0, width_px / 2], [0.0, focal_px, height_px / 2], [0.0, 0.0, 1.0]])


def plane_to_image(azimuth_deg, distance_m, intrinsics):
    """(..., 3, 3): a point (x, y, 1) of the ground plane z = 0 → the homogeneous pixel of the orbit camera at that
    state (numpy or JAX, as its inputs). The homography between two views of the plane is one such matrix times the
    other's inverse (`warp.action_homography`, `coarse.homography.orbit_homographies`)."""
    xp = array_module(azimuth_deg, distance_m, intrinsics)
    position, rotation = camera_pose(azimuth_deg, distance_m)
    zero, one = xp.zeros_like(position[..., 0]), xp.ones_like(position[..., 0])
    basis = xp.stack([xp.stack([one, zero, zero], -1), xp.stack([zero, one, zero], -1), -position], -1)  # e_x, e_y, −C
    return intrinsics @ xp.swapaxes(rotation, -1, -2) @ basis


def project(points_world, position, world_from_camera, intrinsics):
    """Pixel coordinates (..., 2) and depth (...,) of world points (..., 3) seen by a camera.

    Pixel (0, 0) is the top-left corner of the top-left pixel, so the image centre is (W/2, H/2).
    """
    xp = array_module(points_world, position, world_from_camera)
    camera = xp.einsum("...ji,...j->...i", world_from_camera, points_world - position)
    depth = camera[..., 2]
    pixel = xp.einsum("ij,...j->...i", xp.asarray(intrinsics), camera)
    return pixel[..., :2] / pixel[..., 2:3], depth


def apply_homography(H, points):
    """Points (K, 2) through homographies H (..., 3, 3) → (..., K, 2), numpy or JAX.

    A point sent to infinity (w ≈ 0) lands very far away rather than at NaN, so distances to it stay
    comparable (a RANSAC inlier test simply fails).
    """
    xp = array_module(H, points)
    H, points = xp.asarray(H), xp.asarray(points)
    mapped = xp.einsum("...ij,kj->...ki", H[..., :, :2], points) + H[..., None, :, 2]
    w = mapped[..., 2:]
    return mapped[..., :2] / xp.where(xp.abs(w) < 1e-9, 1e-9, w)
