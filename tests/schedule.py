"""The order the suite's files run in: the slowest first, by each file's seconds in a recorded run.

The workers take whole files (`--dist loadfile`) from one queue, each handed its next file once it has two tests or
fewer left. xdist's own order is by test count (conftest turns it off), which puts the files of few tests and many
seconds last (test_real_path's 1 test, test_parallel's 4), where one worker may run them while the other has nothing
left to take. Longest first, the files left at the end are short. On the suite's files of 2026-12-24 the gain is
small: 611 s against 621 s list-scheduled from the record (tools/suite_profile.py)."""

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
    """Writes a whole run's seconds per file to `path`, the slowest first, atomically."""
    ordered = dict(sorted(((name, round(s, 1)) for name, s in measured.items()), key=lambda item: -item[1]))
    write_text_atomic(path, json.dumps(ordered, indent=2) + "\n")
