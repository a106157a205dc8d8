"""Diffusion as pure functions: the noise schedule (a pytree), forward noising, the loss, and DDIM.

The default is Stable Diffusion 1.5's, as the paper: scaled-linear β from 0.00085 to 0.012 over 1,000
steps, ε-prediction. DDIM follows diffusers' `DDIMScheduler` with SD's settings: "leading" timestep
spacing with `steps_offset=1` (981, 961, …, 1 for 50 steps), the final step's previous ᾱ taken as ᾱ₀
(`set_alpha_to_one=False`), and η's noise term added (σ_t = η·sqrt((1 − ᾱ_prev)/(1 − ᾱ_t)·(1 − ᾱ_t/ᾱ_prev))).
The sampler is one `lax.scan`, so it jits, vmaps over candidates and differentiates.

`DiffusionConfig` also offers what a model trained from scratch can choose (SD 2.x's and Lin et al.'s
"Common Diffusion Noise Schedules and Sample Steps are Flawed", 2024): v-prediction; the β rescaled to a
zero terminal SNR, so that training's last step is pure noise as sampling's first is (SD's ᾱ_T = 0.0047
leaks the image's mean into z_T in training, not in sampling); and "trailing" spacing, so that sampling
starts at t = T − 1. In x₀ terms the losses weigh step t by: ε, SNR_t; v, SNR_t + 1 (so plain v gives the
high-noise steps, where the layout and the conditioning are decided, weight ≈ 1 where ε gives ≈ 0); and
min-SNR-γ (Hang et al. 2023, `loss_weights`), min(SNR_t, γ) for either target: it caps the low-noise
steps and, with v, gives up v's weight at high noise (0 at a zero-SNR last step).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

PREDICTION_TYPES = ("epsilon", "v_prediction")
TIMESTEP_SPACINGS = ("leading", "trailing")


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """What the denoiser predicts and the schedule it was trained on (diffusers' names)."""

    prediction_type: str = "epsilon"  # SD 1.5 and the paper; "v_prediction": v = √ᾱ ε − √(1 − ᾱ) z₀
    zero_terminal_snr: bool = False  # rescale β so that ᾱ_{T−1} = 0 (needs v_prediction)
    timestep_spacing: str = "leading"  # DDIM's timesteps: "leading" (SD, with steps_offset 1) or "trailing"
    num_train_steps: int = 1000

    def __post_init__(self):
        from dreamnav_jax.errors import UserError, check_fields

        check_fields(self, type(self).__name__)
        if self.prediction_type not in PREDICTION_TYPES:
            raise UserError(f"DiffusionConfig.prediction_type={self.prediction_type!r} is not one of {PREDICTION_TYPES}")
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise UserError(f"DiffusionConfig.timestep_spacing={self.timestep_spacing!r} is not one of "
                            f"{TIMESTEP_SPACINGS}")
        if self.zero_terminal_snr and self.prediction_type == "epsilon":
            raise UserError("DiffusionConfig.zero_terminal_snr needs prediction_type='v_prediction': at ᾱ = 0 the "
                            "noise is the input itself and ε-prediction says nothing about the image")
        if self.zero_terminal_snr and self.timestep_spacing != "trailing":
            raise UserError("DiffusionConfig.zero_terminal_snr needs timestep_spacing='trailing': sampling must start "
                            "at the last step, the one of pure noise (Lin et al. 2024)")
        if self.num_train_steps < 2:
            raise UserError(f"DiffusionConfig.num_train_steps={self.num_train_steps} must be at least 2")


class Schedule(NamedTuple):
    betas: jax.Array  # (T,)
    alphas_cumprod: jax.Array  # (T,) ᾱ_t


def scaled_linear_schedule(num_steps: int = 1000, beta_start: float = 0.00085, beta_end: float = 0.012) -> Schedule:
    """β_t = (linspace(√β_start, √β_end, T))², computed in float64 (diffusers: float32; they differ below
    1e-7), stored in float32."""
    betas = np.linspace(beta_start ** 0.5, beta_end ** 0.5, num_steps, dtype=np.float64) ** 2
    return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(np.cumprod(1.0 - betas), jnp.float32))


def rescale_zero_terminal_snr(betas: np.ndarray) -> np.ndarray:
    """β with √ᾱ shifted and scaled so that ᾱ_{T−1} = 0 and ᾱ₀ is unchanged (Lin et al. 2024, algorithm 1)."""
    root = np.sqrt(np.cumprod(1.0 - betas))
    first, last = root[0], root[-1]
    alphas_cumprod = ((root - last) * first / (first - last)) ** 2
    alphas = np.concatenate([alphas_cumprod[:1], alphas_cumprod[1:] / alphas_cumprod[:-1]])
    return 1.0 - alphas


