"""`dreamnav check-data`: everything that is wrong with a PairUAV data root, in one report."""

from __future__ import annotations

import dataclasses
import os
from collections import Counter
from pathlib import Path

import numpy as np

from dreamnav_jax.errors import DataError
from dreamnav_jax.fileio import map_threads
from dreamnav_jax.pairuav import geometry
from dreamnav_jax.pairuav.dataset import TOUR_SUFFIX, PairIndex, find_splits, index_cache_path, scan_split
from dreamnav_jax.pairuav.image_files import image_oversized, image_truncation
from dreamnav_jax.pairuav.scan import ERROR_KINDS, WARNING_KINDS, Problem


@dataclasses.dataclass
class SplitReport:
    split: str
    buildings: int
    images: int
    pairs: int
    labelled_pairs: int
    image_sizes: Counter  # (width, height) -> count of decoded images
    problems: list[Problem]
    # a synthetic split's world as its buildings' scene.json record it: [(scene_options, capture) JSON text, count]
    worlds: list = dataclasses.field(default_factory=list)

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.kind in ERROR_KINDS]


def _read_image_size(path: Path) -> tuple[str, tuple[int, int] | None]:
    """('ok', (w, h)), ('image_missing', None) or ('image_unreadable', None)."""
    import cv2

    if not path.is_file():
        return "image_missing", None
    if image_oversized(path):
        return "image_oversized", None
    if image_truncation(path):
        return "image_truncated", None
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        return "image_unreadable", None
    return "ok", (image.shape[1], image.shape[0])


def _check_images(index: PairIndex, progress: bool) -> tuple[list[Problem], Counter]:
    """Decodes every image the pairs reference (OpenCV releases the GIL, so threads run in parallel)."""
    used = np.unique(np.concatenate([index.image_a, index.image_b]))
    paths = [index.image_path(int(i)) for i in used]
    problems, sizes = [], Counter()
    results = map_threads(_read_image_size, paths, desc=f"images {index.split}", progress=progress)
    for path, (status, size) in zip(paths, results):
        rel = path.relative_to(index.root).as_posix()
        if status == "ok":
            sizes[size] += 1
        elif status == "image_missing":
            problems.append(Problem(status, rel, "is referenced by a pair file but is a folder, not an image file"
                                    if path.is_dir() else "is referenced by a pair file but does not exist"))
        elif status == "image_oversized":
            problems.append(Problem(status, rel, image_oversized(path)))
        elif status == "image_truncated":
            problems.append(Problem(status, rel, f"is cut short ({image_truncation(path)}): copy or download it again"))
        else:
            problems.append(Problem(status, rel, "cannot be decoded (corrupt or not an image)"))
    return problems, sizes


def _check_labels(index: PairIndex) -> list[Problem]:
    """Labels of pairs whose frames are known (`image-NN` names in one folder) against the closed form."""
    same_folder = np.array([os.path.dirname(p) for p in index.images.tolist()], dtype=str)
    known = ((index.frame_a > 0) & (index.frame_b > 0) & np.isfinite(index.heading_deg)
             & (same_folder[index.image_a] == same_folder[index.image_b]))
    rows = np.flatnonzero(known)
    heading, range_m = geometry.pair_label(index.frame_a[rows].astype(np.int64), index.frame_b[rows].astype(np.int64))
    wrong = (np.abs(geometry.wrap180(index.heading_deg[rows] - heading)) > 1e-3) | (np.abs(index.range_m[rows] - range_m) > 1e-3)
    problems = []
    for i, h, r in zip(rows[wrong].tolist(), heading[wrong].tolist(), range_m[wrong].tolist()):
        rel = index.json_path(i).relative_to(index.root).as_posix()
        problems.append(Problem("label_mismatch", rel,
                                f"frames {index.frame_a[i]}->{index.frame_b[i]} give ({h:g} deg, {r:g} m), "
                                f"the file says ({index.heading_deg[i]:g} deg, {index.range_m[i]:g} m)"))
    return problems


