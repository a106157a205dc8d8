"""ControlNet (diffusers' `ControlNetModel`) in Flax NNX: the UNet's encoder copied, fed by a hint image.

The hint block H_φ(S) (`controlnet_cond_embedding`: convs 16→32→96→256 with stride-2 steps, a
zero-initialised last conv) turns the source image into features at latent resolution, added to the
output of `conv_in`. The copied down blocks and mid block then run on the noisy latent, and every skip
connection and the mid output pass through a zero-initialised 1×1 conv (`controlnet_down_blocks_k`,
`controlnet_mid_block`): the residuals the UNet adds. At initialisation they are exactly zero, so the
UNet computes what it did without ControlNet.
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
from flax import nnx

from dreamnav_jax.errors import UserError
from dreamnav_jax.models.unet import UNet, UNetConfig, add_encoder, conv1x1, conv3x3, run_encoder, skip_channels


@dataclasses.dataclass(frozen=True)
class ControlNetConfig:
    hint_channels: int = 3  # the source image, RGB in [0, 1] as diffusers' ControlNets take it
    hint_block_channels: tuple = (16, 32, 96, 256)  # SD's; one stride-2 step between consecutive widths
    # ControlNet's zero convs (and the hint block's last conv) start at zero, so a pretrained UNet is
    # untouched at first. False starts them small and random instead: for a model trained from scratch,
    # where there is nothing to protect and a zero start keeps the hint out of the gradient for long.
    zero_init: bool = True
    live_init_std: float = 0.02  # with zero_init=False, the standard deviation of those convs' kernels

    @property
    def hint_downsample_factor(self) -> int:
        return 2 ** (len(self.hint_block_channels) - 1)


class HintBlock(nnx.Module):
    """`ControlNetConditioningEmbedding`: conv_in, then per step a conv and a stride-2 conv, SiLU between;
    conv_out (zero-initialised) to the UNet's first width. (B, H, W, 3) → (B, H/f, W/f, C0)."""

    def __init__(self, config: ControlNetConfig, out_channels: int, rngs: nnx.Rngs):
        widths = config.hint_block_channels
        self.conv_in = conv3x3(config.hint_channels, widths[0], rngs)
        blocks = []
        for c_in, c_out in zip(widths[:-1], widths[1:]):
            blocks += [conv3x3(c_in, c_in, rngs), conv3x3(c_in, c_out, rngs, stride=2)]
        for i, block in enumerate(blocks):
            setattr(self, f"blocks_{i}", block)
        self.num_blocks = len(blocks)
        self.conv_out = conv3x3(widths[-1], out_channels, rngs, zero=True)
        if not config.zero_init:
            _live(self.conv_out, config.live_init_std, rngs)

    def __call__(self, hint):
        x = nnx.silu(self.conv_in(hint))
        for i in range(self.num_blocks):
            x = nnx.silu(getattr(self, f"blocks_{i}")(x))
        return self.conv_out(x)


class ControlNet(nnx.Module):
    """(latents, timesteps, context, hint) → (down residuals, one per UNet skip connection; mid residual)."""

    def __init__(self, unet_config: UNetConfig, config: ControlNetConfig, rngs: nnx.Rngs):
        if config.hint_downsample_factor not in (1, 2, 4, 8, 16, 32):
            raise UserError(f"ControlNetConfig.hint_block_channels {config.hint_block_channels}: too many steps")
        self.unet_config, self.config = unet_config, config
        widths = unet_config.block_out_channels
        add_encoder(self, unet_config, rngs)
        self.controlnet_cond_embedding = HintBlock(config, widths[0], rngs)
        self.num_skips = len(skip_channels(unet_config))
        for k, channels in enumerate(skip_channels(unet_config)):
            setattr(self, f"controlnet_down_blocks_{k}", conv1x1(channels, channels, rngs, zero=True))
        self.controlnet_mid_block = conv1x1(widths[-1], widths[-1], rngs, zero=True)
        if not config.zero_init:
            for k in range(self.num_skips):
                _live(getattr(self, f"controlnet_down_blocks_{k}"), config.live_init_std, rngs)
            _live(self.controlnet_mid_block, config.live_init_std, rngs)

    @classmethod
    def from_unet(cls, unet: UNet, config: ControlNetConfig, rngs: nnx.Rngs) -> "ControlNet":
        """A ControlNet whose encoder starts as a copy of the UNet's (ControlNet's own initialisation)."""
        net = cls(unet.config, config, rngs)
        for name in ["conv_in", "time_embedding", "mid_block"] + [f"down_blocks_{i}" for i in
                                                                   range(len(unet.config.block_out_channels))]:
            _, state = nnx.split(getattr(unet, name))
            nnx.update(getattr(net, name), jax.tree.map(jnp.array, state))  # a copy, not shared buffers
        return net

    def __call__(self, latents, timesteps, context, hint, conditioning_scale: float = 1.0):
        """latents (B, h, w, C), timesteps (B,), context (B, T, D), hint (B, h·f, w·f, hint_channels)."""
        self.check_hint(latents, hint)
        return self.residuals(latents, timesteps, context, self.embed_hint(hint), conditioning_scale)

    def check_hint(self, latents, hint) -> None:
        """A ValueError naming both shapes unless hint (B, h·f, w·f, hint_channels) fits latents (B, h, w, C)."""
        chex.assert_rank([latents, hint], 4)
        factor = self.config.hint_downsample_factor
        if hint.shape[1:3] != (latents.shape[1] * factor, latents.shape[2] * factor) or \
                hint.shape[3] != self.config.hint_channels:
            raise ValueError(f"hint {hint.shape[1:]} does not fit latents {latents.shape[1:3]}: the hint block needs "
                             f"({latents.shape[1] * factor}, {latents.shape[2] * factor}, {self.config.hint_channels})")

    def embed_hint(self, hint):
        """The hint block's features (B, h, w, C0) of hint (B, h·f, w·f, hint_channels): they do not depend on the
        latents or the timestep, so a caller that reads one hint at many timesteps computes them once."""
        return self.controlnet_cond_embedding(hint)

    def residuals(self, latents, timesteps, context, hint_features, conditioning_scale: float = 1.0):
        """`__call__`'s output from the hint block's features (B, h, w, C0) (`embed_hint`) instead of the hint."""
        if hint_features.shape[1:3] != latents.shape[1:3]:
            raise ValueError(f"hint features {hint_features.shape[1:]} do not fit latents {latents.shape[1:]}")
        x, skips, _ = run_encoder(self, self.unet_config, latents, timesteps, context, added=hint_features)
        down = [conditioning_scale * getattr(self, f"controlnet_down_blocks_{k}")(s) for k, s in enumerate(skips)]
        return down, conditioning_scale * self.controlnet_mid_block(x)


def _live(conv: nnx.Conv, std: float, rngs: nnx.Rngs) -> None:
    """Gives a zero-initialised conv a small random kernel instead."""
    conv.kernel.set_value(std * jax.random.normal(rngs.params(), conv.kernel.shape))
