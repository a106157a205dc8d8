"""Each test file's seconds in a recorded run of the whole suite (`DREAMNAV_FILE_SECONDS=record make test`), read by
tools/suite_profile.py beside the compile log.

The suite keeps xdist's own order of files (by test count). Slowest first, by this record, was tried at stop 49 and
measured no faster: 674 and 717 s, against 668 and 755 s for xdist's order, on one machine within two hours. The list
schedule predicted 611 against 621 s, less than the runs' spread."""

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
