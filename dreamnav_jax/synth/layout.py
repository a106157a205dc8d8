"""Writing the PairUAV layout: a labelled building (its tour folder of orbit frames and its 2,916 pair files) and the
benchmark's name-masked test split with its answer key. What `synth` renders goes through here; the tests write
their small data sets with it too."""

from __future__ import annotations

import json
import os
import string
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from dreamnav_jax.fileio import atomic_path, check_plain_name, save_npz_atomic
from dreamnav_jax.pairuav import geometry
from dreamnav_jax.pairuav.dataset import TOUR_SUFFIX
from dreamnav_jax.pairuav.image_files import write_image


def _label_json(heading_deg: float, range_m: float) -> dict:
    as_num = lambda x: int(x) if float(x).is_integer() else float(x)  # noqa: E731  16, not 16.0
    return {"heading_num": as_num(heading_deg), "range_num": as_num(range_m)}


def building_complete(root: str | os.PathLike, split: str, building_id: str) -> bool:
    """True when `write_building` finished this building (its pair folder is written last)."""
    return (Path(root) / split / building_id).is_dir()


def write_building(root: str | os.PathLike, split: str, building_id: str, frames: Mapping[int, np.ndarray],
                   *, ext: str = ".jpeg", quality: int = 95) -> None:
    """Writes one building in the labelled (train) layout: its frames and all ordered pairs of them.

    `frames` maps 1-based frame numbers to RGB uint8 images. Labels come from `geometry.pair_label`.
    Each folder is written under a temporary name and renamed when complete, the pair folder last, so
    an interrupted run leaves no half-written building (and `building_complete` tells a finished one).
    """
    root = Path(root)
    check_plain_name(split, "split")
    check_plain_name(building_id, "building id")
    if building_complete(root, split, building_id):
        raise FileExistsError(f"{root / split / building_id} exists already")
    numbers = sorted(int(f) for f in frames)
    with atomic_path(root / (split + TOUR_SUFFIX) / building_id, is_dir=True) as tour:
        for f in numbers:
            write_image(tour / f"image-{f:02d}{ext}", frames[f], quality=quality)
    frame_a, frame_b = geometry.ordered_frame_pairs(numbers)
    heading, range_m = geometry.pair_label(frame_a, frame_b)
    with atomic_path(root / split / building_id, is_dir=True) as pairs:
        for a, b, h, r in zip(frame_a.tolist(), frame_b.tolist(), heading.tolist(), range_m.tolist()):
            record = {"image_a": f"{building_id}/image-{a:02d}{ext}", "image_b": f"{building_id}/image-{b:02d}{ext}",
                      **_label_json(h, r)}
            (pairs / f"{a:02d}_{b:02d}.json").write_text(json.dumps(record))


def _masked_ids(rng: np.random.Generator, n: int, length: int = 12) -> list[str]:
    alphabet = np.array(list(string.ascii_letters + string.digits))
    ids: set[str] = set()
    out = []
    while len(out) < n:
        name = "".join(rng.choice(alphabet, size=length))
        if name not in ids:
            ids.add(name)
            out.append(name)
    return out


def write_masked_test(root: str | os.PathLike, buildings: Iterable[tuple[str, Mapping[int, np.ndarray]]],
                      *, seed: int, split: str = "test", ext: str = ".webp", quality: int = 90) -> Path:
    """Writes the name-masked test layout, and the answers in `<root>/<split>_key.npz`.

    Images go to `<split>_tour/<12-char id><ext>`, one group per building numbered from 1, and each
    pair to `<split>/<group>/<id>.json` without labels; pair ids are unique over the split and their
    order inside a group is shuffled, so file order reveals nothing. The key file holds, in the sorted
    pair-file order: heading_deg, range_m, frame_a, frame_b and the building of every pair.
    Both folders are written under temporary names and renamed when complete.
    """
    root = Path(root)
    for existing in (root / split, root / (split + TOUR_SUFFIX)):
        if existing.exists():
            raise FileExistsError(f"{existing} exists already; remove it to write a new masked test split")
    rng = np.random.default_rng(seed)
    key: dict[str, list] = {k: [] for k in ("heading_deg", "range_m", "frame_a", "frame_b", "building")}
    next_id = 1
    # the pair folder is renamed into place last: its presence means the split is complete
    with atomic_path(root / split, is_dir=True) as pairs, atomic_path(root / (split + TOUR_SUFFIX), is_dir=True) as tour:
        for group, (building_id, frames) in enumerate(buildings, start=1):
            numbers = sorted(int(f) for f in frames)
            names = dict(zip(numbers, _masked_ids(rng, len(numbers))))
            for f in numbers:
                write_image(tour / f"{names[f]}{ext}", frames[f], quality=quality)
            frame_a, frame_b = geometry.ordered_frame_pairs(numbers)
            heading, range_m = geometry.pair_label(frame_a, frame_b)
            order = rng.permutation(len(frame_a))  # pair j of the group gets id next_id + j
            (pairs / str(group)).mkdir()
            for j, p in enumerate(order.tolist()):
                a, b = int(frame_a[p]), int(frame_b[p])
                record = {"image_a": f"{names[a]}{ext}", "image_b": f"{names[b]}{ext}",
                          "group_id": group, "json_id": next_id + j}
                (pairs / str(group) / f"{next_id + j}.json").write_text(json.dumps(record))
                key["heading_deg"].append(heading[p])
                key["range_m"].append(range_m[p])
                key["frame_a"].append(a)
                key["frame_b"].append(b)
                key["building"].append(building_id)
            next_id += len(order)
        save_npz_atomic(root / f"{split}_key.npz", heading_deg=np.array(key["heading_deg"], np.float32),
                        range_m=np.array(key["range_m"], np.float32), frame_a=np.array(key["frame_a"], np.int8),
                        frame_b=np.array(key["frame_b"], np.int8), building=np.array(key["building"], dtype=str))
    return root / f"{split}_key.npz"
