"""The training step through `sharding.DataParallel` at 1, 2 and 4 devices, as ratios against 1 device in the same run.

    .venv/bin/python benchmarks/parallel_speed.py [--devices 1 2 4] [--batch 32] [--world-batch 16]

On a CPU the devices are simulated (`--xla_force_host_platform_device_count`, one subprocess per count): they
share the same cores, so the ratios measure the overhead of splitting the batch and reducing the gradients, not a
speed-up. Where an accelerator is present, it also measures the real devices (all of them, and 1).
Steps: Stage I at experiments/synth_demo.py's sizes and the world model's pretraining step at
experiments/synth_world_pretrain.py's, on random inputs of their shapes; samples/s over the global batch.
"""

import argparse
import dataclasses
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def child(devices: int, batch: int, world_batch: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, HERE)
    from timing import best_of

    from dreamnav_jax import sharding
    from dreamnav_jax.coarse import model as coarse
    from dreamnav_jax.coarse.train import init_state
    from dreamnav_jax.config import load_experiment
    from dreamnav_jax.refine import train as world_train
    from dreamnav_jax.refine.model import make_functions

    rng = np.random.default_rng(0)
    out = {"devices": devices, "platform": jax.devices()[0].platform}

    def time_step(dp, state, one_step, batch):
        state = dp.place_state(state)
        compiled = dp.step(one_step)
        batch = dp.place_batch(batch)
        holder = [state]

        def run(k=3):
            for i in range(k):
                holder[0], m = compiled(holder[0], batch, np.int32(i))
            jax.block_until_ready(m)

        run(1)
        return best_of(run) / 3

    config = dataclasses.replace(load_experiment("experiments/synth_demo.py"), batch_size=batch)
    graphdef, params, optimizer, opt_state = init_state(config)
    fns = coarse.make_functions(config.coarse, graphdef, optimizer, jnp.array([256.0, 256.0]))
    S, k, B = config.coarse.image_px, config.features.max_keypoints, batch
    stage1_batch = {"src_rgb": rng.integers(0, 256, (B, S, S, 3)).astype(np.uint8),
                    "tgt_rgb": rng.integers(0, 256, (B, S, S, 3)).astype(np.uint8),
                    "kp_src": rng.uniform(0, 256, (B, k, 2)).astype(np.float32),
                    "kp_tgt": rng.uniform(0, 256, (B, k, 2)).astype(np.float32),
                    "desc_src": rng.integers(0, 256, (B, k, 128)).astype(np.uint8),
                    "desc_tgt": rng.integers(0, 256, (B, k, 128)).astype(np.uint8),
                    "valid_src": np.ones((B, k), bool), "valid_tgt": np.ones((B, k), bool),
                    "heading_deg": rng.uniform(-180, 180, B).astype(np.float32),
                    "range_m": rng.uniform(-132, 132, B).astype(np.float32)}
    key = jax.random.key(0)

    def stage1_step(state, batch, step):
        p, o, m = fns.train_step(state["params"], state["opt_state"], batch, jax.random.fold_in(key, step))
        return {"params": p, "opt_state": o}, m

    dp = sharding.DataParallel(sharding.ParallelConfig(data_axis=devices), B)
    out["stage1_s"] = time_step(dp, {"params": params, "opt_state": opt_state}, stage1_step, stage1_batch)
    out["stage1_batch"] = B

    wconfig = dataclasses.replace(load_experiment("experiments/synth_world_pretrain.py"), batch_size=world_batch)
    px, Bw = wconfig.image_px, world_batch
    side, channels = px // wconfig.vae.vae.downsample_factor, wconfig.world.unet.in_channels
    wgraphdef, wparams = world_train.build(wconfig)
    woptimizer = world_train.make_optimizer(wconfig, wparams)
    wfns = make_functions(wgraphdef, woptimizer, 1.0, wconfig.world.diffusion)
    world_batch_arrays = {"src_rgb": rng.integers(0, 256, (Bw, px, px, 3)).astype(np.uint8),
                          "tgt_latent": rng.normal(size=(Bw, side, side, 2 * channels)).astype(np.float32),
                          "heading_deg": rng.uniform(-180, 180, Bw).astype(np.float32),
                          "range_m": rng.uniform(-132, 132, Bw).astype(np.float32)}

    def world_step(state, batch, step):
        p, o, m = wfns.train_step(state["params"], state["opt_state"], batch, jax.random.fold_in(key, step))
        return {"params": p, "opt_state": o}, m

    dp = sharding.DataParallel(sharding.ParallelConfig(data_axis=devices), Bw)
    out["world_s"] = time_step(dp, {"params": wparams, "opt_state": woptimizer.init(wparams)}, world_step,
                               world_batch_arrays)
    out["world_batch"] = Bw
    return out


def spawn(devices: int, args, simulated: bool) -> dict:
    env = dict(os.environ)
    if simulated:
        env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    done = subprocess.run([sys.executable, __file__, "--child", str(devices), "--batch", str(args.batch),
                           "--world-batch", str(args.world_batch)], env=env, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(done.stderr[-3000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def report(rows: list[dict], title: str) -> None:
    base = rows[0]
    print(title)
    print(f"  {'devices':>7}  {'Stage I samples/s':>18}  {'vs 1':>6}  {'world samples/s':>16}  {'vs 1':>6}")
    for r in rows:
        s1, w = r["stage1_batch"] / r["stage1_s"], r["world_batch"] / r["world_s"]
        print(f"  {r['devices']:>7}  {s1:>18.1f}  {base['stage1_s'] / r['stage1_s']:>5.2f}x  {w:>16.1f}  "
              f"{base['world_s'] / r['world_s']:>5.2f}x")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--world-batch", type=int, default=16)
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.batch, args.world_batch)))
        return
    rows = [spawn(n, args, simulated=True) for n in args.devices]
    report(rows, f"simulated CPU devices on {os.cpu_count()} cores (overhead, not speed-up): Stage I batch "
                 f"{args.batch}, world batch {args.world_batch}")
    probe = subprocess.run([sys.executable, "-c", "import jax; d = jax.devices(); print(d[0].platform, len(d))"],
                           capture_output=True, text=True)
    platform, count = (probe.stdout.split() + ["cpu", "1"])[:2]
    if platform != "cpu":
        counts = sorted({1, int(count)})
        report([spawn(n, args, simulated=False) for n in counts], f"{platform}: {count} device(s)")


if __name__ == "__main__":
    main()
