"""The KL autoencoder of Stable Diffusion (diffusers' `AutoencoderKL`) in Flax NNX, NHWC, float32.

Encoder: conv_in → down blocks (ResNet blocks, a stride-2 downsampler padded (0, 1) as PyTorch's) → mid
block (ResNet, single-head self-attention, ResNet) → GroupNorm, SiLU, conv_out to the mean and log-variance
→ `quant_conv`. Decoder: `post_quant_conv` → conv_in → mid block → up blocks (one more ResNet block per
level, nearest-neighbour upsampling) → GroupNorm, SiLU, conv_out. GroupNorm ε is 1e-6 throughout, as in
the reference; keep it in float32 (half precision overflows in its attention and norms).

Images are in [−1, 1]; the diffusion model sees `scaling_factor · z`, z a sample of the posterior
(`VAEConfig.scaling_factor`: SD-1.5's 0.18215, or for a VAE trained here 1 / its latents' std).
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
from flax import nnx

from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.models.unet import ResnetBlock2D, Upsample2D, conv1x1, conv3x3


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Sizes of the autoencoder; the defaults are SD-1.5's."""

    in_channels: int = 3
    latent_channels: int = 4
    block_out_channels: tuple = (128, 256, 512, 512)  # one level each; all but the last halve the resolution
    layers_per_block: int = 2
    norm_num_groups: int = 32
    # the latents' scale for the diffusion model: None measures it after training (1 / std, written to the
    # run's latent_scale.json); a number is used as is (SD-1.5's VAE: 0.18215)
    scaling_factor: float | None = None

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        bad = [c for c in self.block_out_channels if c % self.norm_num_groups]
        if bad:
            raise UserError(f"VAEConfig: widths {bad} are not multiples of norm_num_groups={self.norm_num_groups}")

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)


EPS = 1e-6


class VAEAttention(nnx.Module):
    """Single-head self-attention over the H·W positions with its own GroupNorm, plus the input."""

    def __init__(self, channels: int, groups: int, rngs: nnx.Rngs):
        self.group_norm = nnx.GroupNorm(channels, num_groups=groups, epsilon=EPS, use_fast_variance=False, rngs=rngs)
        self.to_q = nnx.Linear(channels, channels, rngs=rngs)
        self.to_k = nnx.Linear(channels, channels, rngs=rngs)
        self.to_v = nnx.Linear(channels, channels, rngs=rngs)
        self.to_out_0 = nnx.Linear(channels, channels, rngs=rngs)

    def __call__(self, x):
        b, h, w, c = x.shape
        y = self.group_norm(x).reshape(b, h * w, 1, c)
        y = jax.nn.dot_product_attention(self.to_q(y), self.to_k(y), self.to_v(y))
        return x + self.to_out_0(y.reshape(b, h * w, c)).reshape(b, h, w, c)


class VAEMidBlock(nnx.Module):
    def __init__(self, channels: int, groups: int, rngs: nnx.Rngs):
        self.resnets_0 = ResnetBlock2D(channels, channels, temb_channels=None, groups=groups, eps=EPS, rngs=rngs)
        self.attentions_0 = VAEAttention(channels, groups, rngs)
        self.resnets_1 = ResnetBlock2D(channels, channels, temb_channels=None, groups=groups, eps=EPS, rngs=rngs)

    def __call__(self, x):
        return self.resnets_1(self.attentions_0(self.resnets_0(x)))


class EncoderDownsample(nnx.Module):
    """PyTorch's `Downsample2D(padding=0)`: pad one pixel at the bottom and right, then a stride-2 conv."""

    def __init__(self, channels: int, rngs: nnx.Rngs):
        self.conv = nnx.Conv(channels, channels, (3, 3), strides=(2, 2), padding=((0, 1), (0, 1)), rngs=rngs)

    def __call__(self, x):
        return self.conv(x)


class VAEBlock(nnx.Module):
    """A level of the encoder (`DownEncoderBlock2D`) or decoder (`UpDecoderBlock2D`): ResNet blocks, then
    a resampler unless `resample` is None."""

    def __init__(self, c_in: int, c_out: int, layers: int, groups: int, resample: str | None, rngs: nnx.Rngs):
        self.layers = layers
        for j in range(layers):
            setattr(self, f"resnets_{j}", ResnetBlock2D(c_in if j == 0 else c_out, c_out, temb_channels=None,
                                                        groups=groups, eps=EPS, rngs=rngs))
        self.resample = resample
        if resample == "down":
            self.downsamplers_0 = EncoderDownsample(c_out, rngs)
        elif resample == "up":
            self.upsamplers_0 = Upsample2D(c_out, rngs)

    def __call__(self, x):
        for j in range(self.layers):
            x = getattr(self, f"resnets_{j}")(x)
        if self.resample == "down":
            return self.downsamplers_0(x)
        return self.upsamplers_0(x) if self.resample == "up" else x


