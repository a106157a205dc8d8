"""Reading the pair files of a split: each one parsed and checked (its JSON, its fields, its image paths, its label),
what can go wrong named as a `Problem` (errors stop the index; warnings are check-data's), and the frame an image
name gives. `dataset.scan_split` builds the index from what this returns."""

from __future__ import annotations

import json
import multiprocessing
import os
import posixpath
import re
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import NamedTuple

from tqdm.auto import tqdm

from dreamnav_jax.pairuav import geometry

_FRAME_NAME = re.compile(r"^image-(\d{1,2})\.[A-Za-z0-9]+$")


_PARALLEL_MIN_FILES = 50_000  # below this, worker start-up costs more than it saves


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


def natural_key(text: str) -> tuple:
    """Sort key that orders digit runs as numbers: group `2` before `10`, `01_02` before `01_10`."""
    parts = re.split(r"(\d+)", text)
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts))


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
    root, split, tour_name, group, stems = args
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
                problems.append(Problem("path_escape", rel, f"{key} {value!r} is outside {tour_name}/"))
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


def parse_pair_files(root: Path, split: str, tour_name: str, *, progress: bool = True):
    """Every pair file of a split's pair folder, parsed (in worker processes for a split the size of the real one):
    (groups [(group folder, [file stems])] in natural order, per group (rows [(stem, image_a, image_b, heading,
    range)], problems))."""
    groups = _list_groups(root / split)
    jobs = [(str(root), split, tour_name, group, stems) for group, stems in groups]
    n_files = sum(len(job[-1]) for job in jobs)
    bar = tqdm(total=n_files, desc=f"indexing {split}", unit="pair", disable=not progress, leave=False)
    results = []
    if n_files >= _PARALLEL_MIN_FILES and (os.cpu_count() or 1) > 1:
        # spawn, not fork: forking a process that has started JAX's threads can deadlock
        with ProcessPoolExecutor(mp_context=multiprocessing.get_context("spawn")) as pool:
            for job, result in zip(jobs, pool.map(_parse_group, jobs, chunksize=4)):
                results.append(result)
                bar.update(len(job[-1]))
    else:
        for job in jobs:
            results.append(_parse_group(job))
            bar.update(len(job[-1]))
    bar.close()
    return groups, results
