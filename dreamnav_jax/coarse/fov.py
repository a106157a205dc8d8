"""The camera fitted on a split of labelled pairs (`dreamnav fit-fov`): the real renders' field of view is not
published, and the warp scorer, the geometric baseline and a geometry-aware world model (`world.warp_hfov_deg`) need
it. Nothing here reads the renderer's camera: `geometry.HFOV_DEG` is at most inside the fit's search range.

The fit is epipolar. A training pair's label and its source frame give the two cameras' relative pose in closed
form (the orbit, `geometry.camera_pose`), so each SIFT match between the two images (matched as Stage I matches
them) must lie on its epipolar line, x_b^T K^-T [t]x R K^-1 x_a = 0, whatever the depth of the point it sees. The
field of view (K's focal length) is the one whose epipolar lines pass nearest the matches (the Sampson distance,
truncated so that wrong matches count as a constant). Unlike aligning the images under the ground plane's warp (the
fit this replaced), it is not biased by what stands above the plane: towers and trees obey the epipolar constraint
as the ground does, while under the plane's warp their parallax trades against a wider camera (the photometric fit
landed 2.1 degrees low of the harder world's 54 degrees; this one within 0.1, README "The protocol's warp").

What the labelled pairs can and cannot say about the camera:
  - the field of view: identified by every pair that turns (a heading change); a pair that only changes its range
    moves along its optical axis, whose epipolar lines are radial at any field of view, and says nothing;
  - the pitch: the protocol publishes it (45 degrees below the horizon, `geometry.PITCH_DEG`), and the warp takes
    it as given; the fit checks it (`pitch_fit_deg`, the pitch whose best field of view fits the matches best),
    which is identified only weakly (a degree of pitch costs a few per mille of the fit's error);
  - the distance model (the orbit's distance read as the slant distance or the altitude): not identifiable, and not
    needed. Reading the distance as the altitude scales every camera position about the aim point by 1 / sin(pitch):
    the relative rotations are unchanged and every translation is scaled, so the epipolar geometry is the same, and
    so is the ground plane's warp (`tests/test_warp.py`).
"""

from __future__ import annotations

import numpy as np

from dreamnav_jax.errors import DataError, UserError
from dreamnav_jax.pairuav import dataset, geometry, splits

FIT_PAIRS = 1024  # seeded training pairs (at most 2,048 images to run SIFT on)
MIN_TURNING_PAIRS = 3  # pairs with a heading change: fewer rank fields of view by one or two images
MIN_MATCHES = 32  # SIFT matches over all the pairs
SAMPSON_PX = 2.0  # a match this far (pixels of a 256 px image) from its epipolar line is counted as wrong
HFOV_GRID_DEG = np.arange(20.0, 100.25, 0.5)
PITCH_GRID_DEG = np.arange(35.0, 55.5, 1.0)


def _skew(t):
    """(..., 3) → the cross-product matrices (..., 3, 3)."""
    zero = np.zeros(t.shape[:-1])
    x, y, z = t[..., 0], t[..., 1], t[..., 2]
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)


def essential_matrices(heading_deg, range_m, source_distance_m, *, pitch_deg: float = geometry.PITCH_DEG):
    """E (N, 3, 3) with x_b^T E x_a = 0 for the normalised camera rays x_a, x_b of one world point seen by a pair's
    source (azimuth 0 at `source_distance_m`) and target (azimuth `heading_deg` at the distance + `range_m`), all (N,);
    its translation of unit length (the scale of a translation is not in the epipolar constraint)."""
    heading_deg, source_distance_m = np.broadcast_arrays(np.asarray(heading_deg, np.float64),
                                                         np.asarray(source_distance_m, np.float64))
    position_a, rotation_a = geometry.camera_pose(np.zeros_like(heading_deg), source_distance_m, pitch_deg=pitch_deg)
    position_b, rotation_b = geometry.camera_pose(heading_deg, source_distance_m + np.asarray(range_m, np.float64),
                                                  pitch_deg=pitch_deg)
    rotation = np.swapaxes(rotation_b, -1, -2) @ rotation_a  # camera a → camera b
    translation = np.einsum("nji,nj->ni", rotation_b, position_a - position_b)
    translation /= np.maximum(np.linalg.norm(translation, axis=-1, keepdims=True), 1e-12)
    return _skew(translation) @ rotation


