"""The camera fitted on a split of labelled pairs (`dreamnav fit-fov`): the real renders' field of view is not
published, and the warp scorer, the geometric baseline and a geometry-aware world model (`world.warp_hfov_deg`) need
it. Nothing here reads the renderer's camera: `geometry.HFOV_DEG` is the fit's search range's middle at most.

What the labelled pairs can and cannot say about the camera:
  - the field of view: identified (`warp.fit_hfov`, the median of the warp's error over covered pixels after a
    per-channel gain, robust to exposure and to most parallax; towers bias it low, by 1.5 to 2 degrees measured,
    whatever the objective: a plane raised above the ground trades against a wider camera, about 1.5 deg per metre,
    so the pairs cannot separate the two, README "The protocol's warp");
  - the pitch: the protocol publishes it (45° below the horizon, `geometry.PITCH_DEG`), so it is taken as given;
  - the distance model (the orbit's distance read as the slant distance or the altitude): not identifiable from the
    ground plane's warp, and not needed by it. Reading the distance as the altitude scales every camera position
    about the aim point by 1 / sin(pitch); the ground plane through the aim point is unchanged by that scaling, so
    every plane-to-image homography, and with them the warp, stays the same (`tests/test_warp.py` checks it).
"""

from __future__ import annotations

import numpy as np

from dreamnav_jax.data.images import image_cache
from dreamnav_jax.errors import DataError
from dreamnav_jax.pairuav import dataset, geometry, splits, warp


def fit_hfov_split(root, split: str = "train", *, pairs: int = 256, size_px: int = 64, seed: int = 0,
                   progress: bool = True) -> dict:
    """The camera of a labelled split: `fit_hfov` on `pairs` seeded moving pairs (the training split knows every
    source frame, so its distance; nothing of a test split is read), at the image cache's `size_px`. Returns
    fit_hfov's dict plus the split, the size, and what the fit says of the pitch and the distance model (the module's
    note)."""
    index = dataset.load_index(root, split, progress=progress)
    if not index.labelled:
        raise DataError(f"split {split!r} of {root} is unlabelled: the field-of-view fit needs labelled pairs (train)")
    rows = splits.sample_moving_pairs(index, pairs, seed)
    if not len(rows):
        raise DataError(f"split {split!r} of {root} has no pair of two different frames to fit the field of view on")
    if np.any(index.frame_a[rows] == 0) or np.any(index.frame_b[rows] == 0):  # the source distance comes from the frame
        raise DataError(f"split {split!r} of {root} has images not named image-NN (1..54): their orbit frames, and so "
                        "the cameras' distances the fit needs, are unknown")
    images = image_cache(index, size_px, progress=progress)
    sources = images[index.image_a[rows]].astype(np.float32) / 255  # [0, 1]: an exposure is a gain there
    targets = images[index.image_b[rows]].astype(np.float32) / 255
    distance = geometry.orbit_state(np.asarray(index.frame_a[rows]).astype(np.int64))[1]
    fit = warp.fit_hfov(sources, targets, index.heading_deg[rows], index.range_m[rows], distance)
    return {**fit, "split": split, "size_px": int(size_px), "seed": int(seed),
            "pitch_deg": float(geometry.PITCH_DEG), "pitch": "the protocol's, published (not fitted)",
            "distance_model": "not identifiable from the ground plane's warp, and not needed by it (either model "
                              "gives the same warp)"}


CAMERA_FIT_SUFFIX = "_camera_fit.json"


def fitted_camera(root, split: str = "train", *, pairs: int = 256, size_px: int = 64, seed: int = 0,
                  progress: bool = True) -> dict:
    """`fit_hfov_split`, kept beside the data (`<root>/<split>_camera_fit.json`, like the other caches) and fitted
    again when the split's pairs or the fit's settings change: the camera every run on this data root uses."""
    import json
    from pathlib import Path

    from dreamnav_jax.fileio import write_text_atomic

    path = Path(root) / f"{split}{CAMERA_FIT_SUFFIX}"
    fingerprint = dataset.load_index(root, split, progress=progress).fingerprint
    settings = {"split": split, "pairs": int(pairs), "size_px": int(size_px), "seed": int(seed)}
    try:
        kept = json.loads(path.read_text())
        if kept.get("fingerprint") == fingerprint and all(kept.get("settings", {}).get(k) == v
                                                          for k, v in settings.items()):
            return kept["fit"]
    except (OSError, ValueError, AttributeError, KeyError):
        pass  # absent or damaged: fit again
    fit = fit_hfov_split(root, split, pairs=pairs, size_px=size_px, seed=seed, progress=progress)
    write_text_atomic(path, json.dumps({"fingerprint": fingerprint, "settings": settings, "fit": fit}, indent=1))
    return fit


CAMERA_TOLERANCE_DEG = 1.0  # a run's field of view this far from the data's fitted one is another camera


def check_camera(root, hfov_deg: float, what: str, split: str = "train") -> None:
    """A UserError naming `what` and both values when a data root's recorded camera fit (`fitted_camera`'s file,
    written by `dreamnav fit-fov` and `make demo`) differs from `hfov_deg` by more than `CAMERA_TOLERANCE_DEG`; nothing
    when the data root has no fit recorded."""
    from pathlib import Path

    from dreamnav_jax.errors import UserError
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
