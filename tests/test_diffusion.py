"""The noise schedule, forward noising, the ε-loss and DDIM, against diffusers' formulas."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.refine import diffusion

from oracles import ddim_reference

SCHEDULE = diffusion.scaled_linear_schedule()


def test_schedule_is_sd_scaled_linear():
    betas = np.asarray(SCHEDULE.betas)
    assert betas.shape == (1000,)
    np.testing.assert_allclose([betas[0], betas[-1]], [0.00085, 0.012], rtol=1e-6)
    np.testing.assert_allclose(np.sqrt(betas), np.linspace(np.sqrt(0.00085), np.sqrt(0.012), 1000), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(SCHEDULE.alphas_cumprod), np.cumprod(1 - betas.astype(np.float64)), rtol=1e-5)


def test_leading_timesteps_with_offset():
    steps = diffusion.ddim_timesteps(50)
    assert steps[0] == 981 and steps[-1] == 1 and len(steps) == 50 and np.all(np.diff(steps) == -20)
    assert diffusion.ddim_timesteps(10).tolist() == [901, 801, 701, 601, 501, 401, 301, 201, 101, 1]
    with pytest.raises(ValueError):
        diffusion.ddim_timesteps(0)
    with pytest.raises(ValueError, match="past the schedule"):
        diffusion.ddim_timesteps(1000)  # 999 + the offset 1 = 1000: no such timestep


def test_add_noise_and_loss():
    z0 = jnp.ones((2, 4, 4, 3))
    noise = -jnp.ones((2, 4, 4, 3))
    t = jnp.array([0, 999])
    zt = np.asarray(diffusion.add_noise(SCHEDULE, z0, noise, t))
    a = np.asarray(SCHEDULE.alphas_cumprod)[[0, 999]]
    np.testing.assert_allclose(zt[:, 0, 0, 0], np.sqrt(a) - np.sqrt(1 - a), rtol=1e-5)
    assert float(diffusion.diffusion_loss(noise, noise)) == 0.0
    assert float(diffusion.diffusion_loss(noise + 1.0, noise)) == pytest.approx(1.0)
    weighted = diffusion.diffusion_loss(noise + jnp.array([1.0, 3.0])[:, None, None, None], noise, jnp.array([1.0, 0.0]))
    assert float(weighted) == pytest.approx(1.0)  # the padded sample's error does not count


def oracle(z0):
    """The true noise of x_t given the clean sample: what a perfect ε-network predicts."""
    alphas = SCHEDULE.alphas_cumprod
    return lambda x, t: (x - jnp.sqrt(alphas[t]) * z0) / jnp.sqrt(1.0 - alphas[t])


@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_ddim_matches_the_reference_scheduler(eta):
    rng = np.random.default_rng(0)
    z0 = jnp.asarray(rng.normal(size=(2, 4, 4, 3)), jnp.float32)
    x_T = jnp.asarray(rng.normal(size=z0.shape), jnp.float32)
    key = jax.random.key(7)
    sample = jax.jit(lambda x, k: diffusion.ddim_sample(oracle(z0), SCHEDULE, x, k, num_inference_steps=20,
                                                        eta=eta))
    got = np.asarray(sample(x_T, key))
    noise = np.asarray(diffusion.ddim_noise(key, 20, x_T.shape))
    z0_np = np.asarray(z0, np.float64)
    alphas = np.asarray(SCHEDULE.alphas_cumprod, np.float64)
    want = ddim_reference(lambda x, t: (x - np.sqrt(alphas[t]) * z0_np) / np.sqrt(1 - alphas[t]), alphas, x_T, noise,
                          num_inference_steps=20, eta=eta)
    np.testing.assert_allclose(got, want, atol=2e-4)


def test_ddim_with_the_true_noise_recovers_the_clean_sample():
    rng = np.random.default_rng(1)
    z0 = jnp.asarray(rng.normal(size=(3, 8)), jnp.float32)
    x_T = jnp.asarray(rng.normal(size=z0.shape), jnp.float32)
    deterministic = np.asarray(diffusion.ddim_sample(oracle(z0), SCHEDULE, x_T, jax.random.key(0),
                                                     num_inference_steps=50, eta=0.0))
    # η = 0 with a perfect ε̂ stays on the line through z0 and x_T; the last step lands at ᾱ₀ (not 1)
    a0, aT = float(SCHEDULE.alphas_cumprod[0]), float(SCHEDULE.alphas_cumprod[981])
    eps = (np.asarray(x_T) - np.sqrt(aT) * np.asarray(z0)) / np.sqrt(1 - aT)
    np.testing.assert_allclose(deterministic, np.sqrt(a0) * np.asarray(z0) + np.sqrt(1 - a0) * eps, atol=1e-4)
    assert np.abs(deterministic - np.asarray(z0)).max() < 0.15
    stochastic = np.asarray(diffusion.ddim_sample(oracle(z0), SCHEDULE, x_T, jax.random.key(0),
                                                  num_inference_steps=50, eta=1.0))
    assert np.abs(stochastic - np.asarray(z0)).max() < 0.15  # the true ε̂ still recovers z0 ...
    assert np.abs(stochastic - deterministic).max() > 1e-3  # ... by another path: η's noise is added
    again = np.asarray(diffusion.ddim_sample(oracle(z0), SCHEDULE, x_T, jax.random.key(0), num_inference_steps=50,
                                             eta=1.0))
    np.testing.assert_array_equal(stochastic, again)  # a function of (x_T, key)
