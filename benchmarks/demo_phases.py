"""Where `make demo QUICK=1`'s time goes: each phase's wall seconds, the part JAX spent compiling (tracing, lowering,
XLA; `dreamnav_jax.compiles`), the rest (computing, reading, writing), and the compiles the persistent cache answered.

    .venv/bin/python benchmarks/demo_phases.py [--variants off,cold,warm] [--full]

Each variant runs the demo from nothing (its own new folder: data rendered, every model trained) in a fresh process:
"off" without the persistent compilation cache, "cold" with an empty one, "warm" with the one "cold" filled (a
second demo on this machine, or a rerun after `make clean-demo`), "cold-o0" with an empty one of its own and
LLVM's level 0 and XLA's older fusion emitters (`compiles.fast_compiles`, the suite's settings; the demo keeps
XLA's default: at level 0, QUICK compiled 3.2 min less and computed 15.6 min more, 1.62x slower in all, at 82fd50f).
Ratios
are against the first variant of the same run (these machines are shared and noisy), and the demo's tables, less their timings, are compared with its. `--full` runs the full demo instead of QUICK (over an hour per variant on 2 cores).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CACHE_OF = {"off": None, "cold": "cache", "warm": "cache", "cold-o0": "cache-o0"}


def run(variant: str, scratch: Path, full: bool) -> dict:
    out = scratch / f"demo-{variant}"
    env = dict(os.environ, DREAMNAV_COMPILE_CACHE=str(scratch / CACHE_OF[variant]) if CACHE_OF[variant] else "off")
    env.setdefault("GLIBC_TUNABLES", "glibc.malloc.hugetlb=1")  # what `make demo` runs with (the Makefile's)
    if variant == "cold-o0":
        from dreamnav_jax import compiles

        compiles.fast_compiles(env)
    command = [sys.executable, "-m", "dreamnav_jax", "demo", "--out", str(out), "--quiet", *([] if full else ["--quick"])]
    started = time.perf_counter()
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - started
    result = json.loads((out / "metrics.json").read_text())
    return {"wall": wall, "seconds": result["phase_seconds"], "compiling": result["phase_compiling"],
            # every figure of the demo's tables but their own timings (seconds per pair)
            "table": json.dumps({table: {row: {k: v for k, v in cells.items() if "second" not in k}
                                         for row, cells in result[table].items()} for table in ("subset", "test")},
                                sort_keys=True)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="off,cold,warm")
    parser.add_argument("--full", action="store_true")
    parser.add_argument("--scratch", type=Path, help="folder for the runs (default: a temporary one, removed)")
    args = parser.parse_args()
    variants = args.variants.split(",")
    if "warm" in variants and "cold" in variants and variants.index("warm") < variants.index("cold"):
        parser.error("--variants: 'warm' reads the cache 'cold' fills, so it comes after it")
    with tempfile.TemporaryDirectory() as tmp:
        scratch = args.scratch or Path(tmp)
        runs = {v: run(v, scratch, args.full) for v in variants}
    phases = list(next(iter(runs.values()))["seconds"])
    head = "".join(f" | {v}: s, compiling s, programs (cached)" for v in variants)
    print(f"| phase{head} |\n|---{'|---' * len(variants)}|")
    for name in phases + ["total"]:
        cells = []
        for v in variants:
            r = runs[v]
            if name == "total":
                s, c = sum(r["seconds"].values()), {k: sum(p[k] for p in r["compiling"].values())
                                                     for k in ("seconds", "compiles", "cache_hits")}
            else:
                s, c = r["seconds"][name], r["compiling"][name]
            cells.append(f"{s:.0f}, {c['seconds']:.0f}, {c['compiles']} ({c['cache_hits']})")
        print(f"| {name} | " + " | ".join(cells) + " |")
    base = runs[variants[0]]
    for v in variants[1:]:
        same = "the same" if runs[v]["table"] == base["table"] else "DIFFERENT"
        print(f"{v}: wall {runs[v]['wall']:.0f} s against {variants[0]}'s {base['wall']:.0f} s "
              f"({base['wall'] / runs[v]['wall']:.2f}x); the demo's tables (less their timings) are {same} to the last digit")


if __name__ == "__main__":
    main()
