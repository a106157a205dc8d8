"""Stage II's world model: UNet + ControlNet + pose encoder (+ LoRA), one NNX module, one params pytree.

Given a noisy target latent z_t, its timestep t, the source image S as the ControlNet hint and a candidate
action p = (heading_deg, range_m) as pose tokens, it predicts the noise: ε_θ(z_t, t, H_φ(S), E_p(p)).
The pose tokens reach both the UNet's and the ControlNet's cross-attention.

Training has two phases (`PHASES`): "pretrain" trains everything (standing in for the pretrained
generative prior that cannot be downloaded here); "finetune" is the paper's: LoRA adapters are added to
the ControlNet and the UNet's up blocks, and only the pose encoder, the LoRA adapters, the hint block
and the zero convs train (`TRAINABLE`, path rules for `training.make_optimizer`).
"""

from __future__ import annotations

import dataclasses

import chex
from flax import nnx

from dreamnav_jax.config import derive
from dreamnav_jax.errors import UserError
from dreamnav_jax.models.controlnet import ControlNet, ControlNetConfig
from dreamnav_jax.models.lora import LORA_PARAM_PATTERN, LoRAConfig, add_lora
from dreamnav_jax.models.pose_encoder import PoseEncoder, PoseEncoderConfig
from dreamnav_jax.models.unet import UNet, UNetConfig

PHASES = ("pretrain", "finetune")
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
    phase: str = "pretrain"

    def __post_init__(self):
        if self.phase not in PHASES:
            raise UserError(f"WorldConfig.phase={self.phase!r} is not one of {PHASES}")


class WorldModel(nnx.Module):
    """ε_θ: (latents (B, h, w, C), timesteps (B,), heading_deg (B,), range_m (B,), hint (B, h·f, w·f, 3)) → (B, h, w, C)."""

    def __init__(self, config: WorldConfig, rngs: nnx.Rngs, *, lora: bool | None = None):
        """`lora`: add the adapters (default: when the phase is "finetune")."""
        self.config = config
        self.unet = UNet(config.unet, rngs)
        self.controlnet = ControlNet.from_unet(self.unet, config.controlnet, rngs)
        self.pose_encoder = PoseEncoder(derive(config.pose, "WorldConfig.pose",
                                               token_dim=config.unet.cross_attention_dim), rngs)
        with_lora = config.phase == "finetune" if lora is None else lora
        self.lora_layers = tuple(add_lora(self, config.lora, rngs)) if with_lora else ()

    def __call__(self, latents, timesteps, heading_deg, range_m, hint):
        chex.assert_equal_shape([timesteps, heading_deg, range_m])
        context = self.pose_encoder(heading_deg, range_m)
        down, mid = self.controlnet(latents, timesteps, context, hint)
        return self.unet(latents, timesteps, context, down, mid)