def sampson_px2(fundamental, points_a_px, points_b_px):
    """Squared Sampson distances (M,) of matches (M, 2) each under their pair's fundamental matrix (M, 3, 3): the
    first-order squared pixel distance of a match from satisfying x_b^T F x_a = 0."""
    a = np.concatenate([points_a_px, np.ones((len(points_a_px), 1))], axis=1)
    b = np.concatenate([points_b_px, np.ones((len(points_b_px), 1))], axis=1)
    line_b = np.einsum("mij,mj->mi", fundamental, a)
    line_a = np.einsum("mji,mj->mi", fundamental, b)
    norm = line_b[:, 0] ** 2 + line_b[:, 1] ** 2 + line_a[:, 0] ** 2 + line_a[:, 1] ** 2
    return np.sum(b * line_b, axis=1) ** 2 / np.maximum(norm, 1e-12)


def _parabola_vertex(grid, cost, best: int) -> float:
    """The vertex of the parabola through the grid's best point and its two neighbours (the point itself at an edge)."""
    if not 0 < best < len(grid) - 1:
        return float(grid[best])
    y0, y1, y2 = cost[best - 1:best + 2]
    denom = y0 - 2 * y1 + y2
    return float(grid[best] + (0.5 * (grid[best + 1] - grid[best]) * (y0 - y2) / denom if denom > 0 else 0.0))


def fit_camera(points_a_px, points_b_px, heading_deg, range_m, source_distance_m, *, width_px: int, height_px: int,
               hfov_grid_deg=HFOV_GRID_DEG, pitch_grid_deg=PITCH_GRID_DEG) -> dict:
    """The field of view whose epipolar geometry best explains a set of labelled pairs' matches.

    points_a_px, points_b_px: one (M_i, 2) array of matched pixel positions (pixel-corner coordinates, as
    `geometry.project` and the feature cache) per pair, in images of `width_px` × `height_px`; heading_deg, range_m,
    source_distance_m: the pairs' labels and source distances (N,). The cost is the mean over matches of the squared
    Sampson distance truncated at `SAMPSON_PX` (scaled to the width); the field of view is the parabola's vertex
    about the grid's best at the protocol's pitch. Returns {"hfov_deg", "pitch_fit_deg", "pairs", "turning_pairs",
    "matches", "inlier_share", "grid_deg", "error"}. Self-pairs and pairs that only change range carry no
    information about the field of view; too few of the others, or of matches, is a UserError saying what it needs.
    """
    heading_deg, range_m = np.asarray(heading_deg, np.float64), np.asarray(range_m, np.float64)
    source_distance_m = np.asarray(source_distance_m, np.float64)
    if not (len(points_a_px) == len(points_b_px) == len(heading_deg) == len(range_m) == len(source_distance_m)):
        raise UserError("fit_camera: the matches, labels and source distances must list the same pairs")
    if not np.any((heading_deg != 0) | (range_m != 0)):
        raise UserError("fit_camera: every pair is a self-pair; the field of view needs pairs that move")
    turning = np.abs(geometry.wrap180(heading_deg)) > 0
    if turning.sum() < MIN_TURNING_PAIRS:
        raise UserError(f"fit_camera: {int(turning.sum())} pair(s) that turn (a heading change); the field of view "
                        f"needs at least {MIN_TURNING_PAIRS} (a pair that only changes its range moves along its "
                        "optical axis and says nothing of it)")
    counts = np.array([len(p) for p in points_a_px])
    if counts.sum() < MIN_MATCHES:
        raise UserError(f"fit_camera: {int(counts.sum())} SIFT match(es) over {len(counts)} pairs; the field of view "
                        f"needs at least {MIN_MATCHES} (images this small or this plain cannot fit it)")
    points_a = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in points_a_px])
    points_b = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in points_b_px])
    pair_of = np.repeat(np.arange(len(counts)), counts)
    threshold_px2 = (SAMPSON_PX * width_px / 256) ** 2
    hfov_grid = np.asarray(hfov_grid_deg, np.float64)

    def costs(pitch_deg, grid):
        essential = essential_matrices(heading_deg, range_m, source_distance_m, pitch_deg=pitch_deg)[pair_of]
        out = np.empty(len(grid))
        for i, hfov in enumerate(grid):
            k_inv = np.linalg.inv(geometry.camera_intrinsics(width_px, height_px, hfov))
            distance = sampson_px2(k_inv.T @ essential @ k_inv, points_a, points_b)
            out[i] = np.mean(np.minimum(distance, threshold_px2))
        return out

    error = costs(geometry.PITCH_DEG, hfov_grid)
    best = int(np.argmin(error))
    hfov = _parabola_vertex(hfov_grid, error, best)
    # the pitch's check: each pitch at its own best field of view, searched within 15 degrees of the protocol pitch's
    # (a degree of pitch moves the best field of view by under one: measured on the harder world's training pairs)
    pitch_grid = np.asarray(pitch_grid_deg, np.float64)
    near = hfov_grid[np.abs(hfov_grid - hfov) <= 15.0]
    pitch_error = np.array([np.min(costs(p, near)) for p in pitch_grid])
    k_inv = np.linalg.inv(geometry.camera_intrinsics(width_px, height_px, hfov))
    essential = essential_matrices(heading_deg, range_m, source_distance_m)[pair_of]
    inliers = sampson_px2(k_inv.T @ essential @ k_inv, points_a, points_b) < threshold_px2
    return {"hfov_deg": hfov, "pitch_fit_deg": _parabola_vertex(pitch_grid, pitch_error, int(np.argmin(pitch_error))),
            "pairs": int(len(counts)), "turning_pairs": int(turning.sum()), "matches": int(counts.sum()),
            "inlier_share": float(inliers.mean()), "grid_deg": [float(hfov_grid[0]), float(hfov_grid[-1])],
            "error": [float(v) for v in error]}


