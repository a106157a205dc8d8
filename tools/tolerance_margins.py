"""How close each float comparison of the suite comes to its tolerance: a pytest plugin and its summary.

A test that compares two computation paths (jit against eager, batched against looped, JAX against NumPy) passes on
one machine and fails on another when its tolerance is tighter than the float32 error of the paths: XLA, LAPACK
and the BLAS pick kernels by the CPU, so the last bits move from machine to machine. This records, for every call of
`np.testing.assert_allclose` and `np.allclose`, the worst element's share of its tolerance,
|actual − desired| / (atol + rtol·|desired|): 1 is the edge, and a site near it here is the next machine's failure.
An `np.allclose` that answered False (share over 1) is left out of the summary: it is an `assert not np.allclose`
that holds, or a failure the run reports itself. `pytest.approx` and exact comparisons are not recorded: the run
under other numerics fails them where they are fragile.

    make test-numerics                                    # the suite under other numerics, then this summary
    PYTHONPATH=tools .venv/bin/python -m pytest -p tolerance_margins ...   # any run; set TOLERANCE_MARGINS_DIR
    .venv/bin/python tools/tolerance_margins.py DIR [--top 30]            # the summary of the records in DIR

Each pytest process appends to DIR/<pid>.jsonl (xdist workers load the plugin too): one line per comparison, with
its test, call site (file:line), rtol, atol and share.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from pathlib import Path

import numpy as np

_current_test = ["?"]


def _share(actual, desired, rtol, atol) -> float:
    """The worst element's |actual − desired| / (atol + rtol·|desired|); NaN where both are NaN counts 0, NaN against
    a number is a failure (inf) when nothing else is measurable."""
    try:
        a = np.asarray(actual, np.float64)
        d = np.asarray(desired, np.float64)
        a, d = np.broadcast_arrays(a, d)
    except (TypeError, ValueError):
        return float("nan")  # not numeric (objects, strings): nothing to measure
    if a.size == 0:
        return 0.0
    diff = np.abs(a - d)
    both_nan = np.isnan(a) & np.isnan(d)
    same_inf = np.isinf(a) & (a == d)
    diff = np.where(both_nan | same_inf, 0.0, diff)
    bound = atol + rtol * np.abs(np.where(np.isfinite(d), d, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(diff == 0, 0.0, diff / bound)
    return float(np.nanmax(share)) if not np.isnan(share).all() else float("inf")  # NaN: one side NaN, the other not


def _call_site() -> str:
    for frame in reversed(traceback.extract_stack()[:-2]):
        if "/tests/" in frame.filename:
            return f"{Path(frame.filename).name}:{frame.lineno}"
    return "?"


class _Recorder:
    def __init__(self, directory: Path):
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / f"{os.getpid()}.jsonl"

    def record(self, kind, actual, desired, rtol, atol):
        row = {"test": _current_test[0], "site": _call_site(), "kind": kind, "rtol": float(rtol),
               "atol": float(atol), "share": _share(actual, desired, rtol, atol)}
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")


def pytest_configure(config):
    directory = os.environ.get("TOLERANCE_MARGINS_DIR")
    if not directory:
        raise SystemExit("tolerance_margins: set TOLERANCE_MARGINS_DIR to the folder the records go to")
    recorder = _Recorder(Path(directory))
    original_allclose, original_np_allclose = np.testing.assert_allclose, np.allclose

    def assert_allclose(actual, desired, rtol=1e-7, atol=0, *args, **kwargs):
        recorder.record("assert_allclose", actual, desired, rtol, atol)
        return original_allclose(actual, desired, rtol, atol, *args, **kwargs)

    def allclose(a, b, rtol=1e-5, atol=1e-8, *args, **kwargs):
        recorder.record("np.allclose", a, b, rtol, atol)
        return original_np_allclose(a, b, rtol, atol, *args, **kwargs)

    np.testing.assert_allclose, np.allclose = assert_allclose, allclose


def pytest_runtest_setup(item):
    _current_test[0] = item.nodeid


def summarize(directory: Path, top: int) -> list[dict]:
    """The worst share per call site, worst first."""
    worst: dict[str, dict] = {}
    for path in sorted(directory.glob("*.jsonl")):
        for line in path.read_text().splitlines():
            row = json.loads(line)
            if row["share"] != row["share"]:  # NaN: not numeric
                continue
            if row["kind"] == "np.allclose" and row["share"] > 1:
                continue  # it answered False: `assert not np.allclose(...)`, or a failure the run reports itself
            best = worst.get(row["site"])
            if best is None or row["share"] > best["share"]:
                worst[row["site"]] = row
    rows = sorted(worst.values(), key=lambda r: -r["share"])
    return rows[:top] if top else rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", type=Path, help="the TOLERANCE_MARGINS_DIR of a run")
    parser.add_argument("--top", type=int, default=30, help="how many sites (0: all)")
    args = parser.parse_args(argv)
    if not args.directory.is_dir():
        print(f"tolerance_margins: {args.directory} is not a folder of records", file=sys.stderr)
        return 2
    rows = summarize(args.directory, args.top)
    print(f"{'share':>9}  {'rtol':>8}  {'atol':>8}  site  (test)")
    for r in rows:
        print(f"{r['share']:9.3g}  {r['rtol']:8.1e}  {r['atol']:8.1e}  {r['site']}  ({r['test']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
