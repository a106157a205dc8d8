"""How long the PairUAV pair index takes to build from JSON files, and to load from its cache.

    .venv/bin/python benchmarks/index_speed.py --buildings 40

Writes N full buildings (2,916 pair files each, tiny images) into a temporary folder, then times a
cold build (parse every file), a warm load (cache hit: folder walk + npz load) and the fingerprint alone.
"""

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from dreamnav_jax.pairuav import dataset
from dreamnav_jax.synth import layout


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--buildings", type=int, default=40)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="index_speed_"))
    try:
        frames = {f: np.zeros((8, 8, 3), np.uint8) for f in range(1, 55)}
        t = time.perf_counter()
        for b in range(args.buildings):
            layout.write_building(root, "train", f"{b:04d}", frames)
        write_s = time.perf_counter() - t
        n = args.buildings * 2916
        t = time.perf_counter()
        index = dataset.load_index(root, "train", progress=False)
        cold_s = time.perf_counter() - t
        t = time.perf_counter()
        dataset.load_index(root, "train", progress=False)
        warm_s = time.perf_counter() - t
        t = time.perf_counter()
        dataset.split_fingerprint(root / "train")
        walk_s = time.perf_counter() - t
        size_mb = dataset.index_cache_path(root, "train").stat().st_size / 1e6
        assert len(index) == n
        print(f"{n} pairs: write {write_s:.1f} s; cold build {cold_s:.2f} s ({n / cold_s:,.0f} pairs/s); "
              f"cached load {warm_s:.3f} s (fingerprint alone {walk_s:.3f} s); cache {size_mb:.1f} MB "
              f"({size_mb / n * 1e6:.1f} B/pair)")
    finally:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
