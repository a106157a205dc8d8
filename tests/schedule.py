"""The order the suite's files run in: the slowest first, by each file's seconds in a recorded run of the whole
suite (`DREAMNAV_FILE_SECONDS=record make test` rewrites tests/file_seconds.json), also read by tools/suite_profile.py.

The two workers take whole files (`--dist loadfile`) from one queue, each handed its next file once it has two tests
or fewer left. xdist's own order is by test count (conftest turns it off), which puts the files of few tests and many
seconds last (test_real_path, test_distributed, test_parallel): a worker near its end takes two of them while the
other runs out, and one core idled for the suite's last 170 to 230 s. Slowest first keeps both busy to the end; three
back-to-back pairs of fresh-clone runs, 944 s against 1,009 on average (docs/timings.md, stop 57)."""

from __future__ import annotations

import json
from pathlib import Path

from dreamnav_jax.fileio import write_text_atomic

# test file name -> seconds (setup, call and teardown of its tests: module fixtures included)
SECONDS_FILE = Path(__file__).with_name("file_seconds.json")


def read_seconds(path: Path = SECONDS_FILE) -> dict[str, float]:
    return {name: float(s) for name, s in json.loads(path.read_text()).items()} if path.exists() else {}


def record(measured: dict[str, float], path: Path = SECONDS_FILE) -> None:
    """Writes a whole run's seconds per file to `path`, the slowest first, atomically."""
    ordered = dict(sorted(((name, round(s, 1)) for name, s in measured.items()), key=lambda item: -item[1]))
    write_text_atomic(path, json.dumps(ordered, indent=2) + "\n")


def slowest_files_first(items: list, seconds: dict[str, float]) -> None:
    """Sorts pytest's `items` in place by their file's recorded seconds, the slowest first. A file not in the record
    (a new one) goes first: it may be slow, and a short file early costs nothing. A file's tests keep their order
    and stay together (the sort is stable and its key is per file), so a module fixture is still built once."""
    items.sort(key=lambda item: -seconds.get(item.path.name, float("inf")))
