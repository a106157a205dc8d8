"""The PairUAV on-disk format: reading it (labelled and unlabelled), writing it, and a cached pair index.

Layout, as the benchmark ships it (a split `S` is a pair folder `S/` beside an image folder `S_tour/`):

    <root>/train_tour/<building>/image-01.jpeg … image-54.jpeg
    <root>/train/<building>/<AA>_<BB>.json        {"image_a", "image_b", "heading_num", "range_num"}
    <root>/test_tour/<12-char id>.webp
    <root>/test/<group>/<id>.json                  {"image_a", "image_b"}   (no labels)

Image paths inside a pair file are relative to the split's tour folder. Two million JSON files are
parsed once into a `PairIndex` of flat arrays, cached in `<root>/.dreamnav/` (or in the user cache
when the data root is read-only) and rebuilt when a folder of the split changes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import zipfile
from pathlib import Path
from typing import Iterable

import numpy as np

from dreamnav_jax.errors import DataError
from dreamnav_jax.fileio import check_plain_name, load_npz, save_npz_atomic, user_cache_dir
from dreamnav_jax.pairuav.scan import (
    ERROR_KINDS,
    Problem,
    clean_relative_path,
    frame_of,
    parse_pair_files,
    summarize_problems,
)

TOUR_SUFFIX = "_tour"
INDEX_VERSION = 1


# ----------------------------------------------------------------------------------------------------
# The index


@dataclasses.dataclass(frozen=True, eq=False)
class PairIndex:
    """Every pair of one split as flat arrays, in the sorted pair-file order (group, then file id).

    N pairs, B buildings (pair folders), I images:
      buildings   (B,) str    pair folder of each building, relative to `<root>/<split>` ('' for top level)
      images      (I,) str    image paths relative to `<root>/<split>_tour`
      building    (N,) int32  index into `buildings`
      pair_name   (N,) bytes  pair file stem (`01_02`, or a test id)
      image_a/b   (N,) int32  index into `images`
      frame_a/b   (N,) int8   1..54 when the image is named `image-NN.*`, else 0
      heading_deg (N,) float32, range_m (N,) float32: the labels, NaN when unlabelled
    """

    root: Path
    split: str
    buildings: np.ndarray
    images: np.ndarray
    building: np.ndarray
    pair_name: np.ndarray
    image_a: np.ndarray
    image_b: np.ndarray
    frame_a: np.ndarray
    frame_b: np.ndarray
    heading_deg: np.ndarray
    range_m: np.ndarray
    fingerprint: str

    _PAIR_FIELDS = ("building", "pair_name", "image_a", "image_b", "frame_a", "frame_b", "heading_deg", "range_m")

    def __len__(self) -> int:
        return len(self.building)

    @property
    def pair_dir(self) -> Path:
        return self.root / self.split

    @property
    def tour_dir(self) -> Path:
        return self.root / (self.split + TOUR_SUFFIX)

    @property
    def labelled(self) -> bool:
        return len(self) > 0 and bool(np.all(np.isfinite(self.heading_deg)))

    @property
    def images_digest(self) -> str:
        """A hash of the image list: caches keyed by image row (features, resized images) check it."""
        return hashlib.sha1("\n".join(self.images.tolist()).encode()).hexdigest()

    def image_files_digest(self) -> str:
        """A hash of the image list with each file's size and modification time (a stat per image): an image
        edited in place changes it, so caches of image contents key on it."""
        h = hashlib.sha1()
        for i, name in enumerate(self.images.tolist()):
            try:
                st = os.stat(self.image_path(i))
                h.update(f"{name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
            except OSError:
                h.update(f"{name}\0missing\n".encode())
        return h.hexdigest()

    @property
    def keys(self) -> np.ndarray:
        """(N,) bytes `<building>/<pair_name>`: a pair's identity, used to align predictions."""
        groups = np.char.encode(self.buildings.astype(str), "utf-8")
        return np.char.add(np.char.add(groups[self.building], b"/"), self.pair_name)

    def json_path(self, i: int) -> Path:
        name = self.pair_name[i].decode("utf-8") + ".json"
        return self.pair_dir / self.buildings[self.building[i]] / name

    def image_path(self, image: int) -> Path:
        return self.tour_dir / self.images[image]

    def select(self, which) -> "PairIndex":
        """A sub-index of the pairs picked by a boolean mask or integer indices (tables kept whole)."""
        picked = {f: getattr(self, f)[which] for f in self._PAIR_FIELDS}
        return dataclasses.replace(self, **picked)

    def select_buildings(self, names: Iterable[str]) -> "PairIndex":
        wanted = set(names)
        unknown = wanted - set(self.buildings.tolist())
        if unknown:
            raise DataError(f"{self.pair_dir}: no building(s) {sorted(unknown)[:5]}")
        keep = np.isin(self.buildings, sorted(wanted))
        return self.select(keep[self.building])

    def building_names(self) -> list[str]:
        """Names of the buildings that have pairs in this (sub-)index, in index order."""
        return self.buildings[np.unique(self.building)].tolist()

    def save(self, path: str | os.PathLike) -> None:
        arrays = {f: getattr(self, f) for f in self._PAIR_FIELDS}
        save_npz_atomic(path, version=np.int64(INDEX_VERSION), split=np.str_(self.split),
                        fingerprint=np.str_(self.fingerprint), buildings=self.buildings, images=self.images, **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike, root: str | os.PathLike) -> "PairIndex":
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != INDEX_VERSION:
                raise ValueError(f"index version {int(z['version'])}, expected {INDEX_VERSION}")
            fields = {f: z[f] for f in ("buildings", "images", *cls._PAIR_FIELDS)}
            split, fingerprint = str(z["split"]), str(z["fingerprint"])
        kinds = {"buildings": "U", "images": "U", "building": "iu", "pair_name": "S", "image_a": "iu", "image_b": "iu",
                 "frame_a": "iu", "frame_b": "iu", "heading_deg": "f", "range_m": "f"}
        wrong = [f"{name} ({value.dtype}, {value.ndim}-D)" for name, value in fields.items()
                 if value.dtype.kind not in kinds[name] or value.ndim != 1]
        if wrong:  # a cache of other types (edited, or another tool's) would fail far from here
            raise ValueError(f"fields of the wrong type or shape: {', '.join(wrong)}")
        n = len(fields["building"])
        if any(len(fields[f]) != n for f in cls._PAIR_FIELDS) or (n and (
                fields["building"].max() >= len(fields["buildings"]) or fields["building"].min() < 0
                or max(fields["image_a"].max(), fields["image_b"].max()) >= len(fields["images"])
                or min(fields["image_a"].min(), fields["image_b"].min()) < 0)):
            raise ValueError("pair fields of unequal lengths, or rows that point past its building or image lists")
        # the cache is a file like any other: its paths must pass the escape rule the pair files passed
        escaping = [p for p in fields["images"].tolist() if clean_relative_path(p) != p]
        escaping += [b for b in fields["buildings"].tolist() if b and clean_relative_path(b) != b]
        if escaping:
            raise ValueError(f"the cached index {path} holds paths outside the split, e.g. {escaping[0]!r}")
        return cls(root=Path(root), split=split, fingerprint=fingerprint, **fields)


