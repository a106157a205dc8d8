"""Diffusion as pure functions: the noise schedule (a pytree), forward noising, the ε-loss, and DDIM.

The schedule is Stable Diffusion's: scaled-linear β from 0.00085 to 0.012 over 1,000 steps, ε-prediction.
DDIM follows diffusers' `DDIMScheduler` with SD's settings: "leading" timestep spacing with
`steps_offset=1` (981, 961, …, 1 for 50 steps), the final step's previous ᾱ taken as ᾱ₀
(`set_alpha_to_one=False`), and η's noise term added (σ_t = η·sqrt((1 − ᾱ_prev)/(1 − ᾱ_t)·(1 − ᾱ_t/ᾱ_prev))).
The sampler is one `lax.scan`, so it jits, vmaps over candidates and differentiates.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np


class Schedule(NamedTuple):
    betas: jax.Array  # (T,)
    alphas_cumprod: jax.Array  # (T,) ᾱ_t


def scaled_linear_schedule(num_steps: int = 1000, beta_start: float = 0.00085, beta_end: float = 0.012) -> Schedule:
    """β_t = (linspace(√β_start, √β_end, T))², computed in float64 (diffusers: float32; they differ below
    1e-7), stored in float32."""
    betas = np.linspace(beta_start ** 0.5, beta_end ** 0.5, num_steps, dtype=np.float64) ** 2
    return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(np.cumprod(1.0 - betas), jnp.float32))


def _per_sample(values, like):
    """(B,) → (B, 1, 1, …) to broadcast against `like` (B, …)."""
    return values.reshape(values.shape + (1,) * (like.ndim - values.ndim))


def add_noise(schedule: Schedule, z0, noise, timesteps):
    """z_t = √ᾱ_t z₀ + √(1 − ᾱ_t) ε. z0, noise (B, …); timesteps (B,) int in [0, T)."""
    chex.assert_equal_shape([z0, noise])
    alpha_bar = _per_sample(schedule.alphas_cumprod[timesteps], z0)
    return jnp.sqrt(alpha_bar) * z0 + jnp.sqrt(1.0 - alpha_bar) * noise


def diffusion_loss(predicted_noise, noise, weight=None):
    """L_diff: the mean over the batch of ‖ε − ε_θ‖² / (elements per sample), i.e. the per-element MSE.

    weight (B,): per-sample weights (0 for padding), default all 1."""
    chex.assert_equal_shape([predicted_noise, noise])
    per_sample = jnp.mean((predicted_noise - noise) ** 2, axis=tuple(range(1, noise.ndim)))
    if weight is None:
        return jnp.mean(per_sample)
    total = jnp.sum(weight)
    return jnp.sum(weight * per_sample) / jnp.where(total > 0, total, 1.0)


def ddim_timesteps(num_inference_steps: int, num_train_steps: int = 1000, steps_offset: int = 1) -> np.ndarray:
    """The "leading" spacing: (arange(n)·(T // n))[::-1] + offset, e.g. 981, 961, …, 1 for n = 50."""
    if not 0 < num_inference_steps <= num_train_steps:
        raise ValueError(f"num_inference_steps={num_inference_steps} must lie in 1..{num_train_steps}")
    ratio = num_train_steps // num_inference_steps
    timesteps = (np.arange(num_inference_steps) * ratio)[::-1].astype(np.int32) + steps_offset
    if timesteps[0] >= num_train_steps:
        raise ValueError(f"{num_inference_steps} steps with steps_offset={steps_offset} reach t={timesteps[0]}, "
                         f"past the schedule's {num_train_steps} steps")
    return timesteps


def ddim_step(schedule: Schedule, x, predicted_noise, t, t_prev, eta, noise):
    """One DDIM update x_t → x_{t_prev}; t_prev < 0 means the last step (ᾱ_prev = ᾱ₀).

    Returns (x_prev, the predicted clean sample x̂₀)."""
    alpha_bar = schedule.alphas_cumprod[t]
    alpha_bar_prev = jnp.where(t_prev >= 0, schedule.alphas_cumprod[jnp.maximum(t_prev, 0)], schedule.alphas_cumprod[0])
    x0 = (x - jnp.sqrt(1.0 - alpha_bar) * predicted_noise) / jnp.sqrt(alpha_bar)
    variance = (1.0 - alpha_bar_prev) / (1.0 - alpha_bar) * (1.0 - alpha_bar / alpha_bar_prev)
    sigma = eta * jnp.sqrt(variance)
    direction = jnp.sqrt(jnp.maximum(1.0 - alpha_bar_prev - sigma ** 2, 0.0)) * predicted_noise
    return jnp.sqrt(alpha_bar_prev) * x0 + direction + sigma * noise, x0


def ddim_noise(key, num_inference_steps: int, shape) -> jax.Array:
    """The per-step noise `ddim_sample` draws from `key`: (num_inference_steps, *shape) standard normals."""
    return jax.random.normal(key, (num_inference_steps,) + tuple(shape), jnp.float32)


def ddim_sample(predict_noise: Callable, schedule: Schedule, x_T, key, *, num_inference_steps: int = 50,
                eta: float = 0.0, num_train_steps: int = 1000, steps_offset: int = 1):
    """DDIM from x_T (the initial noise, any shape) to x₀, as one `lax.scan`.

    predict_noise(x, t) → ε̂ with x like x_T and t a scalar int32 timestep. The η-noise of step i is
    `ddim_noise(key, num_inference_steps, x_T.shape)[i]` (drawn even when η = 0, so results are a
    function of (x_T, key) alone). Returns x₀, shaped like x_T.
    """
    timesteps = ddim_timesteps(num_inference_steps, num_train_steps, steps_offset)
    ratio = num_train_steps // num_inference_steps
    noise = ddim_noise(key, num_inference_steps, x_T.shape)

    def step(x, inputs):
        t, z = inputs
        x_prev, _ = ddim_step(schedule, x, predict_noise(x, t), t, t - ratio, eta, z)
        return x_prev, None

    x0, _ = jax.lax.scan(step, x_T, (jnp.asarray(timesteps), noise))
    return x0
