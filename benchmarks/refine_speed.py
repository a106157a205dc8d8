"""Stage II's `refine` at an experiment's sizes (random weights: speed does not depend on them), as ratios in one run.

    .venv/bin/python benchmarks/refine_speed.py [--config experiments/synth_world_finetune.py] [--pairs 8]

1. Latency of one pair, "imagine" over the 3×3 grid: `refine` (the nine candidates vmapped inside one compiled
   function) against the same model called nine times from a Python loop (one compiled call per candidate).
2. Batched refine (`--pairs` pairs per call), pairs/s for each scorer: "denoise" against "imagine".
3. The ε-network's share of the measured matmul peak inside refine: FLOPs of the compiled imagine call
   (XLA's cost analysis) per second.
4. More candidates at the same cost ("denoise", `--pairs` pairs per call, one compiled function per K): seconds per
   pair at K = 9 (the 3×3 grid's count, and the lattice sets'), 27 and 54 (the top<K> sets of refine-eval), 29 and 56
   (prior<27>, prior<54>), one-way in ε space and bidirectional, and at K = 27 and 54 pruned in two rounds (half the
   draws on every candidate, the other half on the best third), as ratios to K = 9 one-way with all the draws: the
   bound is 3x for 27 candidates.
   (`--skip-grid` runs this part only.)
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from timing import best_of, matmul_peak_flops  # benchmarks/, this script's own folder


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="experiments/synth_world_finetune.py")
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--ddim-steps", type=int, default=20)
    parser.add_argument("--draws", type=int, default=8)
    parser.add_argument("--skip-grid", action="store_true", help="only part 4, the candidate counts")
    args = parser.parse_args()

    from dreamnav_jax.config import load_experiment
    from dreamnav_jax.models.vae import VAE
    from dreamnav_jax.refine import train as world_train
    from dreamnav_jax.refine.candidates import grid_candidates, grid_offsets
    from dreamnav_jax.refine.inference import WorldParams, imagine_views, refine

    config = load_experiment(args.config)
    px, B, steps = config.image_px, args.pairs, args.ddim_steps
    graphdef, params = world_train.build(config)
    vae_graphdef, vae_params = nnx.split(VAE(config.vae.vae, nnx.Rngs(0)))
    wp = WorldParams(params, vae_params, graphdef, vae_graphdef, 1.0, config.world.diffusion, px)
    rng = np.random.default_rng(0)
    src = jnp.asarray(rng.integers(0, 256, (B, px, px, 3)), jnp.uint8)
    tgt = jnp.asarray(rng.integers(0, 256, (B, px, px, 3)), jnp.uint8)
    coarse = jnp.asarray(np.stack([rng.uniform(-170, 170, B), rng.uniform(-120, 120, B)], 1), jnp.float32)
    key = jax.random.key(0)
    peak = matmul_peak_flops()
    print(f"{args.config}: {px} px views, DDIM {steps} steps, {args.draws} denoising draws; "
          f"measured matmul peak {peak / 1e9:.0f} GFLOP/s")

    if args.skip_grid:
        return candidate_counts(wp, src, tgt, args.draws)
    # 1. one pair: vmapped in one compiled call, against nine compiled single-candidate calls
    one_pair = jax.jit(lambda p, s, t, c, k: refine(p, s, t, c, key=k, steps=steps).action)
    jax.block_until_ready(one_pair(wp, src[0], tgt[0], coarse[0], key))
    t_vmapped = best_of(lambda: jax.block_until_ready(one_pair(wp, src[0], tgt[0], coarse[0], key)))
    single = jax.jit(lambda p, s, h, r, x, k: imagine_views(p, s, h, r, x, k, steps=steps))
    side = px // config.vae.vae.downsample_factor
    x_T = jax.random.normal(key, (1, side, side, config.world.unet.in_channels))
    candidates = np.asarray(grid_candidates(coarse[0], grid_offsets()))
    target = tgt[0].astype(jnp.float32) / 127.5 - 1

    def loop():
        scores = []
        for h, r in candidates:
            view = single(wp, src[:1], jnp.array([h]), jnp.array([r]), x_T, key)
            scores.append(float(jnp.mean((view[0] - target) ** 2)))
        return candidates[int(np.argmin(scores))]

    loop()
    t_loop = best_of(loop)
    print(f"  one pair, imagine x 9: vmapped {1000 * t_vmapped:.0f} ms, Python loop of 9 calls {1000 * t_loop:.0f} ms "
          f"-> x{t_loop / t_vmapped:.2f}")

    # 2. batched, per scorer
    rates = {}
    for score in ("imagine", "denoise"):
        batched = jax.jit(lambda p, s, t, c, k, score=score: refine(p, s, t, c, key=k, score=score, steps=steps,
                                                                   draws=args.draws).action)
        jax.block_until_ready(batched(wp, src, tgt, coarse, key))
        seconds = best_of(lambda: jax.block_until_ready(batched(wp, src, tgt, coarse, key)), repeats=2)
        rates[score] = B / seconds
        if score == "imagine":
            imagine_seconds = seconds
    print(f"  {B} pairs per call: imagine {rates['imagine']:.2f} pairs/s, denoise {rates['denoise']:.2f} pairs/s "
          f"-> denoise x{rates['denoise'] / rates['imagine']:.1f}")
    # XLA's cost analysis counts a loop's body once: count one ε-network forward of all 9·B latents, times the steps
    n = 9 * B
    forward = jax.jit(lambda p, z, t, h, r, hint: nnx.merge(graphdef, p)(z, t, h, r, hint))
    forward_args = (params, jnp.zeros((n, side, side, config.world.unet.in_channels)), jnp.full((n,), 500),
                    jnp.zeros((n,)), jnp.zeros((n,)), jnp.zeros((n, px, px, 3)))
    cost = forward.lower(*forward_args).compile().cost_analysis()
    flops = (cost[0] if isinstance(cost, list) else cost).get("flops", float("nan")) * steps
    print(f"  imagine: the eps-network's {flops / 1e9:.1f} GFLOP per call in {imagine_seconds:.2f} s = "
          f"{flops / imagine_seconds / peak:.0%} of the matmul peak (decoder and scoring included in the time)")
    candidate_counts(wp, src, tgt, args.draws)


def candidate_counts(wp, src, tgt, draws: int) -> None:
    """Part 4: "denoise" seconds per pair against the number of candidates, one-way, bidirectional and pruned."""
    from dreamnav_jax.pairuav import warp
    from dreamnav_jax.refine.inference import refine

    labels = jnp.asarray(warp.lattice_labels())
    B = src.shape[0]
    base = None
    print(f"  denoise, {draws} draws, {B} pairs per call: seconds per pair by candidates (ratio to K = 9 one-way, "
          "the paper's grid and the demo's lattice sets)")
    settings = [(9, {}), (27, {}), (29, {}), (54, {}), (56, {}), (9, {"bidirectional": True}),
                (27, {"bidirectional": True}), (27, {"prune_keep": 9}), (54, {"prune_keep": 18}),
                (27, {"prune_keep": 9, "bidirectional": True})]
    for k, options in settings:
        candidates = jnp.broadcast_to(labels[jnp.arange(k) * (211 // k)], (B, k, 2))
        split = {"draws": draws // 2, "prune_draws": draws - draws // 2} if "prune_keep" in options else {"draws": draws}
        run = jax.jit(lambda p, s, t, c, k_: refine(p, s, t, candidates=c, key=k_, score="denoise", **split,
                                                    **options).action)
        jax.block_until_ready(run(wp, src, tgt, candidates, jax.random.key(0)))
        seconds = best_of(lambda: jax.block_until_ready(run(wp, src, tgt, candidates, jax.random.key(0))),
                          repeats=2) / B
        base = seconds if base is None else base
        label = ", ".join(f"{name}={value}" for name, value in options.items()) or "one-way, every draw"
        print(f"    K = {k:2d} ({label}): {seconds:.3f} s/pair  x{seconds / base:.2f}")


if __name__ == "__main__":
    main()
