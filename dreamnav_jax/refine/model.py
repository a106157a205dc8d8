"""Stage II's world model: UNet + ControlNet + pose encoder (+ LoRA), one NNX module, one params pytree.

Given a noisy target latent z_t, its timestep t, the source image S as the ControlNet hint and a candidate
action p = (heading_deg, range_m) as pose tokens, it predicts the noise: ε_θ(z_t, t, H_φ(S), E_p(p)).
The pose tokens reach both the UNet's and the ControlNet's cross-attention.

Past the paper, the network can see the source warped to the candidate's pose (`pairuav.warp`, the protocol's
ground-plane homography) pixel-aligned with its output: `WorldConfig.concat` puts it (and its validity mask) beside
the noisy latent, folded onto the latent grid (space-to-depth), as InstructPix2Pix and Zero-1-to-3 concatenate
their conditions; `WorldConfig.hint` gives the ControlNet the warped source instead of the source (a hint aligned
with the output, which is what a ControlNet assumes); `WorldConfig.composite` keeps the warp where it is valid in
the imagined view (warp and inpaint). The paper's build is hint="source", concat="none", no composite. Every
build keeps the pose tokens, and the call takes the same arguments: the warp is computed inside, from the source
and the candidate's pose, so `refine`, DDIM and training need no change. The call is `condition` (the pose tokens,
the warp, the hint block's features: what does not depend on the noisy latent) then `predict`; the scorers, which
read one condition at many timesteps, call the two themselves and compute the condition once.

Training has two phases (`PHASES`): "pretrain" trains everything (standing in for the pretrained
generative prior that cannot be downloaded here); "finetune" is the paper's: LoRA adapters are added to
the ControlNet and the UNet's up blocks, and only the pose encoder, the LoRA adapters, the hint block
and the zero convs train (`TRAINABLE`, path rules for `optim.make_optimizer`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import nnx

from dreamnav_jax import optim
from dreamnav_jax.config import derive
from dreamnav_jax.data.images import to_unit_interval
from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.models.controlnet import ControlNet, ControlNetConfig
from dreamnav_jax.models.lora import LORA_PARAM_PATTERN, LoRAConfig, add_lora
from dreamnav_jax.models.pose_encoder import PoseEncoder, PoseEncoderConfig
from dreamnav_jax.models.unet import UNet, UNetConfig
from dreamnav_jax.models.vae import sample_posterior
from dreamnav_jax.pairuav import geometry, warp
from dreamnav_jax.refine import diffusion
from dreamnav_jax.refine.rgb_loss import rgb_pose_loss

PHASES = ("pretrain", "finetune")
HINTS = ("source", "warp")  # what the ControlNet's hint block sees
CONCATS = ("none", "source", "warp")  # what is concatenated with the noisy latent
# the parameters each phase trains (regexes over parameter paths); None: all of them
TRAINABLE = {
    "pretrain": None,
    "finetune": (r"pose_encoder/.*", r"controlnet/controlnet_cond_embedding/.*",
                 r"controlnet/controlnet_(down_blocks_\d+|mid_block)/.*", LORA_PARAM_PATTERN),
}


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    unet: UNetConfig = UNetConfig()
    controlnet: ControlNetConfig = ControlNetConfig()
    pose: PoseEncoderConfig = PoseEncoderConfig()
    lora: LoRAConfig = LoRAConfig()
    diffusion: diffusion.DiffusionConfig = diffusion.DiffusionConfig()  # what the UNet's output means
    phase: str = "pretrain"
    hint: str = "source"  # the paper's; "warp": the source warped to the candidate's pose
    concat: str = "none"  # the paper's; "source" or "warp" (+ its validity mask) beside the noisy latent
    # the cameras' field of view the warp assumes; None: the one fitted on the data root's training split
    # (`coarse.fov.with_fitted_camera`, which training, refine-eval, servo and eval-world apply and the run records)
    warp_hfov_deg: float | None = None
    # warp-and-inpaint: the imagined view keeps the source's warp where it is valid and shows the decoded view only
    # where the warp has nothing (refine.inference.imagine_views); the latent model then cannot blur what the warp
    # already has sharp, and imagines what the source never saw
    composite: bool = False
    # classifier-free guidance of the imagined view (refine.inference.imagine_views): the output is
    # uncond + scale · (cond − uncond), uncond the model with every condition dropped (`WorldModel(..., keep=0)`);
    # 1 is the conditional model alone. Meaningful for a model trained with WorldTrainConfig.condition_dropout > 0
    guidance_scale: float = 1.0

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        if self.phase not in PHASES:
            raise UserError(f"WorldConfig.phase={self.phase!r} is not one of {PHASES}")
        if self.hint not in HINTS:
            raise UserError(f"WorldConfig.hint={self.hint!r} is not one of {HINTS}")
        if self.concat not in CONCATS:
            raise UserError(f"WorldConfig.concat={self.concat!r} is not one of {CONCATS}")
        if self.warp_hfov_deg is not None:
            warp.check_hfov(self.warp_hfov_deg, "WorldConfig.warp_hfov_deg")
        if not 0.0 <= self.guidance_scale <= 20.0:
            raise UserError(f"WorldConfig.guidance_scale={self.guidance_scale!r} must lie in [0, 20] (1: no guidance)")

    @property
    def uses_warp(self) -> bool:
        return self.hint == "warp" or self.concat == "warp"

    @property
    def concat_channels(self) -> int:
        """Channels the concatenated condition adds to the UNet's input: 3 (RGB) + 1 (mask, for the warp) per pixel,
        folded f × f onto the latent grid (f the hint block's factor, the VAE's)."""
        per_pixel = {"none": 0, "source": 3, "warp": 4}[self.concat]
        return per_pixel * self.controlnet.hint_downsample_factor ** 2


def space_to_depth(images, factor: int):
    """(B, H, W, C) → (B, H/f, W/f, f·f·C): each f × f block of pixels as channels of one latent cell."""
    b, h, w, c = images.shape
    blocks = images.reshape(b, h // factor, factor, w // factor, factor, c)
    return blocks.transpose(0, 1, 3, 2, 4, 5).reshape(b, h // factor, w // factor, factor * factor * c)


def warped_condition(hint, heading_deg, range_m, hfov_deg: float):
    """The source (B, H, W, 3) in [0, 1] warped to each candidate's pose from the estimated source distance
    (`pairuav.warp.warp_to_action`): (warped (B, H, W, 3) in [0, 1], validity (B, H, W, 1))."""
    warped, valid = jax.vmap(lambda image, h, r: warp.warp_to_action(image, h, r, hfov_deg=hfov_deg))(
        hint, heading_deg, range_m)
    return warped, valid[..., None]


class WorldModel(nnx.Module):
    """ε_θ (or v_θ, by `config.diffusion.prediction_type`): (latents (B, h, w, C), timesteps (B,), heading_deg (B,), range_m (B,), hint (B, h·f, w·f, 3)) → (B, h, w, C).

    The hint is the source image in [0, 1] (`data.images.to_unit_interval`), as diffusers' ControlNets take it."""

    def __init__(self, config: WorldConfig, rngs: nnx.Rngs, *, lora: bool | None = None):
        """`lora`: add the adapters (default: when the phase is "finetune")."""
        if config.uses_warp and config.warp_hfov_deg is None:
            raise UserError("WorldConfig.warp_hfov_deg is None: a world model that warps the source needs the cameras' "
                            "field of view (coarse.fov.with_fitted_camera fills it from the training split's fit)")
        self.config = config
        unet_config = config.unet
        if config.concat_channels:
            unet_config = dataclasses.replace(unet_config, in_channels=unet_config.in_channels + config.concat_channels)
        self.unet = UNet(unet_config, rngs)
        self.controlnet = ControlNet.from_unet(self.unet, config.controlnet, rngs)
        self.pose_encoder = PoseEncoder(derive(config.pose, "WorldConfig.pose",
                                               token_dim=config.unet.cross_attention_dim), rngs)
        with_lora = config.phase == "finetune" if lora is None else lora
        self.lora_layers = tuple(add_lora(self, config.lora, rngs)) if with_lora else ()

    def __call__(self, latents, timesteps, heading_deg, range_m, hint, keep=None):
        """`keep` (B,) 1 or 0 (default all 1): 0 drops every condition of that example (the hint, the warp and its
        mask, the pose tokens: all zeros), the unconditional model of classifier-free guidance."""
        chex.assert_equal_shape([timesteps, heading_deg, range_m])
        self.controlnet.check_hint(latents, hint)
        return self.predict(latents, timesteps, self.condition(heading_deg, range_m, hint, keep))

    def condition(self, heading_deg, range_m, hint, keep=None) -> Conditioning:
        """What the output depends on besides (latents, timesteps), computed once for any number of them: heading_deg,
        range_m (B,), hint (B, H, W, 3) in [0, 1], keep as `__call__`'s → `Conditioning` of B examples. The
        scorers read one condition at many timesteps (a candidate's draws, DDIM's steps): `predict` with this
        broadcast to them gives `__call__`'s output without the hint block and the warp run again for each."""
        config = self.config
        context = self.pose_encoder(heading_deg, range_m)
        if config.uses_warp:
            warped, valid = warped_condition(hint, heading_deg, range_m, config.warp_hfov_deg)
            warped = warped.astype(hint.dtype)
        if keep is not None:
            chex.assert_equal_shape([keep, heading_deg])
            def dropped(value):
                return value * keep.astype(value.dtype).reshape((-1,) + (1,) * (value.ndim - 1))
            context, hint = dropped(context), dropped(hint)
            if config.uses_warp:
                warped, valid = dropped(warped), dropped(valid)
        concat = None
        if config.concat != "none":
            condition = jnp.concatenate([warped, valid.astype(hint.dtype)], -1) if config.concat == "warp" else hint
            concat = space_to_depth(condition, config.controlnet.hint_downsample_factor)
        return Conditioning(context, concat, self.controlnet.embed_hint(warped if config.hint == "warp" else hint))

    def predict(self, latents, timesteps, conditioning: Conditioning):
        """The output (B, h, w, C) at latents (B, h, w, C), timesteps (B,) under `condition`'s B examples."""
        x = latents
        if conditioning.concat is not None:
            x = jnp.concatenate([latents, conditioning.concat.astype(latents.dtype)], -1)
        down, mid = self.controlnet.residuals(x, timesteps, conditioning.context, conditioning.hint_features)
        return self.unet(x, timesteps, conditioning.context, down, mid)


