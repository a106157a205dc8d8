"""Subsets of a pair index: whole buildings held out for validation, and seeded samples of moving pairs."""

from __future__ import annotations

import numpy as np

from dreamnav_jax.errors import DataError
from dreamnav_jax.pairuav.dataset import PairIndex


def sample_moving_pairs(index: PairIndex, pairs: int, seed: int) -> np.ndarray:
    """`pairs` seeded rows of an index, sorted, never a self-pair (an image with itself: its MSE is 0, its PSNR
    unbounded and its action (0°, 0 m) free, so one of them moves a sample's mean by dB or points)."""
    moving = np.flatnonzero(np.asarray(index.image_a) != np.asarray(index.image_b))
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(moving, size=min(pairs, len(moving)), replace=False))


def split_by_building(index: PairIndex, *, val_buildings: int = 70, seed: int | None = None) -> tuple[PairIndex, PairIndex]:
    """(train, validation) indices over disjoint whole buildings.

    The default holds out the last `val_buildings` buildings in sorted order (the common practice on
    PairUAV: the last 70 of the 701); with a `seed`, a random set of that size instead.
    """
    names = index.building_names()
    if not 0 < val_buildings < len(names):
        raise DataError(f"val_buildings={val_buildings} must lie in 1..{len(names) - 1} ({len(names)} buildings in {index.split})")
    if seed is None:
        held_out = names[-val_buildings:]
    else:
        held_out = np.random.default_rng(seed).choice(names, size=val_buildings, replace=False).tolist()
    is_val = np.isin(index.buildings, held_out)[index.building]
    return index.select(~is_val), index.select(is_val)
