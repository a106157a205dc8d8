"""The denoising scorer's cost at the demo's geometry-aware world model's sizes (random weights: speed does not
depend on them), as ratios in one run.

    .venv/bin/python benchmarks/denoise_speed.py [--config experiments/synth_world_warp.py] [--pairs 8] [--labels 27]

1. One condition per candidate: each candidate's condition (the pose tokens, the warp and its mask, the ControlNet
   hint block's features) computed once and read at each of the draws (`WorldModel.condition` + `predict`, what
   `refine` does), against the model called with the condition repeated for every draw (`WorldModel.__call__`,
   which recomputes the hint block and the warp at each draw). Both in one compiled function each, `--pairs` pairs ×
   `--labels` candidates × 8 draws, both directions.
2. glibc's huge pages for malloc (`GLIBC_TUNABLES=glibc.malloc.hugetlb=1`, which the Makefile exports): part 1's
   first function in a child process with and without it, alternately, twice each (the machine is shared), with
   the child's wall seconds and page faults. glibc reads the tunable when a process starts, so only a child can
   compare it.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

DRAWS = 8
TUNABLE = "glibc.malloc.hugetlb=1"


def functions(config_path: str, pairs: int, labels: int):
    """(condition once, condition per draw, their arguments): jitted (model state, latents, timesteps, actions,
    hints) → outputs (pairs · labels · 2 · DRAWS, h, w, C)."""
    from dreamnav_jax.config import load_experiment
    from dreamnav_jax.refine import train as world_train

    # a geometry-aware model warps with the cameras' field of view, which a run fits on its data: the demo's world's
    config = load_experiment(config_path, overrides=("world.warp_hfov_deg=54.0",))
    graphdef, state = world_train.build(config)
    side = config.image_px // config.world.controlnet.hint_downsample_factor
    rng = np.random.default_rng(0)
    k = pairs * labels * 2  # both directions: the inverse action with the target as the hint
    actions = jnp.asarray(np.stack([rng.uniform(-170, 170, k), rng.uniform(-120, 120, k)], 1), jnp.float32)
    hints = jnp.asarray(rng.uniform(0, 1, (k, config.image_px, config.image_px, 3)), jnp.float32)
    latents = jnp.asarray(rng.normal(size=(k, DRAWS, side, side, config.world.unet.in_channels)), jnp.float32)
    timesteps = jnp.asarray(np.tile(np.linspace(0, 999, DRAWS).astype(np.int32), (k, 1)))

    def once(m, z, t, action, hint):  # one candidate: (DRAWS, h, w, C)
        return m.predict(z, t, m.condition(action[None, 0], action[None, 1], hint[None]).repeated(DRAWS))

    def per_draw(m, z, t, action, hint):
        return m(z, t, jnp.full((DRAWS,), action[0]), jnp.full((DRAWS,), action[1]),
                 jnp.broadcast_to(hint, (DRAWS,) + hint.shape))

    def batched(one):
        return jax.jit(lambda s, *a: jax.vmap(lambda *x: one(nnx.merge(graphdef, s), *x))(*a))

    return batched(once), batched(per_draw), (state, latents, timesteps, actions, hints)


def timed(fn, args, repeats: int) -> float:
    """Least wall seconds of `repeats` calls, after one untimed call (the compile)."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - started)
    return best


def child(args) -> None:
    once, _, fn_args = functions(args.config, args.pairs, args.labels)
    jax.block_until_ready(once(*fn_args))
    before, started = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(args.repeats):
        jax.block_until_ready(once(*fn_args))
    after = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"seconds": (time.perf_counter() - started) / args.repeats,
                      "page_faults": (after.ru_minflt - before.ru_minflt) / args.repeats,
                      "system_seconds": (after.ru_stime - before.ru_stime) / args.repeats}))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="experiments/synth_world_warp.py")
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--labels", type=int, default=27)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args)

    items = args.pairs * args.labels * 2
    print(f"{args.config}: {args.pairs} pairs x {args.labels} labels x 2 directions x {DRAWS} draws "
          f"({items * DRAWS} network evaluations a call)")
    once, per_draw, fn_args = functions(args.config, args.pairs, args.labels)
    a, b = np.asarray(once(*fn_args)), np.asarray(per_draw(*fn_args))
    t_once, t_per_draw = timed(once, fn_args, args.repeats), timed(per_draw, fn_args, args.repeats)
    print(f"1. condition once per candidate {t_once:.2f} s, per draw {t_per_draw:.2f} s: "
          f"{t_per_draw / t_once:.2f}x (outputs apart by at most {np.abs(a - b).max():.1e})")

    command = [sys.executable, __file__, "--child", "--config", args.config, "--pairs", str(args.pairs),
               "--labels", str(args.labels), "--repeats", str(args.repeats)]
    runs: dict[str, list] = {"off": [], "on": []}
    for _ in range(2):
        for setting in ("off", "on"):
            env = {**os.environ, "GLIBC_TUNABLES": TUNABLE if setting == "on" else ""}
            out = subprocess.run(command, env=env, capture_output=True, text=True, check=True).stdout
            runs[setting].append(json.loads(out.strip().splitlines()[-1]))
    best = {s: min(runs[s], key=lambda r: r["seconds"]) for s in runs}
    for setting, label in (("off", "without"), ("on", f"with {TUNABLE}")):
        r = best[setting]
        print(f"2. {label}: {r['seconds']:.2f} s a call, {r['page_faults']:,.0f} page faults, "
              f"{r['system_seconds']:.2f} s of system time")
    print(f"   huge pages: {best['off']['seconds'] / best['on']['seconds']:.2f}x")


if __name__ == "__main__":
    main()