class Conditioning(NamedTuple):
    """`WorldModel.condition`'s output for B examples: the pose tokens (B, T, D), the condition folded beside the
    noisy latent (B, h, w, C') or None (concat "none"), the ControlNet hint block's features (B, h, w, C0)."""

    context: jax.Array
    concat: jax.Array | None
    hint_features: jax.Array

    def repeated(self, n: int) -> Conditioning:
        """One example's condition (B = 1) as n examples': what `predict` reads at n timesteps of one candidate."""
        return jax.tree.map(lambda v: jnp.broadcast_to(v, (n,) + v.shape[1:]), self)


@dataclasses.dataclass(frozen=True)
class RankingConfig:
    """The ranking fine-tune's term (past the paper): the world model's denoising error as an energy, the true action
    against negatives, softmax(−E / temperature) cross-entropy. Negatives are the true step difference D moved by
    `offsets_steps` (±90: the look-alike a turn away, same heading, range ±45 m; ±5: the neighbouring frames, ±20°
    and ∓2.5 m), clipped to the protocol's ±264 steps (a negative equal to the truth is left out)."""

    weight: float = 0.0  # 0: off
    offsets_steps: tuple = (-90, 90, -5, 5)
    temperature: float = 0.05
    space: str = "x0"  # where the energy is measured, as refine's `space`

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        if self.weight < 0 or self.temperature <= 0 or not self.offsets_steps or 0 in self.offsets_steps:
            raise UserError(f"RankingConfig: weight={self.weight} must be >= 0, temperature={self.temperature} > 0, "
                            f"offsets_steps={self.offsets_steps} non-empty without 0")
        if self.space not in ("eps", "x0", "v"):
            raise UserError(f"RankingConfig.space={self.space!r} is not one of ('eps', 'x0', 'v')")


