"""Image fidelity measures: PSNR on the [−1, 1] range, SSIM, and the blurred-copy floor."""

import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.refine import fidelity


def test_psnr_mse_and_ssim_values():
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.uniform(-1, 1, (2, 24, 24, 3)), jnp.float32)
    assert float(fidelity.mse(a, a + 0.1)[0]) == pytest.approx(0.01, rel=1e-4)
    assert float(fidelity.psnr_db(a, a + 0.1)[0]) == pytest.approx(10 * np.log10(4 / 0.01), rel=1e-4)
    np.testing.assert_allclose(np.asarray(fidelity.ssim(a, a)), 1.0, atol=1e-5)
    noisy = a + jnp.asarray(rng.normal(0, 0.3, a.shape), jnp.float32)
    assert float(fidelity.ssim(a, noisy)[0]) < 0.9
    assert float(fidelity.ssim(a, -a)[0]) < 0.0  # structure inverted


def test_blurred_copy_keeps_block_means():
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.uniform(-1, 1, (1, 16, 16, 3)), jnp.float32)
    blurred = fidelity.blurred_copy(a, 4)
    assert blurred.shape == a.shape
    flat = jnp.full_like(a, 0.25)
    np.testing.assert_allclose(np.asarray(fidelity.blurred_copy(flat, 4)), 0.25, atol=1e-6)
    assert float(fidelity.psnr_db(blurred, a)[0]) < 40.0
