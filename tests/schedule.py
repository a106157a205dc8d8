"""Each test file's seconds in a recorded run of the whole suite (`DREAMNAV_FILE_SECONDS=record make test`), read by
tools/suite_profile.py beside the compile log.

The suite keeps xdist's own order of files (by test count). Slowest first, by this record, was tried twice, not
shown faster. Stop 49: 674 and 717 s against 668 s for xdist's order, back to back. Stop 56: xdist's order
leaves the files of one to four long tests (test_real_path, test_distributed, test_parallel) for last, and a worker
with two tests or fewer left takes the next file, so one worker can hold two of them while the other has nothing:
simulated with that rule on f57bcbe's per-test seconds, the workers end at 831 and 658 s (slowest first: 744 and
746), and abcf808's `.ci/run` ran its last 170 s at 52 to 66 % of the two cores. Slowest first kept the cores 98 %
busy to the end. Two back-to-back pairs, in opposite orders: xdist's 885 then slowest first 926 s; xdist's 1,141 then
slowest first 971 s (means 1,013 against 949): not decided, so the order stays xdist's until another pair says."""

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
