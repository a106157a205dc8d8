"""FLOPs of the real-data configs' steps, from XLA's cost analysis of the lowered computations on abstract shapes
(nothing is allocated or compiled, so it runs on a laptop): what the README's GPU-hour estimates are computed from.

    .venv/bin/python benchmarks/real_scale_flops.py [--tflops 100]

Per step at each config's batch: Stage I's training step and its prediction of one batch; the VAE's training step;
the world model's training step in both phases; refine per pair, "imagine" (DDIM, then the decoder, 9 candidates)
and "denoise" (the ε-network at 8 draws × 9 candidates). XLA's cost analysis counts a loop's body once, so
DDIM's 20 steps are extrapolated from one step. The hours are estimates at a sustained rate of `--tflops`
(default 100 TFLOP/s, about a third of an H100's dense TF32/bf16 peak: measure your own with the speed
benchmarks), not measurements: they leave out the input pipeline, SIFT extraction and XLA's own overheads.
"""

import argparse

import jax
import jax.numpy as jnp
from flax import nnx

REAL_TRAIN_PAIRS = 2_000_000  # PairUAV's training pairs, about
REAL_TEST_PAIRS = 2_800_000  # its test split, about


def flops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).cost_analysis()
    return float((cost[0] if isinstance(cost, list) else cost).get("flops", float("nan")))