def ranking_loss(model_at, positive_output, z_t, t, noise, z0, heading_deg, range_m, weight, ranking: RankingConfig,
                 prediction_type: str, schedule):
    """(weighted mean cross-entropy, weighted accuracy) of ranking the true action first among it and its negatives
    (`RankingConfig`) by the denoising error at the shared draw: model_at(heading_deg (B,), range_m (B,)) → the
    model's output (B, h, w, C) at (z_t, t); positive_output the output at the true action (already computed for
    L_diff). All (B, ...) / (B,)."""
    d_step = jnp.round(-range_m / geometry.DISTANCE_M_PER_STEP)
    limit = geometry.MAX_ABS_RANGE_M / geometry.DISTANCE_M_PER_STEP

    def energy(output):
        x0_hat, eps_hat = diffusion.clean_and_noise(prediction_type, schedule, z_t, output, t)
        if ranking.space == "eps":
            error = (eps_hat - noise) ** 2
        elif ranking.space == "x0":
            error = (x0_hat - z0) ** 2
        else:
            alpha_bar = schedule.alphas_cumprod[t][:, None, None, None]
            error = (jnp.sqrt(alpha_bar) * (eps_hat - noise) - jnp.sqrt(1.0 - alpha_bar) * (x0_hat - z0)) ** 2
        return jnp.mean(error, axis=(1, 2, 3))

    energies, valid = [energy(positive_output)], [jnp.ones_like(range_m, bool)]
    for offset in ranking.offsets_steps:
        other = jnp.clip(d_step + offset, -limit, limit)
        energies.append(energy(model_at(geometry.wrap180(geometry.AZIMUTH_DEG_PER_STEP * other),
                                        -geometry.DISTANCE_M_PER_STEP * other)))
        valid.append(other != d_step)
    logits = jnp.where(jnp.stack(valid, 1), -jnp.stack(energies, 1) / ranking.temperature, -jnp.inf)  # (B, 1 + M)
    per_example = -jax.nn.log_softmax(logits, axis=1)[:, 0]
    correct = (jnp.argmax(logits, axis=1) == 0).astype(jnp.float32)
    total = jnp.sum(weight)
    mean = lambda v: jnp.sum(weight * v) / jnp.where(total > 0, total, 1.0)  # noqa: E731
    return mean(per_example), mean(correct)


