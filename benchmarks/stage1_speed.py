"""Stage I throughput, as ratios against references measured in the same run.

    .venv/bin/python benchmarks/stage1_speed.py [--batch 32] [--size 128] [--keypoints 256]

1. Splatting (eq. 1): the jitted, vmapped separable form against a direct NumPy evaluation of eq. 1.
2. Matching: in-JAX mutual nearest neighbours + ratio test (vmapped) against OpenCV's BFMatcher
   (knnMatch both ways, ratio test, mutual check) pair by pair.
3. The training step of experiments/synth_demo.py: images/s, and its share of this machine's measured
   float32 matrix-multiply peak (FLOPs per step from XLA's cost analysis).
"""

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from timing import best_of, matmul_peak_flops  # noqa: E402  (benchmarks/, this script's own folder)

from oracles import splat_displacements_reference  # noqa: E402


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--keypoints", type=int, default=256)
    args = parser.parse_args()
    from dreamnav_jax.coarse import cues

    rng = np.random.default_rng(0)
    B, S, K = args.batch, args.size, args.keypoints
    points = rng.uniform(0, S, (B, K, 2)).astype(np.float32)
    disp = rng.normal(0, 5, (B, K, 2)).astype(np.float32)
    weights = (rng.random((B, K)) < 0.5).astype(np.float32) * rng.random((B, K)).astype(np.float32)

    splat = jax.jit(jax.vmap(lambda p, d, w: cues.splat_displacements(p, d, w, S, S, sigma_px=6.0)))
    jp, jd, jw = map(jnp.asarray, (points, disp, weights))
    splat(jp, jd, jw).block_until_ready()
    t_jax = best_of(lambda: splat(jp, jd, jw).block_until_ready())
    n_ref = 4
    t_ref = best_of(lambda: [splat_displacements_reference(points[i], disp[i], weights[i], S, S, sigma_px=6.0)
                             for i in range(n_ref)], repeats=2) / n_ref
    print(f"splatting {S}x{S}, K={K}: JAX {B / t_jax:,.0f} pairs/s, NumPy eq. 1 {1 / t_ref:,.1f} pairs/s: "
          f"{t_ref * B / t_jax:.0f}x")

    import cv2

    desc_a = rng.integers(0, 256, (B, K, 128)).astype(np.uint8)
    desc_b = np.clip(desc_a[:, rng.permutation(K)].astype(int) + rng.integers(-20, 21, (B, K, 128)), 0, 255).astype(np.uint8)
    valid = np.ones((B, K), bool)
    match = jax.jit(jax.vmap(lambda a, va, b, vb: cues.match_mutual_nn(a, va, b, vb, ratio=0.9)))
    args_j = tuple(map(jnp.asarray, (desc_a, valid, desc_b, valid)))
    jax.block_until_ready(match(*args_j))
    t_match = best_of(lambda: jax.block_until_ready(match(*args_j)))
    bf = cv2.BFMatcher(cv2.NORM_L2)

    def opencv_pairs():
        for i in range(B):
            da = np.sqrt(desc_a[i] / np.maximum(desc_a[i].sum(1, keepdims=True), 1)).astype(np.float32)
            db = np.sqrt(desc_b[i] / np.maximum(desc_b[i].sum(1, keepdims=True), 1)).astype(np.float32)
            ab = bf.knnMatch(da, db, k=2)
            ba = {m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(db, da, k=1)}
            _ = [m for m, n in ab if m.distance < 0.9 * n.distance and ba.get(m.trainIdx) == m.queryIdx]

    t_cv = best_of(opencv_pairs)
    print(f"matching K={K}: JAX {B / t_match:,.0f} pairs/s, OpenCV BFMatcher {B / t_cv:,.0f} pairs/s: "
          f"{t_cv / t_match:.1f}x")
    # the bound on any matcher of this design: the descriptor-similarity matrix product alone
    similarity = jax.jit(jax.vmap(lambda a, b: cues.normalize_descriptors(a) @ cues.normalize_descriptors(b).T))
    jax.block_until_ready(similarity(args_j[0], args_j[2]))
    t_sim = best_of(lambda: jax.block_until_ready(similarity(args_j[0], args_j[2])))
    print(f"  of which the similarity product alone: {B / t_sim:,.0f} pairs/s ({t_cv / t_sim:.1f}x OpenCV)")

    # the training step, on synthetic inputs of the demo config's shapes
    from dreamnav_jax.coarse import model as coarse
    from dreamnav_jax.coarse.train import init_state
    from dreamnav_jax.config import load_experiment

    config = load_experiment("experiments/synth_demo.py")
    config = dataclasses.replace(config, batch_size=B)
    graphdef, params, optimizer, opt_state = init_state(config)
    fns = coarse.make_functions(config.coarse, graphdef, optimizer, jnp.array([256.0, 256.0]))
    k = config.features.max_keypoints
    batch = {"src_rgb": jnp.asarray(rng.integers(0, 256, (B, 128, 128, 3)), jnp.uint8),
             "tgt_rgb": jnp.asarray(rng.integers(0, 256, (B, 128, 128, 3)), jnp.uint8),
             "kp_src": jnp.asarray(rng.uniform(0, 256, (B, k, 2)), jnp.float32),
             "kp_tgt": jnp.asarray(rng.uniform(0, 256, (B, k, 2)), jnp.float32),
             "desc_src": jnp.asarray(rng.integers(0, 256, (B, k, 128)), jnp.uint8),
             "desc_tgt": jnp.asarray(rng.integers(0, 256, (B, k, 128)), jnp.uint8),
             "valid_src": jnp.ones((B, k), bool), "valid_tgt": jnp.ones((B, k), bool),
             "heading_deg": jnp.asarray(rng.uniform(-180, 180, B), jnp.float32),
             "range_m": jnp.asarray(rng.uniform(-132, 132, B), jnp.float32)}
    key = jax.random.key(0)
    compiled = fns.train_step.lower(params, opt_state, batch, key).compile()
    cost = compiled.cost_analysis()
    flops = (cost[0] if isinstance(cost, list) else cost).get("flops", float("nan"))
    state = (params, opt_state)

    def steps(n=5):
        nonlocal state
        for _ in range(n):
            p, o, m = fns.train_step(*state, batch, key)
            state = (p, o)
        jax.block_until_ready(m)

    steps(1)
    t_step = best_of(steps) / 5
    peak = matmul_peak_flops()
    print(f"train step (synth_demo, batch {B}): {B / t_step:.0f} images/s, {flops / 1e9:.1f} GFLOP/step, "
          f"{flops / t_step / 1e9:.1f} GFLOP/s = {flops / t_step / peak:.0%} of the measured matmul peak "
          f"({peak / 1e9:.0f} GFLOP/s)")


if __name__ == "__main__":
    main()
