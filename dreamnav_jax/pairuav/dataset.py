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
import json
import multiprocessing
import os
import posixpath
import re
import string
import zipfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Iterable, Mapping, NamedTuple

import numpy as np
from tqdm.auto import tqdm

from dreamnav_jax.errors import DataError
from dreamnav_jax.fileio import atomic_path, check_plain_name, load_npz, save_npz_atomic
from dreamnav_jax.pairuav import geometry

TOUR_SUFFIX = "_tour"
INDEX_VERSION = 1
_FRAME_NAME = re.compile(r"^image-(\d{1,2})\.[A-Za-z0-9]+$")
_PARALLEL_MIN_FILES = 50_000  # below this, worker start-up costs more than it saves


# ----------------------------------------------------------------------------------------------------
# Problems found while reading


class Problem(NamedTuple):
    kind: str  # one of PROBLEM_KINDS
    path: str  # the offending file, relative to the data root
    message: str


ERROR_KINDS = {
    "json_parse": "JSON that does not parse",
    "json_schema": "JSON without the PairUAV fields",
    "path_escape": "image path outside the data root",
    "label_range": "label outside [-180, 180] deg or [-132, 132] m",
    "label_mismatch": "label disagrees with the protocol's closed form",
    "image_missing": "image file missing",
    "image_unreadable": "image file unreadable",
    "image_truncated": "image file cut short (its format's end marker is missing)",
    "image_oversized": "image whose header claims more pixels than may be decoded (a decompression bomb)",
    "no_pairs": "split folder without pair files",
    "ambiguous_order": "two pair files of a group whose ids are the same number (5.json, 05.json)",
    "file_name": "pair file or folder whose name is not UTF-8",
}
WARNING_KINDS = {
    "incomplete_building": "building without all ordered pairs of its frames",
    "link_outside_root": "image reached through a symlink that leads outside the data root",
    "orphan_tour": "image folder (in S_tour/) without a pair folder (in S/), or the reverse",
    "mixed_labels": "split with labelled and unlabelled pairs",
    "hidden_folder": "folder whose name starts with a dot (the index skips it) holding pair files or images",
    "cross_building_pair": "pair whose two images lie in two building folders",
}


def summarize_problems(problems: list[Problem], limit: int = 5) -> str:
    lines = [f"  {p.path}: {p.message}" for p in problems[:limit]]
    if len(problems) > limit:
        lines.append(f"  … and {len(problems) - limit} more")
    return "\n".join(lines)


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


def natural_key(text: str) -> tuple:
    """Sort key that orders digit runs as numbers: group `2` before `10`, `01_02` before `01_10`."""
    parts = re.split(r"(\d+)", text)
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts))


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


def _list_groups(pair_dir: Path) -> list[tuple[str, list[str]]]:
    """The JSON file stems of each group folder under a pair folder, both in natural order."""
    groups, seen = [], set()
    # symlinked folders are followed (one rule for pair folders, tour folders and images), each real folder once
    for dirpath, dirnames, filenames in os.walk(pair_dir, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen:
            dirnames[:] = []
            continue
        seen.add(real)
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        rel = Path(dirpath).relative_to(pair_dir).as_posix()
        stems = [f[:-5] for f in filenames if f.endswith(".json") and not f.startswith(".")]
        if stems:
            groups.append(("" if rel == "." else rel, sorted(stems, key=natural_key)))
    return sorted(groups, key=lambda g: natural_key(g[0]))


def clean_relative_path(path: str) -> str | None:
    """The normalised POSIX form of a relative path, or None if it is absolute or leaves its folder."""
    path = path.replace("\\", "/")
    if path.startswith("/") or re.match(r"^[A-Za-z]:", path):
        return None
    norm = posixpath.normpath(path)
    if norm == ".." or norm.startswith("../") or norm == ".":
        return None
    return norm


def _is_utf8(name: str) -> bool:
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def shown_name(name: str) -> str:
    """A file name as it can be printed: bytes that are not UTF-8 as escapes (\\xff)."""
    return name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def _as_label(value) -> float | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float, str)):  # lenient: a label written as a numeric string
        try:
            return float(value)
        except (ValueError, OverflowError):  # OverflowError: an integer of hundreds of digits
            return None
    return None


