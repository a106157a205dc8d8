"""The float32 error model behind the suite's tolerances, where a test compares two computation paths.

Two paths that compute the same float32 function (jit against eager, vmapped against a loop, one program against
another) agree only up to their rounding: XLA fuses, vectorises and reorders by the CPU, and the LAPACK and BLAS
kernels it calls (jnp.linalg.inv runs scipy's OpenBLAS, whose kernels are picked by the CPU at run time) round in
their own order. A tolerance is therefore derived from the computation, never from what one machine printed:

- elementwise work: a few units of float32's machine epsilon (EPS32 = 2⁻²³) at the values' scale;
- the protocol's warp (`pairuav.warp.warp_image`): its sample coordinates carry a float32 error of at most
  `WARP_COORD_EPS` · EPS32 · size_px pixels per path (a homography, a 3×3 inverse and a division; measured at
  6–8 against a float64 ray cast over 64 random actions at 8–256 px, and checked on every machine by
  `test_warp.test_the_warps_float32_coordinates_stay_within_the_error_the_tolerances_assume`); bilinear
  sampling turns a coordinate error δ into a value error of at most `steepest_step · (|δx| + |δy|)`, where
  `steepest_step` is the largest difference between neighbouring pixels. `warp_atol` puts these together;
- a network computed by two programs (another fusion, another order of summation): `network_atol`, the standard
  worst-case estimate of depth × fan-in × EPS32 at the output's scale;
- training with Adam on one device against several, or one process against two: `adam_atol` for any parameter,
  `bulk_atol` for 99.9 % of them;
- a pick (an argmin) compared exactly between two paths only where the winner leads clearly: `assert_same_pick`.

`make test-numerics` runs the suite as another machine would compute it (tools/tolerance_margins.py reports how
close each comparison came to its tolerance).
"""

from __future__ import annotations

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)  # 2^-23: one unit in the last place at 1.0
WARP_COORD_EPS = 16.0  # the bound per path, in EPS32 · size_px: twice the worst measured (7.8 at 16 px)


def steepest_step(image) -> float:
    """The largest absolute difference between horizontally or vertically neighbouring pixels of an image
    (…, H, W, C): the bilinear sampler's Lipschitz constant per pixel of coordinate."""
    image = np.asarray(image, np.float64)
    across = np.abs(np.diff(image, axis=-2)).max(initial=0.0)
    down = np.abs(np.diff(image, axis=-3)).max(initial=0.0)
    return float(max(across, down))


def warp_atol(image, *, paths: int = 2) -> float:
    """How far `paths` float32 evaluations of the warp of `image` (…, H, H, C) may lie apart, pixel for pixel: each
    path's coordinates are off by at most WARP_COORD_EPS·EPS32·H pixels in x and in y, which moves a bilinear sample
    by at most steepest_step·(δx + δy); the interpolation itself rounds at most 4 EPS32 of the largest value (three
    products and sums per axis, under one ulp each at the image's scale). `paths`: 2 for the difference of two
    float32 paths, 1 for one path against an exact reference."""
    image = np.asarray(image)
    size_px = image.shape[-2]
    coordinate_px = WARP_COORD_EPS * EPS32 * size_px
    per_path = steepest_step(image) * 2 * coordinate_px + 4 * EPS32 * float(np.abs(image).max(initial=0.0))
    return paths * per_path


def network_atol(output, params) -> float:
    """How far two float32 programs computing one network may lie apart, at the scale of its `output`: each dense or
    convolution kernel's sum of `fan_in` products rounds by at most fan_in·EPS32 of its terms' scale (the standard
    γ_n bound), and the errors of the network's kernels add (their count bounds the depth of any path; the
    normalisations keep each layer's scale near the output's). params: the network's parameter pytree."""
    import jax

    kernels = [np.shape(leaf) for leaf in jax.tree.leaves(params) if np.ndim(leaf) >= 2]
    depth = len(kernels)
    fan_in = max(int(np.prod(shape[:-1])) for shape in kernels)
    return depth * fan_in * EPS32 * float(np.abs(np.asarray(output)).max())


def assert_same_pick(scores, other_scores, pick, other_pick, *, rtol: float, atol: float) -> None:
    """Two paths' picks (argmin of their scores (K,)) are equal, and that equality is sound: the best score leads
    the runner-up by more than twice the scores' tolerance, so float32 rounding cannot swap them on any machine."""
    scores = np.asarray(scores, np.float64)
    best, runner_up = np.sort(scores)[:2]
    tolerance = atol + rtol * abs(best)
    assert runner_up - best > 2 * tolerance, (
        f"the best two scores {best:.6g} and {runner_up:.6g} lie within twice the tolerance {tolerance:.3g}: "
        "rounding may swap the pick; choose inputs with a clear winner")
    assert int(np.asarray(pick)) == int(np.argmin(scores)) == int(np.argmin(np.asarray(other_scores)))
    assert int(np.asarray(other_pick)) == int(np.argmin(np.asarray(other_scores)))


def adam_atol(learning_rate: float, steps: int) -> float:
    """How far one parameter may lie apart after `steps` steps of Adam in two runs that differ only in rounding (one
    device against several, one process against two: the gradients' sums round in another order). Adam divides
    each component's gradient by its own running scale, so a component whose gradient is within rounding of zero
    may take a step of up to ±lr in one run and not in the other (in its first steps a normalised step is at most
    about 1): 2·steps·lr at most. Every other component differs by lr times its gradient's relative rounding, so
    the bulk is checked apart (`bulk_atol`)."""
    return 2.0 * steps * learning_rate


def bulk_atol(learning_rate: float, steps: int) -> float:
    """What 99.9 % of the parameters of two such runs may differ by: lr·steps times 1e-3, a relative rounding of
    the gradients far above float32's (1e-7 of the terms, 1e-4 after the cancellation of a batch's sum) and far
    below a real difference (a run that skipped the all-reduce moves most parameters by a whole step, lr)."""
    return 1e-3 * steps * learning_rate