def make_schedule(config: DiffusionConfig) -> Schedule:
    """The schedule a config names: SD's scaled-linear β, rescaled to zero terminal SNR on request."""
    if not config.zero_terminal_snr:
        return scaled_linear_schedule(config.num_train_steps)
    betas = np.linspace(0.00085 ** 0.5, 0.012 ** 0.5, config.num_train_steps, dtype=np.float64) ** 2
    betas = rescale_zero_terminal_snr(betas)
    return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(np.cumprod(1.0 - betas), jnp.float32))


def snr(schedule: Schedule, timesteps):
    """SNR_t = ᾱ_t / (1 − ᾱ_t); timesteps (B,) → (B,)."""
    alpha_bar = schedule.alphas_cumprod[timesteps]
    return alpha_bar / (1.0 - alpha_bar)


def loss_weights(schedule: Schedule, timesteps, prediction_type: str, min_snr_gamma: float | None):
    """Per-sample weights of the min-SNR-γ strategy (Hang et al. 2023): the x₀-loss weighted by min(SNR, γ),
    written for the model's target: min(SNR, γ)/SNR for ε, min(SNR, γ)/(SNR + 1) for v. None: all 1 (the
    paper's plain loss). timesteps (B,) → (B,)."""
    if min_snr_gamma is None:
        return jnp.ones(timesteps.shape, jnp.float32)
    ratio = snr(schedule, timesteps)
    clipped = jnp.minimum(ratio, min_snr_gamma)
    return clipped / (ratio + 1.0) if prediction_type == "v_prediction" else clipped / ratio


def _per_sample(values, like):
    """(B,) → (B, 1, 1, …) to broadcast against `like` (B, …)."""
    return values.reshape(values.shape + (1,) * (like.ndim - values.ndim))


def add_noise(schedule: Schedule, z0, noise, timesteps):
    """z_t = √ᾱ_t z₀ + √(1 − ᾱ_t) ε. z0, noise (B, …); timesteps (B,) int in [0, T)."""
    chex.assert_equal_shape([z0, noise])
    alpha_bar = _per_sample(schedule.alphas_cumprod[timesteps], z0)
    return jnp.sqrt(alpha_bar) * z0 + jnp.sqrt(1.0 - alpha_bar) * noise


def training_target(prediction_type: str, schedule: Schedule, z0, noise, timesteps):
    """What the denoiser learns to output at (z₀, ε, t): ε, or v = √ᾱ_t ε − √(1 − ᾱ_t) z₀."""
    if prediction_type == "epsilon":
        return noise
    alpha_bar = _per_sample(schedule.alphas_cumprod[timesteps], z0)
    return jnp.sqrt(alpha_bar) * noise - jnp.sqrt(1.0 - alpha_bar) * z0


def clean_and_noise(prediction_type: str, schedule: Schedule, x, model_output, timesteps):
    """(x̂₀, ε̂) from the denoiser's output at x_t; timesteps a scalar or (B,)."""
    alpha_bar = schedule.alphas_cumprod[timesteps]
    alpha_bar = _per_sample(alpha_bar, x) if jnp.ndim(alpha_bar) else alpha_bar
    if prediction_type == "epsilon":
        return (x - jnp.sqrt(1.0 - alpha_bar) * model_output) / jnp.sqrt(alpha_bar), model_output
    return (jnp.sqrt(alpha_bar) * x - jnp.sqrt(1.0 - alpha_bar) * model_output,
            jnp.sqrt(1.0 - alpha_bar) * x + jnp.sqrt(alpha_bar) * model_output)


def diffusion_loss(predicted, target, weight=None, timestep_weight=None):
    """L_diff: the mean over the batch of ‖target − output‖² / (elements per sample), the per-element MSE
    (the paper's ε-loss when the target is ε).

    weight (B,): per-sample weights (0 for padding), default all 1; the loss is normalised by their sum.
    timestep_weight (B,): a further factor per sample (`loss_weights`) that is not normalised away."""
    chex.assert_equal_shape([predicted, target])
    per_sample = jnp.mean((predicted - target) ** 2, axis=tuple(range(1, target.ndim)))
    if timestep_weight is not None:
        per_sample = per_sample * timestep_weight
    if weight is None:
        return jnp.mean(per_sample)
    total = jnp.sum(weight)
    return jnp.sum(weight * per_sample) / jnp.where(total > 0, total, 1.0)


