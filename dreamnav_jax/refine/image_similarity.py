"""How close one image is to another: PSNR, SSIM and pixel MSE, as pure JAX functions of batches.

Images are float in [−1, 1] (B, H, W, 3), the range the networks see. PSNR is over that range (peak-to-peak
2); SSIM is Wang et al.'s, with an 11×11 Gaussian window (σ 1.5) on the grey image, the constants for
[0, 1] data; both are per image (B,).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


@jax.jit
def mse(a, b):
    """Per-image mean squared error (B,): the paper's refinement score, in [−1, 1] units."""
    chex.assert_equal_shape([a, b])
    return jnp.mean((a - b) ** 2, axis=tuple(range(1, a.ndim)))


@jax.jit
def psnr_db(a, b):
    """Per-image PSNR (B,) in dB, the peak being the [−1, 1] range's 2."""
    return 10.0 * jnp.log10(4.0 / jnp.maximum(mse(a, b), 1e-10))


def _gaussian_window(size: int = 11, sigma: float = 1.5):
    x = jnp.arange(size, dtype=jnp.float32) - (size - 1) / 2
    g = jnp.exp(-x ** 2 / (2 * sigma ** 2))
    return g / jnp.sum(g)


@jax.jit
def ssim(a, b):
    """Per-image SSIM (B,) of the grey images, mapped to [0, 1] first; 'valid' windows only."""
    chex.assert_equal_shape([a, b])
    chex.assert_rank(a, 4)
    grey = lambda x: jnp.mean((x + 1.0) / 2.0, axis=-1, keepdims=True)  # noqa: E731
    x, y = grey(a), grey(b)
    g = _gaussian_window()
    kernel = (g[:, None] * g[None, :])[:, :, None, None]  # (11, 11, 1, 1), HWIO

    def blur(z):
        return jax.lax.conv_general_dilated(z, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    mu_x, mu_y = blur(x), blur(y)
    var_x, var_y = blur(x * x) - mu_x ** 2, blur(y * y) - mu_y ** 2
    cov = blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (var_x + var_y + c2))
    return jnp.mean(s, axis=(1, 2, 3))


def blurred_copy(images, factor: int):
    """The images averaged over factor×factor blocks and scaled back up (bilinear): what a latent grid of
    that factor could carry with no learning. (B, H, W, C) → same."""
    b, h, w, c = images.shape
    small = images.reshape(b, h // factor, factor, w // factor, factor, c).mean(axis=(2, 4))
    return jax.image.resize(small, images.shape, "bilinear")