class Encoder(nnx.Module):
    def __init__(self, config: VAEConfig, rngs: nnx.Rngs):
        widths, groups = config.block_out_channels, config.norm_num_groups
        self.conv_in = conv3x3(config.in_channels, widths[0], rngs)
        c_in = widths[0]
        for level, width in enumerate(widths):
            setattr(self, f"down_blocks_{level}", VAEBlock(c_in, width, config.layers_per_block, groups,
                                                           "down" if level < len(widths) - 1 else None, rngs))
            c_in = width
        self.levels = len(widths)
        self.mid_block = VAEMidBlock(widths[-1], groups, rngs)
        self.conv_norm_out = nnx.GroupNorm(widths[-1], num_groups=groups, epsilon=EPS, use_fast_variance=False, rngs=rngs)
        self.conv_out = conv3x3(widths[-1], 2 * config.latent_channels, rngs)

    def __call__(self, x):
        x = self.conv_in(x)
        for level in range(self.levels):
            x = getattr(self, f"down_blocks_{level}")(x)
        return self.conv_out(nnx.silu(self.conv_norm_out(self.mid_block(x))))


class Decoder(nnx.Module):
    def __init__(self, config: VAEConfig, rngs: nnx.Rngs):
        widths, groups = config.block_out_channels[::-1], config.norm_num_groups
        self.conv_in = conv3x3(config.latent_channels, widths[0], rngs)
        self.mid_block = VAEMidBlock(widths[0], groups, rngs)
        c_in = widths[0]
        for level, width in enumerate(widths):
            setattr(self, f"up_blocks_{level}", VAEBlock(c_in, width, config.layers_per_block + 1, groups,
                                                         "up" if level < len(widths) - 1 else None, rngs))
            c_in = width
        self.levels = len(widths)
        self.conv_norm_out = nnx.GroupNorm(widths[-1], num_groups=groups, epsilon=EPS, use_fast_variance=False, rngs=rngs)
        self.conv_out = conv3x3(widths[-1], config.in_channels, rngs)

    def __call__(self, z):
        x = self.mid_block(self.conv_in(z))
        for level in range(self.levels):
            x = getattr(self, f"up_blocks_{level}")(x)
        return self.conv_out(nnx.silu(self.conv_norm_out(x)))


class VAE(nnx.Module):
    """`encode`: images (B, H, W, 3) in [−1, 1] → (mean, logvar) (B, H/f, W/f, latent_channels);
    `decode`: latents z (unscaled) → images. `scaling_factor` scales z for the diffusion model."""

    def __init__(self, config: VAEConfig, rngs: nnx.Rngs):
        self.config = config
        self.encoder = Encoder(config, rngs)
        self.quant_conv = conv1x1(2 * config.latent_channels, 2 * config.latent_channels, rngs)
        self.post_quant_conv = conv1x1(config.latent_channels, config.latent_channels, rngs)
        self.decoder = Decoder(config, rngs)

    def encode(self, images):
        chex.assert_rank(images, 4)
        chex.assert_axis_dimension(images, 3, self.config.in_channels)
        f = self.config.downsample_factor
        if images.shape[1] % f or images.shape[2] % f:
            raise ValueError(f"images {images.shape[1:3]} are not a multiple of the VAE's factor {f}")
        moments = self.quant_conv(self.encoder(images))
        mean, logvar = jnp.split(moments, 2, axis=-1)
        return mean, jnp.clip(logvar, -30.0, 20.0)

    def decode(self, z):
        chex.assert_rank(z, 4)
        chex.assert_axis_dimension(z, 3, self.config.latent_channels)
        return self.decoder(self.post_quant_conv(z))


def sample_posterior(key, mean, logvar):
    """z = mean + σ·ε, the reparameterised sample of the diagonal Gaussian posterior."""
    return mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape, mean.dtype)


def kl_divergence(mean, logvar):
    """KL(N(mean, σ²) ‖ N(0, 1)) per image, summed over the latent: (B,)."""
    return 0.5 * jnp.sum(mean ** 2 + jnp.exp(logvar) - 1.0 - logvar, axis=(1, 2, 3))