class WorldFunctions(NamedTuple):
    train_step: Callable  # (params, opt_state, batch, key[, frozen]) -> (params, opt_state, metrics)
    loss: Callable  # (params, batch, key) -> mean L_diff (unweighted) of the batch at the key's (t, ε) draws
    predict_noise: Callable  # (params, z_t, t, heading_deg, range_m, hint) -> ε̂ (converted from v̂ if need be)
    predict: Callable  # (params, z_t, t, heading_deg, range_m, hint) -> the model's own output (ε̂ or v̂)
    noise_loss: Callable  # (params, batch, key) -> ‖ε − ε̂‖² in ε space whatever the model predicts: builds compare


TIMESTEP_SAMPLING = ("uniform", "high_noise")


def diffusion_inputs(batch: dict, key, scaling_factor: float, schedule: diffusion.Schedule,
                     timestep_sampling: str = "uniform"):
    """(z_t, t, ε, z₀) of a batch: z₀ a posterior sample of the target's latent (`tgt_latent`: mean ‖ logvar),
    scaled; t uniform over the schedule, or for "high_noise" with density rising linearly to twice the uniform's at
    the noisiest step (t = T·√u: half the draws in the noisiest 29 %, where the layout, hence the conditions'
    effect, is decided); ε standard normal. All drawn from `key`."""
    k_z, k_t, k_eps = jax.random.split(key, 3)
    mean, logvar = jnp.split(jnp.asarray(batch["tgt_latent"], jnp.float32), 2, axis=-1)
    z0 = scaling_factor * sample_posterior(k_z, mean, logvar)
    num = schedule.alphas_cumprod.shape[0]
    if timestep_sampling == "uniform":
        t = jax.random.randint(k_t, (z0.shape[0],), 0, num)
    else:
        t = jnp.minimum(jnp.floor(num * jnp.sqrt(jax.random.uniform(k_t, (z0.shape[0],)))), num - 1).astype(jnp.int32)
    noise = jax.random.normal(k_eps, z0.shape, z0.dtype)
    return diffusion.add_noise(schedule, z0, noise, t), t, noise, z0


