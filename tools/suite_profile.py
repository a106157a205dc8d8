"""Where the suite's time goes, per test file: its seconds, the part JAX spent compiling, and the programs that more
than one file compiles (the candidates for one shared tiny config, whose compiles the persistent cache would answer).

    DREAMNAV_COMPILE_LOG=/tmp/compiles.tsv DREAMNAV_FILE_SECONDS=record make test
    .venv/bin/python tools/suite_profile.py /tmp/compiles.tsv [--seconds tests/file_seconds.json] [--top 20]

The compile log has one line per JAX compile event (tests/conftest.py `_log_compiles`): the test, the function, the
stage (jaxpr_trace_duration, jaxpr_to_mlir_module_duration, backend_compile_duration) and its seconds, and a line
with the stage `cache_hits` where the persistent cache answered the compile just logged. The tests' subprocesses
(test_distributed, test_parallel, the CLI's `--distributed` runs) do not log: their compiling counts as computing.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import schedule  # noqa: E402

STAGES = {"jaxpr_trace_duration": "tracing", "jaxpr_to_mlir_module_duration": "lowering",
          "backend_compile_duration": "XLA"}


def read_log(path: Path) -> list[tuple[str, str, str, float]]:
    """[(test file, function, stage, seconds)] of the log's lines; a line of another shape is an error naming it."""
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split("\t")
        if len(parts) != 4:
            raise SystemExit(f"{path}:{number}: expected 4 tab-separated fields (test, function, stage, seconds), "
                             f"found {len(parts)}")
        test, function, stage, seconds = parts
        try:
            seconds = float(seconds)
        except ValueError:
            raise SystemExit(f"{path}:{number}: the seconds field is {seconds!r}, not a number") from None
        rows.append((Path(test.split("::")[0]).name or "(outside a test)", function, stage, seconds))
    return rows


def per_file(rows) -> dict[str, dict[str, float]]:
    """{file: {"tracing", "lowering", "XLA", "compiling": seconds, "compiles": XLA compiles, "cache_hits"}}."""
    files: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for file, _, stage, seconds in rows:
        entry = files[file]
        if stage == "cache_hits":
            entry["cache_hits"] += 1
        elif stage in STAGES:
            entry[STAGES[stage]] += seconds
            entry["compiling"] += seconds
            entry["compiles"] += stage == "backend_compile_duration"
    return files


def shared_programs(rows) -> list[tuple[str, int, int, float]]:
    """[(function, files that compile it with XLA, XLA compiles, their seconds)] of the functions more than one file
    compiles, the costliest first."""
    files, compiles, seconds = defaultdict(set), defaultdict(int), defaultdict(float)
    for file, function, stage, s in rows:
        if stage == "backend_compile_duration":
            files[function].add(file)
            compiles[function] += 1
            seconds[function] += s
    shared = [(f, len(files[f]), compiles[f], seconds[f]) for f in files if len(files[f]) > 1]
    return sorted(shared, key=lambda item: -item[3])


def makespan(order: list[str], file_seconds: dict[str, float], workers: int = 2) -> float:
    """Seconds until the last of `workers` processes is done when each takes the next file of `order` as it finishes
    its last (list scheduling; xdist hands a file over a little earlier, when two tests are left). A file with no
    seconds counts 0."""
    free_at = [0.0] * workers
    for name in order:
        first = free_at.index(min(free_at))
        free_at[first] += file_seconds.get(name, 0.0)
    return max(free_at)


def orders(test_counts: dict[str, int], file_seconds: dict[str, float]) -> dict[str, list[str]]:
    """The files in xdist's own order (most tests first, ties in collection order, which is by name) and in the
    recorded order (slowest first): {"by test count": [...], "slowest first": [...]}."""
    by_name = sorted(test_counts)
    return {"by test count": sorted(by_name, key=lambda n: -test_counts[n]),
            "slowest first": sorted(by_name, key=lambda n: -file_seconds.get(n, 0.0))}


def report(rows, file_seconds: dict[str, float], top: int) -> str:
    files = per_file(rows)
    names = sorted(set(files) | set(file_seconds),
                   key=lambda n: -(file_seconds.get(n) or files.get(n, {}).get("compiling", 0.0)))
    lines = ["| file | seconds | compiling | tracing | lowering | XLA | XLA compiles | cache hits | computing |",
             "|---|---|---|---|---|---|---|---|---|"]
    total = defaultdict(float)
    for name in names[:top]:
        entry, seconds = files.get(name, {}), file_seconds.get(name)
        computing = f"{seconds - entry.get('compiling', 0.0):.0f}" if seconds is not None else "?"
        lines.append(f"| {name} | {seconds if seconds is not None else '?'} | {entry.get('compiling', 0.0):.0f} | "
                     f"{entry.get('tracing', 0.0):.0f} | {entry.get('lowering', 0.0):.0f} | {entry.get('XLA', 0.0):.0f} "
                     f"| {entry.get('compiles', 0):.0f} | {entry.get('cache_hits', 0):.0f} | {computing} |")
    for entry in files.values():
        for key, value in entry.items():
            total[key] += value
    lines.append(f"\nAll files: compiling {total['compiling']:.0f} s (tracing {total['tracing']:.0f}, lowering "
                 f"{total['lowering']:.0f}, XLA {total['XLA']:.0f}) over {total['compiles']:.0f} XLA compiles, "
                 f"{total['cache_hits']:.0f} from the persistent cache; the files' seconds sum to "
                 f"{sum(file_seconds.values()):.0f}.")
    shared = shared_programs(rows)
    if shared:
        lines += ["", "Programs that more than one file compiles (by function name; shapes may differ):", "",
                  "| function | files | XLA compiles | XLA seconds |", "|---|---|---|---|"]
        lines += [f"| {f} | {n} | {c} | {s:.1f} |" for f, n, c, s in shared[:top]]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("log", type=Path, help="the file DREAMNAV_COMPILE_LOG named")
    parser.add_argument("--seconds", type=Path, default=schedule.SECONDS_FILE,
                        help="seconds per file (default: tests/file_seconds.json, as a recorded run left it)")
    parser.add_argument("--top", type=int, default=20, help="rows per table")
    parser.add_argument("--workers", type=int, default=2,
                        help="also print the suite's wall time on this many processes in xdist's order and in the "
                             "recorded one, from the recorded seconds (0: not)")
    args = parser.parse_args(argv)
    if not args.log.is_file():
        parser.error(f"no compile log at {args.log}")
    file_seconds = schedule.read_seconds(args.seconds)
    print(report(read_log(args.log), file_seconds, args.top))
    if args.workers:
        counts = collected_counts()
        print(f"\nOn {args.workers} processes, list-scheduled from the recorded seconds:")
        for name, order in orders(counts, file_seconds).items():
            print(f"  {name}: {makespan(order, file_seconds, args.workers):.0f} s "
                  f"(the last files: {', '.join(order[-3:])})")
    return 0


def collected_counts() -> dict[str, int]:
    """{test file: its tests} as pytest collects the suite."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider"],
                         cwd=root, capture_output=True, text=True, check=True).stdout
    counts: dict[str, int] = defaultdict(int)
    for line in out.splitlines():
        if "::" in line:
            counts[Path(line.split("::")[0]).name] += 1
    return dict(counts)


if __name__ == "__main__":
    sys.exit(main())
