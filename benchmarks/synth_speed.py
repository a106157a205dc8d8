"""Rendering throughput of the synthetic world, and the time to write a training set.

    .venv/bin/python benchmarks/synth_speed.py [--buildings 20] [--sizes 256 512]

Reports images/s of the jitted, vmapped renderer (18 poses a call, compile excluded) at each size, the
scene generation time, and the wall time of `synth_split` for N buildings at 256 px (rendering, JPEG
encoding, 2,916 JSON files per building), written into a temporary folder.
"""

import argparse
import shutil
import tempfile
import time

import numpy as np

from dreamnav_jax.pairuav import geometry
from dreamnav_jax.synth import world
from dreamnav_jax.synth.render import render_orbit
from dreamnav_jax.synth.scene import generate_scene


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--buildings", type=int, default=20)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    t = time.perf_counter()
    scene = generate_scene(0, "redbrick")
    print(f"scene generation: {time.perf_counter() - t:.2f} s")
    scene_on_device = world.to_device(scene)
    azimuth, distance = geometry.orbit_state(np.arange(1, world.FRAMES_PER_CALL + 1))
    for size in args.sizes:
        render_orbit(scene_on_device, azimuth, distance, size_px=size).block_until_ready()  # compile
        t = time.perf_counter()
        for _ in range(args.repeats):
            render_orbit(scene_on_device, azimuth, distance, size_px=size).block_until_ready()
        per_image = (time.perf_counter() - t) / (args.repeats * len(azimuth))
        print(f"render {size}x{size}: {1 / per_image:.2f} images/s ({per_image * 1000:.0f} ms/image)")

    root = tempfile.mkdtemp(prefix="synth_speed_")
    try:
        t = time.perf_counter()
        world.synth_split(root, buildings=args.buildings, split="train", size_px=256, progress=False)
        seconds = time.perf_counter() - t
        n_images = args.buildings * geometry.NUM_FRAMES
        print(f"synth_split {args.buildings} buildings at 256 px: {seconds:.0f} s "
              f"({n_images} images, {args.buildings * 2916} pairs; {n_images / seconds:.2f} images/s end to end)")
    finally:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