def _parse_group(args) -> tuple[list, list[Problem]]:
    """Parses the pair files of one group. Returns rows (stem, image_a, image_b, heading, range) and problems."""
    root, split, group, stems = args
    rows, problems = [], []
    folder = Path(root) / split / group
    numbered: dict[tuple, str] = {}  # the submission's order is the ids' numeric order: two equal ids have none
    for stem in stems:
        rel = posixpath.join(split, group, stem + ".json")
        if not _is_utf8(rel):  # os.walk gives undecodable bytes as surrogates, which no index or report can hold
            problems.append(Problem("file_name", shown_name(rel), "is not a UTF-8 file name; rename it"))
            continue
        first = numbered.setdefault(natural_key(stem), stem)
        if first != stem:
            problems.append(Problem("ambiguous_order", rel, f"has the same id as {first}.json read as a number, so "
                                    "the pairs' order (a submission's line order) is undefined; rename one"))
            continue
        try:
            with open(folder / (stem + ".json"), "rb") as f:
                obj = json.loads(f.read())
        except (OSError, ValueError, RecursionError) as e:  # RecursionError: nesting deeper than the parser goes
            reason = "nesting too deep" if isinstance(e, RecursionError) else e
            problems.append(Problem("json_parse", rel, f"does not parse as JSON ({reason})"))
            continue
        if not isinstance(obj, dict):
            problems.append(Problem("json_schema", rel, f"holds a {type(obj).__name__}, not an object"))
            continue
        images, bad = [], False
        for key in ("image_a", "image_b"):
            value = obj.get(key)
            if not isinstance(value, str) or not value:
                problems.append(Problem("json_schema", rel, f"has no string field {key!r}"))
                bad = True
                continue
            if "\0" in value or len(value) > 4096:
                problems.append(Problem("json_schema", rel, f"{key} is not a usable path "
                                        f"({'a NUL character in it' if chr(0) in value else f'{len(value)} characters'})"))
                bad = True
                continue
            clean = clean_relative_path(value)
            if clean is None:
                problems.append(Problem("path_escape", rel, f"{key} {value!r} is outside {split}{TOUR_SUFFIX}/"))
                bad = True
            images.append(clean)
        has_h, has_r = "heading_num" in obj, "range_num" in obj
        if has_h != has_r:
            present, missing = ("heading_num", "range_num") if has_h else ("range_num", "heading_num")
            problems.append(Problem("json_schema", rel, f"has {present} but no {missing}"))
            continue
        heading, range_ = float("nan"), float("nan")
        if has_h:
            heading, range_ = _as_label(obj["heading_num"]), _as_label(obj["range_num"])
            if heading is None or range_ is None:
                problems.append(Problem("json_schema", rel, "heading_num and range_num must be numbers"))
                continue
            if not (abs(heading) <= geometry.MAX_ABS_HEADING_DEG and abs(range_) <= geometry.MAX_ABS_RANGE_M):
                problems.append(Problem(
                    "label_range", rel,
                    f"label (heading_num={heading:g}, range_num={range_:g}) outside [-180, 180] deg x [-132, 132] m"))
                continue
        if not bad:
            rows.append((stem, images[0], images[1], heading, range_))
    return rows, problems


def frame_of(image_path: str) -> int:
    """The 1-based frame of an image named `image-NN.*` (1..54), else 0."""
    m = _FRAME_NAME.match(posixpath.basename(image_path))
    frame = int(m.group(1)) if m else 0
    return frame if 1 <= frame <= geometry.NUM_FRAMES else 0


def scan_split(root: str | os.PathLike, split: str, *, progress: bool = True) -> tuple[PairIndex, list[Problem]]:
    """Parses every pair file of a split. Returns the index of the well-formed pairs and all problems found."""
    root = Path(root)
    _check_split_dirs(root, split)
    fingerprint = split_fingerprint(root / split)  # before listing: a change made during the scan shows next time
    groups = _list_groups(root / split)
    jobs = [(str(root), split, group, stems) for group, stems in groups]
    n_files = sum(len(s) for _, _, _, s in jobs)
    bar = tqdm(total=n_files, desc=f"indexing {split}", unit="pair", disable=not progress, leave=False)
    if n_files >= _PARALLEL_MIN_FILES and (os.cpu_count() or 1) > 1:
        # spawn, not fork: forking a process that has started JAX's threads can deadlock
        with ProcessPoolExecutor(mp_context=multiprocessing.get_context("spawn")) as pool:
            results = []
            for job, result in zip(jobs, pool.map(_parse_group, jobs, chunksize=4)):
                results.append(result)
                bar.update(len(job[3]))
    else:
        results = []
        for job in jobs:
            results.append(_parse_group(job))
            bar.update(len(job[3]))
    bar.close()

    problems = [p for _, probs in results for p in probs]
    if not jobs:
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
    cache_home = os.environ.get("XDG_CACHE_HOME", "")
    # the XDG spec: a value that is empty or not an absolute path is ignored
    cache_home = Path(cache_home) if os.path.isabs(cache_home) else Path.home() / ".cache"
    tag = hashlib.sha1(str(root).encode()).hexdigest()[:16]
    return cache_home / "dreamnav" / tag / f"index-{split}.npz"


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
    that `write_masked_test` leaves beside a synthetic masked test split.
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