def abstract(tree):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--tflops", type=float, default=100.0, help="sustained TFLOP/s the estimate assumes")
    args = parser.parse_args()
    rate = args.tflops * 1e12

    from dreamnav_jax.coarse.model import build_model
    from dreamnav_jax.coarse.model import make_functions as coarse_functions
    from dreamnav_jax.config import load_experiment
    from dreamnav_jax.models.convert import abstract_module
    from dreamnav_jax.models.vae import VAE
    from dreamnav_jax.optim import make_optimizer
    from dreamnav_jax.refine import autoencoder
    from dreamnav_jax.refine import train as world_train
    from dreamnav_jax.refine.inference import WorldParams, refine
    from dreamnav_jax.refine.model import TRAINABLE, WorldModel, make_functions

    def report(what, step_flops, steps=None, unit="step"):
        line = f"{what:48s} {step_flops / 1e12:10.3f} TFLOP per {unit}"
        if steps:
            line += f"   x {steps:,} = {step_flops * steps / rate / 3600:8.2f} h at {args.tflops:g} TFLOP/s"
        print(line)

    # Stage I
    coarse = load_experiment("experiments/pairuav_vit_s.py")
    B, px, K = coarse.batch_size, coarse.coarse.image_px, coarse.features.max_keypoints
    model = nnx.eval_shape(lambda: build_model(coarse.coarse, coarse.seed))
    graphdef, params = nnx.split(model)
    optimizer = make_optimizer(params, learning_rate=coarse.learning_rate, warmup_steps=coarse.warmup_steps,
                               steps=coarse.steps, weight_decay=coarse.weight_decay, grad_clip=coarse.grad_clip)
    fns = coarse_functions(coarse.coarse, graphdef, optimizer, jnp.asarray([512.0, 512.0]))
    S = jax.ShapeDtypeStruct
    batch = {"src_rgb": S((B, px, px, 3), jnp.uint8), "tgt_rgb": S((B, px, px, 3), jnp.uint8),
             "kp_src": S((B, K, 2), jnp.float32), "desc_src": S((B, K, 128), jnp.uint8), "valid_src": S((B, K), bool),
             "kp_tgt": S((B, K, 2), jnp.float32), "desc_tgt": S((B, K, 128), jnp.uint8), "valid_tgt": S((B, K), bool),
             "heading_deg": S((B,), jnp.float32), "range_m": S((B,), jnp.float32), "source_frame": S((B,), jnp.int32)}
    opt_state = jax.eval_shape(optimizer.init, params)
    print(f"estimates at a sustained {args.tflops:g} TFLOP/s; steps as in the configs")
    report(f"Stage I train step (ViT-S/16 {px} px, batch {B})",
           flops(fns.train_step, params, opt_state, batch, jax.random.key(0)), coarse.steps)
    predict = flops(fns.predict, params, {k: v for k, v in batch.items() if k not in ("heading_deg", "range_m")})
    report("Stage I prediction, per pair", predict / B, REAL_TEST_PAIRS, unit="pair")

    # the VAE
    vae_config = load_experiment("experiments/pairuav_vae_scratch.py")
    vae_model = abstract_module(lambda rngs: VAE(vae_config.vae, rngs))
    vae_graphdef, vae_params = nnx.split(vae_model)
    vae_opt = make_optimizer(vae_params, learning_rate=vae_config.learning_rate, warmup_steps=vae_config.warmup_steps,
                             steps=vae_config.steps, weight_decay=vae_config.weight_decay, grad_clip=vae_config.grad_clip)
    vae_step = autoencoder.make_functions(vae_graphdef, vae_opt, vae_config.kl_weight)
    vpx, vb = vae_config.image_px, vae_config.batch_size
    report(f"VAE train step ({vpx} px, batch {vb})",
           flops(vae_step, vae_params, jax.eval_shape(vae_opt.init, vae_params),
                 S((vb, vpx, vpx, 3), jnp.uint8), jax.random.key(0)), vae_config.steps)

    # the world model
    for name in ("experiments/pairuav_world_scratch.py", "experiments/pairuav_world_scratch_finetune.py",
                 "experiments/pairuav_world_sd15.py"):
        config = load_experiment(name)
        wpx, wb = config.image_px, config.batch_size
        side = wpx // config.vae.vae.downsample_factor
        channels = config.world.unet.in_channels
        lora = config.world.phase == "finetune"
        graphdef, params = nnx.split(abstract_module(lambda rngs: WorldModel(config.world, rngs, lora=lora)))
        optimizer = world_train.make_optimizer(config, params)
        fns = make_functions(graphdef, optimizer, 0.18215, config.world.diffusion,
                             trainable=TRAINABLE[config.world.phase])
        wbatch = {"src_rgb": S((wb, wpx, wpx, 3), jnp.uint8), "tgt_latent": S((wb, side, side, 2 * channels), jnp.float32),
                  "heading_deg": S((wb,), jnp.float32), "range_m": S((wb,), jnp.float32)}
        report(f"world model {config.world.phase} step ({side}x{side}x{channels} latents, batch {wb})",
               flops(fns.train_step, params, jax.eval_shape(optimizer.init, params), wbatch, jax.random.key(0)),
               config.steps)

    # refine, per pair, with the finetuned model
    world_params = WorldParams(params, vae_params, graphdef, vae_graphdef, 0.18215, config.world.diffusion, wpx)
    pair = (S((wpx, wpx, 3), jnp.uint8), S((wpx, wpx, 3), jnp.uint8), S((2,), jnp.float32))

    def refine_flops(score, steps=1, draws=1):
        return flops(lambda p, s, t, c: refine(p, s, t, c, key=jax.random.key(0), score=score, steps=steps,
                                               draws=draws), world_params, *pair)

    # XLA counts a loop's body once, whatever its trip count: DDIM's scan is extrapolated from one ε-network call
    # per candidate (denoise with one draw: the 9 candidates' calls, vmapped, no loop)
    eps_calls = refine_flops("denoise", draws=1)
    imagine = refine_flops("imagine", steps=1) + 19 * eps_calls
    report("refine, imagine (DDIM 20), 9 candidates, per pair", imagine, REAL_TEST_PAIRS, unit="pair")
    report("refine, denoise (8 draws), 9 candidates, per pair", refine_flops("denoise", draws=8), REAL_TEST_PAIRS,
           unit="pair")

if __name__ == "__main__":
    main()