def fit_hfov_split(root, split: str = "train", *, pairs: int = FIT_PAIRS, seed: int = 0, progress: bool = True) -> dict:
    """The camera of a labelled split: `fit_camera` on `pairs` seeded moving pairs (the training split knows every
    source frame, so its distance; nothing of a test split is read). SIFT runs on just the images those pairs read,
    at their own size (at most 2 × `pairs` of them: a few seconds where the whole real training split would take
    minutes), and they are matched as Stage I matches them. Returns fit_camera's dict plus the split, the seed, the
    images' size and what the fit says of the pitch and the distance model (the module's note)."""
    import jax.numpy as jnp

    from dreamnav_jax.coarse.cues import CueConfig
    from dreamnav_jax.coarse.homography import pair_matcher
    from dreamnav_jax.data.features import FeatureConfig, extract_padded
    from dreamnav_jax.fileio import map_threads
    from dreamnav_jax.pairuav.image_files import load_image

    index = dataset.load_index(root, split, progress=progress)
    if not index.labelled:
        raise DataError(f"split {split!r} of {root} is unlabelled: the field-of-view fit needs labelled pairs (train)")
    rows = splits.sample_moving_pairs(index, pairs, seed)
    if not len(rows):
        raise DataError(f"split {split!r} of {root} has no pair of two different frames to fit the field of view on")
    if np.any(index.frame_a[rows] == 0) or np.any(index.frame_b[rows] == 0):  # the source distance comes from the frame
        raise DataError(f"split {split!r} of {root} has images not named image-NN (1..54): their orbit frames, and so "
                        "the cameras' distances the fit needs, are unknown")
    images, slot = np.unique(np.concatenate([index.image_a[rows], index.image_b[rows]]), return_inverse=True)
    slot_a, slot_b = slot[:len(rows)], slot[len(rows):]
    features = FeatureConfig()

    def extract(image_id):
        image = load_image(index.image_path(int(image_id)))
        return (*extract_padded(image, features), (image.shape[1], image.shape[0]))

    extracted = list(map_threads(extract, images, desc="SIFT for the camera fit", progress=progress))
    keypoints, descriptors, _, valid, sizes = (np.stack(field) for field in zip(*extracted))
    sizes = np.unique(sizes, axis=0)
    if len(sizes) != 1:
        raise DataError(f"split {split!r} of {root} has images of {len(sizes)} sizes: the camera fit needs one")
    cues = CueConfig()
    points_a, points_b = [], []
    for chunk in np.array_split(np.arange(len(rows)), max(1, len(rows) // 256)):
        a, b = slot_a[chunk], slot_b[chunk]
        matched_in_b, confidence, matched = (np.asarray(x) for x in pair_matcher(cues.ratio)(
            jnp.asarray(descriptors[a]), jnp.asarray(valid[a]), jnp.asarray(descriptors[b]), jnp.asarray(valid[b])))
        keep = matched & (confidence > cues.tau)
        for j in range(len(chunk)):
            points_a.append(keypoints[a[j]][keep[j]])
            points_b.append(keypoints[b[j]][matched_in_b[j][keep[j]]])
    distance = geometry.orbit_state(np.asarray(index.frame_a[rows]).astype(np.int64))[1]
    width, height = (int(v) for v in sizes[0])
    try:
        fit = fit_camera(points_a, points_b, index.heading_deg[rows], index.range_m[rows], distance,
                         width_px=width, height_px=height)
    except UserError as e:  # say which data the pairs came from
        raise DataError(f"split {split!r} of {root}: {e}") from None
    return {**fit, "method": "epipolar (SIFT matches against the labels' relative poses)", "split": split,
            "seed": int(seed), "size_px": [width, height], "pitch_deg": float(geometry.PITCH_DEG),
            "pitch": f"the protocol's, published (not fitted); the pairs' best pitch is {fit['pitch_fit_deg']:.1f} deg",
            "distance_model": "not identifiable from the pairs, and not needed by the warp (either model gives the same "
                              "epipolar geometry and the same ground-plane warp)"}


CAMERA_FIT_SUFFIX = "_camera_fit.json"


def fitted_camera(root, split: str = "train", *, pairs: int = FIT_PAIRS, seed: int = 0, progress: bool = True) -> dict:
    """`fit_hfov_split`, kept beside the data (`<root>/<split>_camera_fit.json`, like the other caches) and fitted
    again when the split's pairs or the fit's settings change: the camera every run on this data root uses."""
    import json
    from pathlib import Path

    from dreamnav_jax.fileio import write_text_atomic

    path = Path(root) / f"{split}{CAMERA_FIT_SUFFIX}"
    fingerprint = dataset.load_index(root, split, progress=progress).fingerprint
    settings = {"split": split, "pairs": int(pairs), "seed": int(seed), "method": "epipolar"}
    try:
        kept = json.loads(path.read_text())
        if kept.get("fingerprint") == fingerprint and all(kept.get("settings", {}).get(k) == v
                                                          for k, v in settings.items()):
            return kept["fit"]
    except (OSError, ValueError, AttributeError, KeyError):
        pass  # absent or damaged: fit again
    fit = fit_hfov_split(root, split, pairs=pairs, seed=seed, progress=progress)
    write_text_atomic(path, json.dumps({"fingerprint": fingerprint, "settings": settings, "fit": fit}, indent=1))
    return fit


CAMERA_TOLERANCE_DEG = 1.0  # a run's field of view this far from the data's fitted one is another camera


def check_camera(root, hfov_deg: float, what: str, split: str = "train") -> None:
    """A UserError naming `what` and both values when a data root's recorded camera fit (`fitted_camera`'s file,
    written by `dreamnav fit-fov` and `make demo`) differs from `hfov_deg` by more than `CAMERA_TOLERANCE_DEG`; nothing
    when the data root has no fit recorded."""
    from pathlib import Path

    from dreamnav_jax.fileio import read_json

    path = Path(root) / f"{split}{CAMERA_FIT_SUFFIX}"
    if not path.is_file():
        return
    record = read_json(path, what="the data root's camera fit (dreamnav fit-fov writes it)")
    try:
        fitted = float(record["fit"]["hfov_deg"])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{path} holds no fit.hfov_deg; fit the camera again: dreamnav fit-fov --data {root}") from None
    if abs(fitted - float(hfov_deg)) > CAMERA_TOLERANCE_DEG:
        raise UserError(f"{what} assumes a {float(hfov_deg):.2f} deg field of view, but the camera fitted on {root}'s "
                        f"{split} split ({path}) has {fitted:.2f} deg: set world.warp_hfov_deg={fitted:.2f} (and train "
                        "the world model with it), or fit again with dreamnav fit-fov")


def camera_hfov(world_train_config, split: str = "train", progress: bool = False) -> float:
    """The cameras' field of view for a world model's run: its config's `world.warp_hfov_deg` where set (what a
    geometry-aware model was trained with), else the camera fitted on its data root's `split` (`fitted_camera`,
    cached). Never the renderer's constant."""
    from pathlib import Path

    hfov = world_train_config.world.warp_hfov_deg
    if hfov is not None:
        return float(hfov)
    root = Path(world_train_config.data_root)
    if not (root / split).is_dir():
        raise DataError(f"world.warp_hfov_deg is not set and {root} has no {split} split to fit the cameras' field of "
                        "view on: set it (dreamnav fit-fov on the training data prints it)")
    return float(fitted_camera(root, split, progress=progress)["hfov_deg"])


def with_fitted_camera(world_train_config, split: str = "train", progress: bool = False):
    """A `WorldTrainConfig` whose world model, if it warps the source (`WorldConfig.uses_warp`, or its imagined views
    composite the warp), has its field of view: its own where set, else `camera_hfov`'s fit. A model that does not
    warp is returned as it is."""
    import dataclasses

    world = world_train_config.world
    if world.warp_hfov_deg is not None or not (world.uses_warp or world.composite):
        return world_train_config
    hfov = camera_hfov(world_train_config, split, progress)
    return dataclasses.replace(world_train_config, world=dataclasses.replace(world, warp_hfov_deg=hfov))
