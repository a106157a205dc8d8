"""The warp's field of view fitted on a split of labelled pairs (`dreamnav fit-fov`): the real renders' is not
published, and a geometry-aware world model (`world.warp_hfov_deg`) and the warp scorer need it."""

from __future__ import annotations

import numpy as np

from dreamnav_jax.data.images import image_cache
from dreamnav_jax.errors import DataError
from dreamnav_jax.pairuav import dataset, geometry, warp


def fit_hfov_split(root, split: str = "train", *, pairs: int = 256, size_px: int = 64, seed: int = 0,
                   progress: bool = True) -> dict:
    """`fit_hfov` on `pairs` seeded moving pairs of a labelled split (the training split knows every source frame, so
    its distance; nothing of a test split is read), at the image cache's `size_px`. Returns fit_hfov's dict plus
    the split and size."""
    index = dataset.load_index(root, split, progress=progress)
    if not index.labelled:
        raise DataError(f"split {split!r} of {root} is unlabelled: the field-of-view fit needs labelled pairs (train)")
    moving = np.flatnonzero(np.asarray(index.frame_a) != np.asarray(index.frame_b))
    if not len(moving):
        raise DataError(f"split {split!r} of {root} has no pair of two different frames to fit the field of view on")
    rows = np.sort(np.random.default_rng(seed).choice(moving, size=min(pairs, len(moving)), replace=False))
    images = image_cache(index, size_px, progress=progress)
    sources = images[index.image_a[rows]].astype(np.float32) / 127.5 - 1
    targets = images[index.image_b[rows]].astype(np.float32) / 127.5 - 1
    distance = geometry.orbit_state(np.asarray(index.frame_a[rows]).astype(np.int64))[1]
    fit = warp.fit_hfov(sources, targets, index.heading_deg[rows], index.range_m[rows], distance)
    return {**fit, "split": split, "size_px": int(size_px), "seed": int(seed)}