def find_splits(root: str | os.PathLike) -> list[str]:
    """Split names `S` with both `<root>/S/` and `<root>/S_tour/` folders, sorted."""
    root = Path(root)
    return sorted(
        p.name for p in root.iterdir()
        if p.is_dir() and not p.name.startswith(".") and (root / (p.name + TOUR_SUFFIX)).is_dir()
    )


def _check_split_dirs(root: Path, split: str) -> None:
    check_plain_name(split, "split")
    if not root.exists():
        raise DataError(f"data root {root} does not exist")
    if not root.is_dir():
        raise DataError(f"data root {root} is not a folder")
    for folder in (root / split, root / (split + TOUR_SUFFIX)):
        if not folder.is_dir():
            found = find_splits(root)
            hint = f"splits found there: {', '.join(found)}" if found else (
                "no split found there (a split S is a folder S/ of pair JSON files beside a folder S_tour/ of images)")
            raise DataError(f"{root}: no folder {folder.name}/ for split {split!r}; {hint}")


def split_fingerprint(pair_dir: Path) -> str:
    """A hash of the folders under a pair folder and their mtimes: it changes when a pair file is
    added, removed or renamed (editors and our writer replace files by rename), without a stat per file.

    A folder whose link count is 2 has no sub-folders (POSIX file systems count `.` and each child's
    `..`), so only folders that may have sub-folders are listed: the 2,916 files of a building are never read.
    """
    entries, stack, seen = [], [pair_dir], set()
    while stack:
        folder = stack.pop()
        real = os.path.realpath(folder)
        if real in seen:  # a symlink loop, or two links to one folder
            continue
        seen.add(real)
        st = os.stat(folder)
        rel = folder.relative_to(pair_dir).as_posix()
        entries.append(f"{rel}\0{st.st_mtime_ns}")
        if st.st_nlink != 2 or folder.is_symlink():  # sub-folders possible (or a file system that does not count links)
            with os.scandir(folder) as it:
                stack.extend(Path(e.path) for e in it if e.is_dir() and not e.name.startswith("."))
    digest = hashlib.sha1(f"pairuav-index-v{INDEX_VERSION}".encode())
    digest.update("\n".join(sorted(entries)).encode())
    return digest.hexdigest()