# ----------------------------------------------------------------------------------------------------
# Splits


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


# ----------------------------------------------------------------------------------------------------
# Images


MAX_IMAGE_PIXELS = 100_000_000  # 10000 x 10000: far past any camera frame of the benchmark, far below a decoder's limit


def image_oversized(path: str | os.PathLike) -> str | None:
    """Why an image's header claims too many pixels to decode (a decompression bomb: a small file whose header says
    60000 x 60000), or None. Reads the header only."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            width, height = image.size
    except Image.DecompressionBombError as e:
        return f"its header claims more pixels than Pillow decodes ({e})"
    except (OSError, SyntaxError, ValueError):  # not an image Pillow knows: the decoder says what it can
        return None
    if width * height > MAX_IMAGE_PIXELS:
        return f"its header claims {width} x {height} pixels, more than the {MAX_IMAGE_PIXELS:,} allowed"
    return None


def image_truncation(path: str | os.PathLike) -> str | None:
    """Why an image file is cut short, or None. Decoders fill a cut JPEG's missing rows with grey and only warn, so
    the end of the file is checked: JPEG's end-of-image marker (FF D9), PNG's IEND chunk, WebP's RIFF length. A JPEG
    or PNG whose end lacks the marker (trailing bytes after it are allowed by some writers) is decoded in full by
    Pillow, which reports a cut file; other formats: None."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(12)
        f.seek(max(0, size - 64))
        tail = f.read().rstrip(b"\x00\r\n ")
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        declared = int.from_bytes(head[4:8], "little") + 8
        return None if size >= declared else f"the WebP header declares {declared} bytes, the file has {size}"
    if head[:3] == b"\xff\xd8\xff":
        if tail.endswith(b"\xff\xd9"):
            return None
        kind = "JPEG end-of-image marker"
    elif head[:8] == b"\x89PNG\r\n\x1a\n":
        if tail.endswith(b"IEND\xaeB`\x82"):
            return None
        kind = "PNG IEND chunk"
    else:
        return None
    from PIL import Image  # only for files without the marker: rare

    try:
        with Image.open(path) as image:
            image.load()
    except (OSError, SyntaxError, Image.DecompressionBombError) as e:
        return f"no {kind} at its end; {e}"
    return None


def load_image(path: str | os.PathLike) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3). Raises DataError naming the file if it cannot be decoded or is cut
    short (`image_truncation`)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DataError(f"image {path} is a folder, not an image file" if path.is_dir() else f"image {path} does not exist")
    oversized = image_oversized(path)
    if oversized:
        raise DataError(f"image {path} cannot be used: {oversized}")
    truncated = image_truncation(path)
    if truncated:
        raise DataError(f"image {path} is cut short ({truncated}): copy or download it again")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"image {path} cannot be decoded (corrupt or not an image)")
    return bgr[..., ::-1].copy()


def write_image(path: str | os.PathLike, rgb: np.ndarray, *, quality: int = 95) -> None:
    """Writes RGB uint8 (H, W, 3) in the format the suffix names (.jpeg, .jpg, .png, .webp)."""
    import cv2

    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"image for {path} must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    suffix = Path(path).suffix.lower()
    params = {".jpeg": [cv2.IMWRITE_JPEG_QUALITY, quality], ".jpg": [cv2.IMWRITE_JPEG_QUALITY, quality],
              ".webp": [cv2.IMWRITE_WEBP_QUALITY, quality]}.get(suffix, [])
    ok, buf = cv2.imencode(suffix, rgb[..., ::-1], params)
    if not ok:
        raise ValueError(f"cannot encode an image as {suffix!r} for {path}")
    Path(path).write_bytes(buf.tobytes())


# ----------------------------------------------------------------------------------------------------
# Writing the layout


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
