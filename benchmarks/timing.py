"""What the benchmarks share: best-of-n wall time, and this machine's float32 matrix-multiply peak."""

import time

import jax
import jax.numpy as jnp
import numpy as np


def best_of(fn, repeats=3):
    """The least wall time of `repeats` calls of fn(), seconds (the least-disturbed run on a shared machine)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def matmul_peak_flops(n: int = 2048) -> float:
    """FLOP/s of a jitted float32 n×n matrix product: the reference the benchmarks' shares are of."""
    a = jnp.asarray(np.random.default_rng(0).normal(size=(n, n)), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    mm(a).block_until_ready()
    return 2 * n ** 3 / best_of(lambda: mm(a).block_until_ready())