def scan_split(root: str | os.PathLike, split: str, *, progress: bool = True) -> tuple[PairIndex, list[Problem]]:
    """Parses every pair file of a split. Returns the index of the well-formed pairs and all problems found."""
    root = Path(root)
    _check_split_dirs(root, split)
    fingerprint = split_fingerprint(root / split)  # before listing: a change made during the scan shows next time
    groups, results = parse_pair_files(root, split, split + TOUR_SUFFIX, progress=progress)

    problems = [p for _, probs in results for p in probs]
    if not groups:
        problems.append(Problem("no_pairs", f"{split}/", "holds no pair .json files"))
    image_ids: dict[str, int] = {}
    cols: dict[str, list] = {k: [] for k in ("building", "stem", "a", "b", "h", "r")}
    for b, (rows, _) in enumerate(results):
        for stem, a, bimg, h, r in rows:
            cols["building"].append(b)
            cols["stem"].append(stem.encode("utf-8"))
            cols["a"].append(image_ids.setdefault(a, len(image_ids)))
            cols["b"].append(image_ids.setdefault(bimg, len(image_ids)))
            cols["h"].append(h)
            cols["r"].append(r)
    images = np.array(list(image_ids), dtype=str) if image_ids else np.zeros((0,), dtype="<U1")
    frames = np.array([frame_of(p) for p in images.tolist()], dtype=np.int8)
    image_a = np.array(cols["a"], dtype=np.int32)
    image_b = np.array(cols["b"], dtype=np.int32)
    index = PairIndex(
        root=root, split=split,
        buildings=np.array([g for g, _ in groups], dtype=str) if groups else np.zeros((0,), dtype="<U1"),
        images=images,
        building=np.array(cols["building"], dtype=np.int32),
        pair_name=np.array(cols["stem"], dtype=bytes) if cols["stem"] else np.zeros((0,), dtype="S1"),
        image_a=image_a, image_b=image_b,
        frame_a=frames[image_a] if len(frames) else np.zeros((0,), np.int8),
        frame_b=frames[image_b] if len(frames) else np.zeros((0,), np.int8),
        heading_deg=np.array(cols["h"], dtype=np.float32),
        range_m=np.array(cols["r"], dtype=np.float32),
        fingerprint=fingerprint,
    )
    labelled = np.isfinite(index.heading_deg)
    if labelled.any() and not labelled.all():
        problems.append(Problem("mixed_labels", f"{split}/",
                                f"{int(labelled.sum())} labelled and {int((~labelled).sum())} unlabelled pairs"))
    return index, problems


def index_cache_path(root: str | os.PathLike, split: str) -> Path:
    """`<root>/.dreamnav/index-<split>.npz`, or a per-root file in the user cache when the root is read-only."""
    root = Path(root).resolve()
    local = root / ".dreamnav"
    if os.access(root, os.W_OK) and (not local.exists() or os.access(local, os.W_OK)):
        return local / f"index-{split}.npz"
    tag = hashlib.sha1(str(root).encode()).hexdigest()[:16]
    return user_cache_dir() / tag / f"index-{split}.npz"


def load_index(root: str | os.PathLike, split: str, *, rebuild: bool = False, progress: bool = True) -> PairIndex:
    """The pair index of a split, from the cache when the split has not changed since it was built.

    Raises DataError, naming the files, if any pair file is malformed; `dreamnav check-data` lists them all.
    """
    root = Path(root)
    _check_split_dirs(root, split)
    cache = index_cache_path(root, split)
    if not rebuild and cache.exists():
        fingerprint = split_fingerprint(root / split)
        try:
            index = PairIndex.load(cache, root)
            if index.fingerprint == fingerprint and index.split == split:
                return index
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            print(f"the index cache {cache} cannot be used ({type(e).__name__}: {e}); building it again")
    index, problems = scan_split(root, split, progress=progress)
    errors = [p for p in problems if p.kind in ERROR_KINDS]
    if errors:
        raise DataError(
            f"{len(errors)} problem(s) in {root / split}:\n{summarize_problems(errors)}\n"
            f"run `dreamnav check-data {root}` for the full report")
    index.save(cache)
    return index


def load_labels(index: PairIndex) -> tuple[np.ndarray, np.ndarray]:
    """`(labels (N, 2) of (heading_deg, range_m), source frames (N,))` of an index.

    From the pair files when the split is labelled, else from `<root>/<split>_key.npz`, the answer key
    that `synth.layout.write_masked_test` leaves beside a synthetic masked test split.
    """
    if index.labelled:
        return np.stack([index.heading_deg, index.range_m], axis=1), index.frame_a
    key_path = index.root / f"{index.split}_key.npz"
    if not key_path.is_file():
        raise DataError(f"split {index.split!r} of {index.root} has no labels and no answer key {key_path.name}")
    key = load_npz(key_path, what="answer key", required=("heading_deg", "range_m", "frame_a"), error=DataError)
    if len(key["heading_deg"]) != len(index):
        raise DataError(f"{key_path} has {len(key['heading_deg'])} rows, the split has {len(index)} pairs")
    return np.stack([key["heading_deg"], key["range_m"]], axis=1), key["frame_a"]
