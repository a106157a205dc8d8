"""The caches at the real data's size, measured small and extrapolated: disk, memory and build time per image.

    .venv/bin/python benchmarks/cache_scale.py [--buildings 10 20] [--image-px 256] [--keypoints 512]

Renders one synthetic building at 512 px (the real images' size), copies its 54 frames into N buildings, and
builds the image cache (at --image-px) and the SIFT feature cache of the split in a fresh process per N, reporting
each cache's bytes per image, the build's seconds per image (on this machine's cores) and the process's peak
resident memory. Peak memory that does not grow with N is what lets the real data's ~90 k images build on one
host; the bytes per image times 90,000 are the disk the caches take.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REAL_IMAGES = 90_000  # train (37,854) and test images together, as the scale-out issue counts them


def child(root: str, image_px: int, keypoints: int) -> dict:
    import resource
    import time

    from dreamnav_jax.data.features import FeatureConfig, features_cache_path, load_features
    from dreamnav_jax.data.images import image_cache, image_cache_path
    from dreamnav_jax.pairuav import dataset

    index = dataset.load_index(root, "train", progress=False)
    t = time.perf_counter()
    image_cache(index, image_px, progress=False)
    image_s = time.perf_counter() - t
    config = FeatureConfig(max_keypoints=keypoints)
    t = time.perf_counter()
    load_features(index, config, progress=False)
    feature_s = time.perf_counter() - t
    return {"images": len(index.images), "image_s": image_s, "feature_s": feature_s,
            "image_bytes": image_cache_path(index, image_px).stat().st_size,
            "feature_bytes": features_cache_path(index, config).stat().st_size,
            "index_bytes": dataset.index_cache_path(root, "train").stat().st_size, "pairs": len(index),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--buildings", type=int, nargs="+", default=[10, 20])
    parser.add_argument("--image-px", type=int, default=256)
    parser.add_argument("--keypoints", type=int, default=512)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.image_px, args.keypoints)))
        return
    from dreamnav_jax.synth import layout, world
    from dreamnav_jax.synth.scene import SceneConfig, generate_scene

    frames = world.render_frames(generate_scene(0, "redbrick", SceneConfig()), list(range(1, 55)), 512)
    work = Path(tempfile.mkdtemp(prefix="cache_scale_"))
    try:
        print(f"{os.cpu_count()} cores; image cache at {args.image_px} px, SIFT features with K = {args.keypoints}, "
              "from 512 px JPEGs")
        print(f"  {'images':>7}  {'image cache s/img':>17}  {'features s/img':>14}  {'image B/img':>11}  "
              f"{'feature B/img':>13}  {'index B/pair':>12}  {'peak RSS MB':>11}")
        rows = []
        for n in args.buildings:
            root = work / f"n{n}"
            for b in range(n):
                layout.write_building(root, "train", f"{b + 1:04d}", frames)
            done = subprocess.run([sys.executable, __file__, "--child", str(root), "--image-px", str(args.image_px),
                                   "--keypoints", str(args.keypoints)], capture_output=True, text=True)
            if done.returncode:
                raise SystemExit(done.stderr[-3000:])
            r = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append(r)
            print(f"  {r['images']:>7}  {r['image_s'] / r['images']:>17.4f}  {r['feature_s'] / r['images']:>14.4f}  "
                  f"{r['image_bytes'] / r['images']:>11,.0f}  {r['feature_bytes'] / r['images']:>13,.0f}  "
                  f"{r['index_bytes'] / r['pairs']:>12.1f}  {r['peak_rss_mb']:>11.0f}")
            shutil.rmtree(root)
        r = rows[-1]
        print(f"extrapolated to {REAL_IMAGES:,} images (from the {r['images']}-image run): image cache "
              f"{r['image_bytes'] / r['images'] * REAL_IMAGES / 1e9:.1f} GB, built in "
              f"{r['image_s'] / r['images'] * REAL_IMAGES / 3600:.2f} h; feature cache "
              f"{r['feature_bytes'] / r['images'] * REAL_IMAGES / 1e9:.1f} GB, built in "
              f"{r['feature_s'] / r['images'] * REAL_IMAGES / 3600:.2f} h on {os.cpu_count()} cores; index cache of "
              f"4.8 M pairs {r['index_bytes'] / r['pairs'] * 4.8e6 / 1e6:.0f} MB")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
