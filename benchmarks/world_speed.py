"""Stage II throughput at an experiment's sizes, as ratios against this machine's measured matmul peak.

    .venv/bin/python benchmarks/world_speed.py [--config experiments/synth_world_pretrain.py] [--batch 16]

1. UNet + ControlNet + pose encoder forward (one ε-prediction): latents/s, GFLOP per latent (XLA's cost
   analysis), and its share of the float32 matrix-multiply peak measured in the same run.
2. The training step (forward, backward, AdamW): samples/s, for the pretraining and the fine-tune phase.
3. DDIM sampling of whole views (the ε-network `steps` times, then the VAE decoder): views/s, for the step
   counts eval-world and refine use.
"""

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from timing import best_of, matmul_peak_flops  # benchmarks/, this script's own folder


def flops_of(jitted, *args) -> float:
    cost = jitted.lower(*args).compile().cost_analysis()
    return (cost[0] if isinstance(cost, list) else cost).get("flops", float("nan"))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="experiments/synth_world_pretrain.py")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--ddim-steps", type=int, nargs="+", default=[10, 20, 50])
    args = parser.parse_args()

    from dreamnav_jax.config import load_experiment
    from dreamnav_jax.models.vae import VAE
    from dreamnav_jax.refine import train as world_train
    from dreamnav_jax.refine.fidelity import make_imagine
    from dreamnav_jax.refine.inference import WorldParams
    from dreamnav_jax.refine.model import make_functions

    config = load_experiment(args.config)
    B, px = args.batch, config.image_px
    side, channels = px // config.vae.vae.downsample_factor, config.world.unet.in_channels
    rng = np.random.default_rng(0)
    batch = {"src_rgb": jnp.asarray(rng.integers(0, 256, (B, px, px, 3)), jnp.uint8),
             "tgt_latent": jnp.asarray(rng.normal(size=(B, side, side, 2 * channels)), jnp.float32),
             "heading_deg": jnp.asarray(rng.uniform(-180, 180, B), jnp.float32),
             "range_m": jnp.asarray(rng.uniform(-132, 132, B), jnp.float32)}
    peak = matmul_peak_flops()
    print(f"{args.config}: {px} px views, {side}x{side}x{channels} latents, batch {B}; "
          f"measured matmul peak {peak / 1e9:.0f} GFLOP/s")

    graphdef, params = world_train.build(config)
    fns = make_functions(graphdef, world_train.make_optimizer(config, params), 1.0, config.world.diffusion)
    z = batch["tgt_latent"][..., :channels]
    t = jnp.full((B,), 500, jnp.int32)
    hint = batch["src_rgb"].astype(jnp.float32) / 127.5 - 1
    forward_args = (params, z, t, batch["heading_deg"], batch["range_m"], hint)
    flops = flops_of(fns.predict_noise, *forward_args)
    jax.block_until_ready(fns.predict_noise(*forward_args))
    t_fwd = best_of(lambda: jax.block_until_ready(fns.predict_noise(*forward_args)))
    print(f"  eps-network forward: {B / t_fwd:,.0f} latents/s, {flops / B / 1e9:.3f} GFLOP/latent, "
          f"{flops / t_fwd / 1e9:.1f} GFLOP/s = {flops / t_fwd / peak:.0%} of peak")

    from dreamnav_jax.refine.model import TRAINABLE

    # the fine-tune twice: differentiating every parameter (masked afterwards) and the trainable ones only
    for phase, trainable in (("pretrain", None), ("finetune", None), ("finetune", TRAINABLE["finetune"])):
        phase_config = dataclasses.replace(config, world=dataclasses.replace(config.world, phase=phase),
                                           init_from=config.init_from or "unused")
        graphdef, params = world_train.build(phase_config)
        optimizer = world_train.make_optimizer(phase_config, params)
        step = make_functions(graphdef, optimizer, 1.0, config.world.diffusion, trainable=trainable).train_step
        state = [params, optimizer.init(params)]
        key = jax.random.key(0)

        def run(k=3):
            for _ in range(k):
                p, o, m = step(*state, batch, key)
                state[:] = [p, o]
            jax.block_until_ready(m)

        run(1)
        t_step = best_of(run) / 3
        what = "" if phase == "pretrain" else (", trainable gradients only" if trainable else ", every gradient")
        print(f"  train step ({phase}{what}): {B / t_step:,.0f} samples/s ({1000 * t_step:.0f} ms/step)")

    vae_graphdef, vae_params = nnx.split(VAE(config.vae.vae, nnx.Rngs(0)))
    graphdef, params = world_train.build(config)
    world_params = WorldParams(params, vae_params, graphdef, vae_graphdef, 1.0, config.world.diffusion, px)
    for steps in args.ddim_steps:
        imagine = make_imagine(steps=steps)
        x_T = jnp.asarray(rng.normal(size=(B, side, side, channels)), jnp.float32)
        call = lambda: jax.block_until_ready(imagine(world_params, batch["src_rgb"], batch["heading_deg"],  # noqa: E731
                                                     batch["range_m"], x_T, jax.random.key(0)))
        call()
        t_ddim = best_of(call, repeats=2)
        print(f"  DDIM {steps} steps + decode: {B / t_ddim:,.1f} views/s")


if __name__ == "__main__":
    main()
