"""The order the suite's files run in: the slowest first, by each file's seconds in a recorded run.

The workers take whole files (`--dist loadfile`) from one queue. xdist's own order is by test count
(`--no-loadscope-reorder` in the Makefile turns it off), which left single-test files of four minutes and more for
last: one worker ran them while the other had nothing left to take. Longest first, the last files out are short."""

from __future__ import annotations

import json
from pathlib import Path

from dreamnav_jax.fileio import write_text_atomic

# test file name -> seconds (setup, call and teardown of its tests: module fixtures included)
SECONDS_FILE = Path(__file__).with_name("file_seconds.json")


def read_seconds(path: Path = SECONDS_FILE) -> dict[str, float]:
    return {name: float(s) for name, s in json.loads(path.read_text()).items()} if path.exists() else {}


def slowest_files_first(items: list, seconds: dict[str, float]) -> None:
    """Sorts pytest's `items` in place by their file's seconds, the slowest first. A file not in `seconds` counts
    0 s, so new files keep their collection order after the recorded ones; a file's tests keep theirs (the sort is
    stable and its key is per file, so a module fixture is still built once)."""
    items.sort(key=lambda item: -seconds.get(item.path.name, 0.0))


def record(measured: dict[str, float], path: Path = SECONDS_FILE) -> None:
    """Merges a run's seconds per file into `path`: the files it ran replace their entries, the others stay."""
    seconds = read_seconds(path) | {name: round(s, 1) for name, s in measured.items()}
    ordered = dict(sorted(seconds.items(), key=lambda item: -item[1]))
    write_text_atomic(path, json.dumps(ordered, indent=2) + "\n")