def ddim_timesteps(num_inference_steps: int, num_train_steps: int = 1000, steps_offset: int = 1,
                   spacing: str = "leading") -> np.ndarray:
    """"leading": (arange(n)·(T // n))[::-1] + offset, e.g. 981, 961, …, 1 for n = 50; "trailing" (no offset):
    round(arange(T, 0, −T/n)) − 1, e.g. 999, 979, …, 19."""
    if not 0 < num_inference_steps <= num_train_steps:
        raise ValueError(f"num_inference_steps={num_inference_steps} must lie in 1..{num_train_steps}")
    if spacing == "trailing":
        # diffusers' np.arange(T, 0, -T/n) can yield n + 1 values by float rounding (e.g. n = 61); this cannot
        return (np.round(num_train_steps - np.arange(num_inference_steps) * num_train_steps / num_inference_steps)
                - 1).astype(np.int32)
    if spacing != "leading":
        raise ValueError(f"spacing={spacing!r} is not one of {TIMESTEP_SPACINGS}")
    ratio = num_train_steps // num_inference_steps
    timesteps = (np.arange(num_inference_steps) * ratio)[::-1].astype(np.int32) + steps_offset
    if timesteps[0] >= num_train_steps:
        raise ValueError(f"{num_inference_steps} steps with steps_offset={steps_offset} reach t={timesteps[0]}, "
                         f"past the schedule's {num_train_steps} steps")
    return timesteps


def ddim_step(schedule: Schedule, x, model_output, t, t_prev, eta, noise, prediction_type: str = "epsilon"):
    """One DDIM update x_t → x_{t_prev}; t_prev < 0 means the last step (ᾱ_prev = ᾱ₀).

    Returns (x_prev, the predicted clean sample x̂₀)."""
    alpha_bar = schedule.alphas_cumprod[t]
    alpha_bar_prev = jnp.where(t_prev >= 0, schedule.alphas_cumprod[jnp.maximum(t_prev, 0)], schedule.alphas_cumprod[0])
    x0, predicted_noise = clean_and_noise(prediction_type, schedule, x, model_output, t)
    variance = (1.0 - alpha_bar_prev) / (1.0 - alpha_bar) * (1.0 - alpha_bar / alpha_bar_prev)
    sigma = eta * jnp.sqrt(variance)
    direction = jnp.sqrt(jnp.maximum(1.0 - alpha_bar_prev - sigma ** 2, 0.0)) * predicted_noise
    return jnp.sqrt(alpha_bar_prev) * x0 + direction + sigma * noise, x0


def ddim_noise(key, num_inference_steps: int, shape) -> jax.Array:
    """The per-step noise `ddim_sample` draws from `key`: (num_inference_steps, *shape) standard normals."""
    return jax.random.normal(key, (num_inference_steps,) + tuple(shape), jnp.float32)


def ddim_sample(predict: Callable, schedule: Schedule, x_T, key, *, num_inference_steps: int = 50,
                eta: float = 0.0, steps_offset: int = 1, spacing: str = "leading",
                prediction_type: str = "epsilon"):
    """DDIM from x_T (the initial noise, any shape) to x₀, as one `lax.scan`.

    predict(x, t) → the denoiser's output (ε̂, or v̂ for "v_prediction") with x like x_T and t a scalar
    int32 timestep. The η-noise of step i is `ddim_noise(key, num_inference_steps, x_T.shape)[i]` (drawn
    even when η = 0, so results are a function of (x_T, key) alone). Returns x₀, shaped like x_T.
    """
    num_train_steps = schedule.alphas_cumprod.shape[0]
    timesteps = ddim_timesteps(num_inference_steps, num_train_steps, steps_offset, spacing)
    ratio = num_train_steps // num_inference_steps  # diffusers' previous timestep, for either spacing
    # (when n does not divide T, t − T // n can miss the next listed step by one, as in diffusers)
    noise = ddim_noise(key, num_inference_steps, x_T.shape)

    def step(x, inputs):
        t, z = inputs
        x_prev, _ = ddim_step(schedule, x, predict(x, t), t, t - ratio, eta, z, prediction_type)
        return x_prev, None

    x0, _ = jax.lax.scan(step, x_T, (jnp.asarray(timesteps), noise))
    return x0
