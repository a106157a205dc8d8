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


ZERO_SNR = diffusion.make_schedule(diffusion.DiffusionConfig(prediction_type="v_prediction", zero_terminal_snr=True,
                                                             timestep_spacing="trailing"))


def test_zero_terminal_snr_schedule():
    alphas = np.asarray(ZERO_SNR.alphas_cumprod, np.float64)
    sd = np.asarray(SCHEDULE.alphas_cumprod, np.float64)
    assert alphas[-1] == 0.0 and sd[-1] > 4e-3  # SD's last step still holds √0.0047 ≈ 7 % of the image
    assert alphas[0] == pytest.approx(sd[0], rel=1e-6)
    assert np.all(np.diff(alphas) < 0)
    np.testing.assert_allclose(np.asarray(ZERO_SNR.alphas_cumprod), np.cumprod(1 - np.asarray(ZERO_SNR.betas, np.float64)),
                               atol=1e-6)
    # Lin et al.: √ᾱ is an affine map of SD's √ᾱ
    root, sd_root = np.sqrt(alphas), np.sqrt(sd)
    np.testing.assert_allclose(root, (sd_root - sd_root[-1]) * sd_root[0] / (sd_root[0] - sd_root[-1]), atol=1e-6)


def test_config_refuses_what_cannot_work():
    with pytest.raises(Exception, match="v_prediction"):
        diffusion.DiffusionConfig(zero_terminal_snr=True)
    with pytest.raises(Exception, match="prediction_type"):
        diffusion.DiffusionConfig(prediction_type="sample")
    with pytest.raises(Exception, match="timestep_spacing"):
        diffusion.DiffusionConfig(timestep_spacing="linspace")
    with pytest.raises(Exception, match="needs timestep_spacing='trailing'"):
        diffusion.DiffusionConfig(prediction_type="v_prediction", zero_terminal_snr=True)


def test_trailing_timesteps_start_at_the_last_step():
    assert diffusion.ddim_timesteps(20, spacing="trailing").tolist() == list(range(999, 0, -50))
    assert diffusion.ddim_timesteps(1, spacing="trailing").tolist() == [999]
    for n in range(1, 1001):  # np.arange(T, 0, -T/n), diffusers' expression, gives n + 1 steps for e.g. n = 61
        steps = diffusion.ddim_timesteps(n, spacing="trailing")
        assert len(steps) == n and steps[0] == 999 and steps[-1] >= 0 and np.all(np.diff(steps) < 0), n


@pytest.mark.parametrize("schedule", [SCHEDULE, ZERO_SNR], ids=["sd", "zero_snr"])
def test_v_target_and_its_inverse(schedule):
    rng = np.random.default_rng(2)
    z0 = jnp.asarray(rng.normal(size=(3, 4, 4, 2)), jnp.float32)
    noise = jnp.asarray(rng.normal(size=z0.shape), jnp.float32)
    t = jnp.array([0, 500, 999])
    x = diffusion.add_noise(schedule, z0, noise, t)
    v = diffusion.training_target("v_prediction", schedule, z0, noise, t)
    a = np.asarray(schedule.alphas_cumprod)[[0, 500, 999]][:, None, None, None]
    np.testing.assert_allclose(np.asarray(v), np.sqrt(a) * np.asarray(noise) - np.sqrt(1 - a) * np.asarray(z0), atol=1e-6)
    clean, eps = diffusion.clean_and_noise("v_prediction", schedule, x, v, t)
    np.testing.assert_allclose(np.asarray(clean), np.asarray(z0), atol=1e-5)  # even at ᾱ = 0: x̂₀ = −v
    np.testing.assert_allclose(np.asarray(eps), np.asarray(noise), atol=1e-5)
    assert diffusion.training_target("epsilon", schedule, z0, noise, t) is noise


def test_min_snr_weights():
    t = jnp.array([0, 100, 500, 999])
    ratio = np.asarray(diffusion.snr(SCHEDULE, t))
    assert ratio[0] > 1000 and ratio[-1] < 0.01
    eps = np.asarray(diffusion.loss_weights(SCHEDULE, t, "epsilon", 5.0))
    np.testing.assert_allclose(eps, np.minimum(ratio, 5.0) / ratio, rtol=1e-5)
    assert eps[0] < 0.01 and eps[-1] == pytest.approx(1.0)  # the nearly clean steps lose their weight
    v = np.asarray(diffusion.loss_weights(ZERO_SNR, t, "v_prediction", 5.0))
    ratio = np.asarray(diffusion.snr(ZERO_SNR, t))
    np.testing.assert_allclose(v, np.minimum(ratio, 5.0) / (ratio + 1), rtol=1e-5)
    assert v[-1] == 0.0  # pure noise: nothing to learn about x₀ from z_t (the hint still has it)
    np.testing.assert_array_equal(np.asarray(diffusion.loss_weights(SCHEDULE, t, "epsilon", None)), 1.0)
    per = jnp.array([1.0, 1.0])
    loss = diffusion.diffusion_loss(per[:, None] + 1.0, per[:, None], jnp.array([1.0, 1.0]), jnp.array([0.5, 0.0]))
    assert float(loss) == pytest.approx(0.25)  # weighted, normalised by the padding weights only


@pytest.mark.parametrize("schedule", [SCHEDULE, ZERO_SNR], ids=["sd", "zero_snr"])
def test_ddim_v_prediction_with_the_true_v_recovers_the_clean_sample(schedule):
    rng = np.random.default_rng(3)
    z0 = jnp.asarray(rng.normal(size=(3, 8)), jnp.float32)
    x_T = jnp.asarray(rng.normal(size=z0.shape), jnp.float32)
    alphas = schedule.alphas_cumprod

    def true_v(x, t):  # the v of x_t given the clean sample
        eps = (x - jnp.sqrt(alphas[t]) * z0) / jnp.sqrt(1.0 - alphas[t])
        return jnp.sqrt(alphas[t]) * eps - jnp.sqrt(1.0 - alphas[t]) * z0

    def sample(prediction_type):
        return np.asarray(diffusion.ddim_sample(true_v, schedule, x_T, jax.random.key(0), num_inference_steps=20,
                                                spacing="trailing", prediction_type=prediction_type))

    got = sample("v_prediction")
    # from t = 999 (ᾱ = 0 in the zero-SNR schedule: x̂₀ = −v = z0 exactly) down the DDIM line to ᾱ₀
    assert np.abs(got - np.asarray(z0)).max() < 0.1
    if schedule is SCHEDULE:  # the same outputs read as ε̂ land elsewhere: the parameterisation is honoured
        assert np.abs(sample("epsilon") - got).max() > 0.5