def _check_completeness(index: PairIndex) -> list[Problem]:
    """A building should hold every ordered pair of its images (54 x 54 = 2,916 for a full orbit)."""
    n_buildings, n_images_total = len(index.buildings), max(len(index.images), 1)
    pairs_per_building = np.bincount(index.building, minlength=n_buildings)
    building_image = np.unique(np.concatenate([index.building.astype(np.int64) * n_images_total + index.image_a,
                                               index.building.astype(np.int64) * n_images_total + index.image_b]))
    images_per_building = np.bincount(building_image // n_images_total, minlength=n_buildings)
    problems = []
    for b in np.flatnonzero((pairs_per_building > 0) & (pairs_per_building != images_per_building ** 2)).tolist():
        n_images = int(images_per_building[b])
        problems.append(Problem("incomplete_building", f"{index.split}/{index.buildings[b]}",
                                f"{pairs_per_building[b]} pairs over {n_images} images, expected {n_images ** 2}"))
    return problems


def _check_folders(index: PairIndex) -> list[Problem]:
    """Top-level folders of S/ and S_tour/ that have no partner (an interrupted copy or synth; in the labelled layout,
    where both are named by building), and images that a symlink takes outside the data root."""
    pair_dir, tour_dir = index.root / index.split, index.root / (index.split + TOUR_SUFFIX)
    listing = lambda d: {p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")}  # noqa: E731
    pairs, tours = listing(pair_dir), listing(tour_dir)
    if not tours:  # a masked test split: images flat in S_tour/, pairs in group folders that name no building
        pairs = set()
    problems = [Problem("orphan_tour", f"{tour_dir.name}/{name}", f"has images but no pair folder {pair_dir.name}/{name}")
                for name in sorted(tours - pairs)]
    problems += [Problem("orphan_tour", f"{pair_dir.name}/{name}", f"has pair files but no image folder "
                         f"{tour_dir.name}/{name}") for name in sorted(pairs - tours)]
    for folder in (pair_dir, tour_dir):  # skipped by the index, so data put there would be lost without a word
        for hidden in sorted(p for p in folder.iterdir() if p.is_dir() and p.name.startswith(".")):
            if any(f.is_file() for f in hidden.rglob("*")):
                problems.append(Problem("hidden_folder", f"{folder.name}/{hidden.name}", "starts with a dot, so the "
                                        "index skips it and what it holds; rename it if it holds data"))
    # the labelled layout names each image by its building folder: a pair's two views are of one building
    folders = np.array([name.split("/", 1)[0] if "/" in name else "" for name in index.images.tolist()], dtype=str)
    if len(folders):
        crossing = np.flatnonzero((folders[index.image_a] != folders[index.image_b])
                                  & (folders[index.image_a] != "") & (folders[index.image_b] != ""))
        for i in crossing[:20].tolist():
            problems.append(Problem("cross_building_pair", index.json_path(i).relative_to(index.root).as_posix(),
                                    f"pairs {index.images[index.image_a[i]]} with {index.images[index.image_b[i]]}, "
                                    "an image of another building folder"))
        if len(crossing) > 20:
            problems.append(Problem("cross_building_pair", f"{index.split}/", f"... and {len(crossing) - 20} more"))
    root = index.root.resolve()
    for i in range(len(index.images)):
        path = index.image_path(i)
        resolved = path.resolve()  # under the root unless a symlink on the way leads out
        if root not in resolved.parents:
            problems.append(Problem("link_outside_root", path.relative_to(index.root).as_posix(),
                                    f"is reached through a symlink, to {resolved}, outside the data root"))
    return problems


def synthetic_worlds(root: Path, split: str) -> list[tuple[str, int]]:
    """The distinct worlds (scene options and capture, as JSON text) of a synthetic split's scene files, with the number
    of buildings of each, most common first; [] for a real split (no scene files). A masked test split's are its
    labelled sibling's."""
    import json

    tour = Path(root) / f"{split}{TOUR_SUFFIX}"
    if not (tour.is_dir() and any(tour.glob("*/scene.json"))):
        tour = Path(root) / f"{split}_labelled{TOUR_SUFFIX}"
    worlds: Counter = Counter()
    for path in sorted(tour.glob("*/scene.json")) if tour.is_dir() else []:
        try:
            record = json.loads(path.read_text())
            worlds[json.dumps({"scene_options": record.get("scene_options", "default"),
                               "capture": record.get("capture", "default")}, sort_keys=True)] += 1
        except (OSError, ValueError, AttributeError):
            worlds["unreadable scene.json"] += 1
    return worlds.most_common()


def check_split(root: str | os.PathLike, split: str, *, images: bool = True, progress: bool = True) -> SplitReport:
    index, problems = scan_split(root, split, progress=progress)
    if not any(p.kind in ERROR_KINDS for p in problems):
        index.save(index_cache_path(root, split))  # the parse is the expensive part: let load_index reuse it
    sizes: Counter = Counter()
    if images:
        image_problems, sizes = _check_images(index, progress)
        problems += image_problems
    problems += _check_labels(index) + _check_completeness(index) + _check_folders(index)
    used_images = len(np.unique(np.concatenate([index.image_a, index.image_b]))) if len(index) else 0
    return SplitReport(split=split, buildings=len(np.unique(index.building)), images=used_images, pairs=len(index),
                       labelled_pairs=int(np.isfinite(index.heading_deg).sum()), image_sizes=sizes, problems=problems,
                       worlds=synthetic_worlds(Path(root), split))


def check_data(root: str | os.PathLike, splits: list[str] | None = None, *, images: bool = True,
               progress: bool = True) -> list[SplitReport]:
    """Checks every split of a data root (or the named ones). Raises DataError if there is nothing to check."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"data root {root} {'is not a folder' if root.exists() else 'does not exist'}")
    splits = splits or find_splits(root)
    if not splits:
        raise DataError(f"{root}: no PairUAV split found (a split S is a folder S/ of pair JSON files "
                        f"beside a folder S_tour/ of images, e.g. train/ and train_tour/)")
    return [check_split(root, s, images=images, progress=progress) for s in splits]


def format_report(reports: list[SplitReport], examples: int = 3) -> str:
    lines = [f"{'split':<12}{'buildings':>10}{'images':>10}{'pairs':>12}{'labelled':>12}  image sizes"]
    for r in reports:
        sizes = ", ".join(f"{w}x{h} ({n})" for (w, h), n in r.image_sizes.most_common(3)) or "-"
        lines.append(f"{r.split:<12}{r.buildings:>10}{r.images:>10}{r.pairs:>12}{r.labelled_pairs:>12}  {sizes}")
    for r in reports:  # a synthetic world's options: what the pipeline is never told, said once per split
        for world, count in r.worlds:
            lines.append(f"synthetic world of {r.split} ({count} building{'s' if count != 1 else ''}): {world}")
    problems = [p for r in reports for p in r.problems]
    if not problems:
        lines.append("\nno problems found")
        return "\n".join(lines)
    lines.append(f"\n{'problem':<20}{'count':>8}  what, and first examples")
    counts = Counter(p.kind for p in problems)
    for kind in [*ERROR_KINDS, *WARNING_KINDS]:
        if counts[kind]:
            level = "error" if kind in ERROR_KINDS else "warning"
            lines.append(f"{kind:<20}{counts[kind]:>8}  {level}: {ERROR_KINDS.get(kind) or WARNING_KINDS[kind]}")
            for p in [p for p in problems if p.kind == kind][:examples]:
                lines.append(f"{'':<30}{p.path}: {p.message}")
    return "\n".join(lines)