def with_self_pairs(batch: dict, key, fraction: float) -> dict:
    """The batch with each example, with probability `fraction` (drawn from `key`), made a self-pair: its target
    latent the source's (`src_latent`, (B, h, w, 2C)), its action (0°, 0 m)."""
    if "src_latent" not in batch:
        raise ValueError("self-pairs need the source's latent in the batch (src_latent)")
    is_self = jax.random.uniform(key, batch["heading_deg"].shape) < fraction
    zero = jnp.zeros_like(batch["heading_deg"])
    return {**batch, "tgt_latent": jnp.where(is_self[:, None, None, None], batch["src_latent"], batch["tgt_latent"]),
            "heading_deg": jnp.where(is_self, zero, batch["heading_deg"]),
            "range_m": jnp.where(is_self, zero, batch["range_m"])}


def make_functions(graphdef, optimizer: optax.GradientTransformation, scaling_factor: float,
                   config: diffusion.DiffusionConfig, *, min_snr_gamma: float | None = None,
                   rgb_loss=None, compute_dtype: str = "float32", trainable=None,
                   timestep_sampling: str = "uniform", condition_dropout: float = 0.0,
                   self_pair_fraction: float = 0.0, ranking=None) -> WorldFunctions:
    """The jitted pure functions of the world model, split once into `graphdef` and params.

    A batch holds src_rgb (B, H, W, 3) uint8 (the hint), tgt_latent (B, h, w, 2C), heading_deg, range_m (B,)
    and optionally weight (B,) (0 for padding). `train_step` weighs the loss by min-SNR-γ when
    `min_snr_gamma` is set, and adds λ_rgb · L_rgb when `rgb_loss` (a `refine.rgb_loss.RGBLossConfig`) is, with
    the frozen networks it reads passed as `frozen` (`rgb_loss.load_frozen`); `loss` is L_diff alone, never
    weighted (validation stays comparable across runs). `compute_dtype` "bfloat16": the ε-network runs in bfloat16
    (a cast of the float32 parameters, the latents and the hint); its output, the schedule and the loss stay float32.
    `trainable` (the phase's `TRAINABLE` rules): `train_step` differentiates those parameters only.
    `timestep_sampling` (`diffusion_inputs`): how `train_step` draws t; `loss` always draws uniformly.
    `train_step` only, each example on its own draw: with probability `self_pair_fraction` it becomes a self-pair
    (the target is the source, from `src_latent`, the action (0°, 0 m): the copy path), and with probability
    `condition_dropout` its conditions are dropped (`WorldModel`'s keep = 0: what classifier-free guidance needs).
    Both draws come from keys folded off `key`, so the (t, ε) draws are those of a run without them.
    `ranking` (a `RankingConfig`): `train_step` adds its weight times `ranking_loss`, the true action against
    its look-alikes and neighbours with the denoising error as the energy, at the example's own (t, ε) draw."""
    schedule = diffusion.make_schedule(config)

    def predict(params, z_t, t, heading_deg, range_m, hint, keep=None):
        if compute_dtype != "float32":
            params = optim.cast_floating(params, compute_dtype)
            z_t, hint = z_t.astype(compute_dtype), hint.astype(compute_dtype)
        return nnx.merge(graphdef, params)(z_t, t, heading_deg, range_m, hint, keep).astype(jnp.float32)

    def predict_noise(params, z_t, t, heading_deg, range_m, hint):
        output = predict(params, z_t, t, heading_deg, range_m, hint)
        return diffusion.clean_and_noise(config.prediction_type, schedule, z_t, output, t)[1]

    def objective(params, batch, key, gamma=None, frozen=None, sampling="uniform", augment=False):
        keep = None
        if augment and self_pair_fraction > 0:
            batch = with_self_pairs(batch, jax.random.fold_in(key, 1), self_pair_fraction)
        if augment and condition_dropout > 0:
            keep = jax.random.uniform(jax.random.fold_in(key, 2), batch["heading_deg"].shape) >= condition_dropout
        z_t, t, noise, z0 = diffusion_inputs(batch, key, scaling_factor, schedule, sampling)
        output = predict(params, z_t, t, batch["heading_deg"], batch["range_m"], to_unit_interval(batch["src_rgb"]),
                         keep)
        target = diffusion.training_target(config.prediction_type, schedule, z0, noise, t)
        weights = None if gamma is None else diffusion.loss_weights(schedule, t, config.prediction_type, gamma)
        l_diff = diffusion.diffusion_loss(output, target, batch.get("weight"), weights)
        parts, total = {}, l_diff
        if augment and ranking is not None and ranking.weight > 0:
            rank_weight = batch.get("weight", jnp.ones_like(batch["heading_deg"]))
            if keep is not None:  # a dropped example has no condition to rank
                rank_weight = rank_weight * keep.astype(jnp.float32)
            l_rank, accuracy = ranking_loss(
                lambda h, r: predict(params, z_t, t, h, r, to_unit_interval(batch["src_rgb"])), output, z_t, t, noise,
                z0, batch["heading_deg"], batch["range_m"], rank_weight, ranking, config.prediction_type, schedule)
            parts = {"loss_diff": l_diff, "loss_rank": l_rank, "rank_accuracy": accuracy}
            total = l_diff + ranking.weight * l_rank
        if frozen is None:
            return total, parts
        x0 = diffusion.clean_and_noise(config.prediction_type, schedule, z_t, output, t)[0]
        weight = batch.get("weight")
        if keep is not None:  # an example whose conditions were dropped has no pose to be consistent with
            weight = keep.astype(jnp.float32) * (1.0 if weight is None else weight)
        l_rgb = rgb_pose_loss(rgb_loss, frozen, x0, scaling_factor, batch["src_rgb"], batch["heading_deg"],
                              batch["range_m"], t, weight)
        return total + rgb_loss.weight * l_rgb, {**parts, "loss_diff": l_diff, "loss_rgb": l_rgb}

    @jax.jit
    def train_step(params, opt_state, batch, key, frozen=None):
        if (frozen is None) != (rgb_loss is None):
            raise ValueError("train_step: pass the frozen networks (rgb_loss.load_frozen) exactly when rgb_loss is set")
        (loss, parts), grads = jax.value_and_grad(
            lambda p, *rest: objective(optim.stop_frozen_gradients(p, trainable), *rest), has_aux=True)(
            params, batch, key, min_snr_gamma, frozen, timestep_sampling, True)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), **parts}
        return optax.apply_updates(params, updates), opt_state, metrics

    def loss(params, batch, key):
        return objective(params, batch, key)[0]

    def noise_loss(params, batch, key):
        z_t, t, noise, _ = diffusion_inputs(batch, key, scaling_factor, schedule)
        eps = predict_noise(params, z_t, t, batch["heading_deg"], batch["range_m"], to_unit_interval(batch["src_rgb"]))
        return diffusion.diffusion_loss(eps, noise, batch.get("weight"))

    return WorldFunctions(train_step, jax.jit(loss), jax.jit(predict_noise), jax.jit(predict), jax.jit(noise_loss))
