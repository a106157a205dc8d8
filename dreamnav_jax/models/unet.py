"""The latent UNet of Stable Diffusion (diffusers' `UNet2DConditionModel`), in Flax NNX, NHWC.

Module names follow diffusers' PyTorch modules with list indices as suffixes (`down_blocks_0/resnets_1`,
`attentions_0/transformer_blocks_0/attn1/to_q`, `mid_block`, `up_blocks_2`, `conv_norm_out`), so that a
PyTorch checkpoint maps onto it by renaming `.i.` to `_i/` and transposing kernels. Numerics follow the
PyTorch reference: exact-erf GELU in GEGLU, GroupNorm ε 1e-5 in the ResNet blocks and 1e-6 in the
transformer blocks, LayerNorm ε 1e-5, PyTorch's symmetric padding of the stride-2 convs.

The cross-attention reads the `context` tokens (B, T, cross_attention_dim): DreamNav's pose tokens.
The building blocks here (`ResnetBlock2D`, `Transformer2D`, `Downsample2D`, `Upsample2D`, `time_features`)
are shared by `controlnet.py` and `vae.py`.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
from flax import nnx

from dreamnav_jax.errors import UserError, check_fields

PAD_1 = ((1, 1), (1, 1))  # PyTorch's padding=1: the same on both sides, also for stride 2


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    """Sizes of the UNet; the defaults are SD-1.5's (`experiments/` hold the CPU-sized ones)."""

    in_channels: int = 4  # latent channels
    out_channels: int = 4
    block_out_channels: tuple = (320, 640, 1280, 1280)
    attention: tuple = (True, True, True, False)  # per down level (CrossAttnDownBlock2D or DownBlock2D); up mirrors
    layers_per_block: int = 2
    num_heads: int = 8  # SD-1.5's `attention_head_dim=8` is in fact the number of heads
    cross_attention_dim: int = 768  # the width of the context tokens
    norm_num_groups: int = 32
    norm_eps: float = 1e-5  # GroupNorm of the ResNet blocks and of the output
    transformer_norm_eps: float = 1e-6  # GroupNorm of the transformer blocks' input

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        if len(self.attention) != len(self.block_out_channels):
            raise UserError(f"UNetConfig.attention {self.attention} needs one entry per level of "
                            f"block_out_channels {self.block_out_channels}")
        bad = [c for c in self.block_out_channels if c % self.norm_num_groups or c % self.num_heads]
        if bad:
            raise UserError(f"UNetConfig: widths {bad} are not multiples of norm_num_groups={self.norm_num_groups} "
                            f"and num_heads={self.num_heads}")

    @property
    def time_embed_dim(self) -> int:
        return 4 * self.block_out_channels[0]

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)


def time_features(timesteps, dim: int):
    """Sinusoidal timestep features (B,) → (B, dim): [cos, sin] of t·10000^(−i/half), as diffusers'
    `get_timestep_embedding(flip_sin_to_cos=True, downscale_freq_shift=0)`."""
    half = dim // 2
    frequencies = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / half)
    angles = jnp.asarray(timesteps, jnp.float32)[:, None] * frequencies[None]
    return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)


def conv3x3(c_in: int, c_out: int, rngs: nnx.Rngs, *, stride: int = 1, zero: bool = False) -> nnx.Conv:
    init = {"kernel_init": nnx.initializers.zeros} if zero else {}
    return nnx.Conv(c_in, c_out, (3, 3), strides=(stride, stride), padding=PAD_1, rngs=rngs, **init)


def conv1x1(c_in: int, c_out: int, rngs: nnx.Rngs, *, zero: bool = False) -> nnx.Conv:
    init = {"kernel_init": nnx.initializers.zeros} if zero else {}
    return nnx.Conv(c_in, c_out, (1, 1), padding="VALID", rngs=rngs, **init)


class TimestepEmbedding(nnx.Module):
    """linear_1 → SiLU → linear_2: the timestep features to the blocks' time embedding."""

    def __init__(self, c_in: int, c_out: int, rngs: nnx.Rngs):
        self.linear_1 = nnx.Linear(c_in, c_out, rngs=rngs)
        self.linear_2 = nnx.Linear(c_out, c_out, rngs=rngs)

    def __call__(self, x):
        return self.linear_2(nnx.silu(self.linear_1(x)))


class ResnetBlock2D(nnx.Module):
    """GroupNorm → SiLU → conv, (+ time embedding), GroupNorm → SiLU → conv, plus the (projected) input."""

    def __init__(self, c_in: int, c_out: int, *, temb_channels: int | None, groups: int, eps: float,
                 rngs: nnx.Rngs):
        self.norm1 = nnx.GroupNorm(c_in, num_groups=groups, epsilon=eps, use_fast_variance=False, rngs=rngs)
        self.conv1 = conv3x3(c_in, c_out, rngs)
        self.time_emb_proj = nnx.Linear(temb_channels, c_out, rngs=rngs) if temb_channels else None
        self.norm2 = nnx.GroupNorm(c_out, num_groups=groups, epsilon=eps, use_fast_variance=False, rngs=rngs)
        self.conv2 = conv3x3(c_out, c_out, rngs)
        self.conv_shortcut = conv1x1(c_in, c_out, rngs) if c_in != c_out else None

    def __call__(self, x, temb=None):
        h = self.conv1(nnx.silu(self.norm1(x)))
        if self.time_emb_proj is not None:
            h = h + self.time_emb_proj(nnx.silu(temb))[:, None, None, :]
        h = self.conv2(nnx.silu(self.norm2(h)))
        return h + (x if self.conv_shortcut is None else self.conv_shortcut(x))


class Attention(nnx.Module):
    """Multi-head attention with diffusers' names: to_q, to_k, to_v (no bias), to_out_0."""

    def __init__(self, dim: int, heads: int, rngs: nnx.Rngs, *, context_dim: int | None = None):
        context_dim = context_dim or dim
        self.heads = heads
        self.to_q = nnx.Linear(dim, dim, use_bias=False, rngs=rngs)
        self.to_k = nnx.Linear(context_dim, dim, use_bias=False, rngs=rngs)
        self.to_v = nnx.Linear(context_dim, dim, use_bias=False, rngs=rngs)
        self.to_out_0 = nnx.Linear(dim, dim, rngs=rngs)

    def __call__(self, x, context=None):
        """x (B, N, dim), context (B, T, context_dim) or None for self-attention → (B, N, dim)."""
        context = x if context is None else context
        split = lambda y: y.reshape(y.shape[0], y.shape[1], self.heads, -1)  # noqa: E731
        out = jax.nn.dot_product_attention(split(self.to_q(x)), split(self.to_k(context)), split(self.to_v(context)))
        return self.to_out_0(out.reshape(x.shape[0], x.shape[1], -1))


class GEGLU(nnx.Module):
    def __init__(self, dim: int, inner: int, rngs: nnx.Rngs):
        self.proj = nnx.Linear(dim, 2 * inner, rngs=rngs)

    def __call__(self, x):
        hidden, gate = jnp.split(self.proj(x), 2, axis=-1)
        return hidden * jax.nn.gelu(gate, approximate=False)  # PyTorch's F.gelu is the exact one


class FeedForward(nnx.Module):
    def __init__(self, dim: int, rngs: nnx.Rngs, mult: int = 4):
        self.net_0 = GEGLU(dim, mult * dim, rngs)
        self.net_2 = nnx.Linear(mult * dim, dim, rngs=rngs)

    def __call__(self, x):
        return self.net_2(self.net_0(x))


class BasicTransformerBlock(nnx.Module):
    """Self-attention, cross-attention to the context tokens, GEGLU feed-forward; pre-LayerNorm residuals."""

    def __init__(self, dim: int, heads: int, context_dim: int, rngs: nnx.Rngs):
        self.norm1 = nnx.LayerNorm(dim, epsilon=1e-5, use_fast_variance=False, rngs=rngs)
        self.attn1 = Attention(dim, heads, rngs)
        self.norm2 = nnx.LayerNorm(dim, epsilon=1e-5, use_fast_variance=False, rngs=rngs)
        self.attn2 = Attention(dim, heads, rngs, context_dim=context_dim)
        self.norm3 = nnx.LayerNorm(dim, epsilon=1e-5, use_fast_variance=False, rngs=rngs)
        self.ff = FeedForward(dim, rngs)

    def __call__(self, x, context):
        x = x + self.attn1(self.norm1(x))
        x = x + self.attn2(self.norm2(x), context)
        return x + self.ff(self.norm3(x))


class Transformer2D(nnx.Module):
    """GroupNorm → 1×1 conv in → one transformer block over the H·W tokens → 1×1 conv out, plus the input."""

    def __init__(self, channels: int, config: UNetConfig, rngs: nnx.Rngs):
        self.norm = nnx.GroupNorm(channels, num_groups=config.norm_num_groups, epsilon=config.transformer_norm_eps, use_fast_variance=False,
                                  rngs=rngs)
        self.proj_in = conv1x1(channels, channels, rngs)
        self.transformer_blocks_0 = BasicTransformerBlock(channels, config.num_heads, config.cross_attention_dim, rngs)
        self.proj_out = conv1x1(channels, channels, rngs)

    def __call__(self, x, context):
        b, h, w, c = x.shape
        y = self.proj_in(self.norm(x)).reshape(b, h * w, c)
        y = self.transformer_blocks_0(y, context).reshape(b, h, w, c)
        return x + self.proj_out(y)


class Downsample2D(nnx.Module):
    def __init__(self, channels: int, rngs: nnx.Rngs):
        self.conv = conv3x3(channels, channels, rngs, stride=2)

    def __call__(self, x):
        return self.conv(x)


class Upsample2D(nnx.Module):
    def __init__(self, channels: int, rngs: nnx.Rngs):
        self.conv = conv3x3(channels, channels, rngs)

    def __call__(self, x):
        b, h, w, c = x.shape
        return self.conv(jax.image.resize(x, (b, 2 * h, 2 * w, c), "nearest"))


def _set_list(module: nnx.Module, name: str, items) -> None:
    """Stores items as attributes name_0, name_1, ... (diffusers' list names, flattened)."""
    for i, item in enumerate(items):
        setattr(module, f"{name}_{i}", item)


def _get_list(module: nnx.Module, name: str, count: int) -> list:
    return [getattr(module, f"{name}_{i}") for i in range(count)]


class DownBlock(nnx.Module):
    """`layers_per_block` ResNet blocks (each followed by a transformer when `attention`), then a downsampler
    unless it is the last level. Returns the output and every intermediate state (the skip connections)."""

    def __init__(self, c_in: int, c_out: int, *, attention: bool, downsample: bool, config: UNetConfig,
                 rngs: nnx.Rngs):
        self.layers, self.attention, self.downsample = config.layers_per_block, attention, downsample
        _set_list(self, "resnets", [ResnetBlock2D(c_in if j == 0 else c_out, c_out, temb_channels=config.time_embed_dim,
                                                  groups=config.norm_num_groups, eps=config.norm_eps, rngs=rngs)
                                    for j in range(self.layers)])
        if attention:
            _set_list(self, "attentions", [Transformer2D(c_out, config, rngs) for _ in range(self.layers)])
        if downsample:
            self.downsamplers_0 = Downsample2D(c_out, rngs)

    def __call__(self, x, temb, context):
        skips = []
        for j in range(self.layers):
            x = getattr(self, f"resnets_{j}")(x, temb)
            if self.attention:
                x = getattr(self, f"attentions_{j}")(x, context)
            skips.append(x)
        if self.downsample:
            x = self.downsamplers_0(x)
            skips.append(x)
        return x, skips


class MidBlock(nnx.Module):
    """ResNet → transformer → ResNet at the lowest resolution (`UNetMidBlock2DCrossAttn`)."""

    def __init__(self, channels: int, config: UNetConfig, rngs: nnx.Rngs):
        make = lambda: ResnetBlock2D(channels, channels, temb_channels=config.time_embed_dim,  # noqa: E731
                                     groups=config.norm_num_groups, eps=config.norm_eps, rngs=rngs)
        self.resnets_0 = make()
        self.attentions_0 = Transformer2D(channels, config, rngs)
        self.resnets_1 = make()

    def __call__(self, x, temb, context):
        return self.resnets_1(self.attentions_0(self.resnets_0(x, temb), context), temb)


class UpBlock(nnx.Module):
    """`layers_per_block + 1` ResNet blocks, each reading one skip connection (concatenated), each followed by a
    transformer when `attention`; then an upsampler unless it is the last level."""

    def __init__(self, c_prev: int, c_out: int, skip_channels: list[int], *, attention: bool, upsample: bool,
                 config: UNetConfig, rngs: nnx.Rngs):
        self.layers, self.attention, self.upsample = len(skip_channels), attention, upsample
        _set_list(self, "resnets", [ResnetBlock2D((c_prev if j == 0 else c_out) + skip, c_out,
                                                  temb_channels=config.time_embed_dim, groups=config.norm_num_groups,
                                                  eps=config.norm_eps, rngs=rngs)
                                    for j, skip in enumerate(skip_channels)])
        if attention:
            _set_list(self, "attentions", [Transformer2D(c_out, config, rngs) for _ in range(self.layers)])
        if upsample:
            self.upsamplers_0 = Upsample2D(c_out, rngs)

    def __call__(self, x, skips, temb, context):
        """skips: this block's skip connections, the one to read first last (popped from the end)."""
        for j in range(self.layers):
            x = jnp.concatenate([x, skips[-1 - j]], axis=-1)
            x = getattr(self, f"resnets_{j}")(x, temb)
            if self.attention:
                x = getattr(self, f"attentions_{j}")(x, context)
        return self.upsamplers_0(x) if self.upsample else x


def skip_channels(config: UNetConfig) -> list[int]:
    """The channels of every skip connection, in the order the down path makes them (conv_in's first)."""
    widths = config.block_out_channels
    out = [widths[0]]
    for level, width in enumerate(widths):
        out += [width] * config.layers_per_block
        if level < len(widths) - 1:
            out.append(width)
    return out


def add_encoder(module: nnx.Module, config: UNetConfig, rngs: nnx.Rngs) -> None:
    """Gives `module` the encoder the UNet and ControlNet share: conv_in, time_embedding, down_blocks_i,
    mid_block."""
    widths = config.block_out_channels
    module.conv_in = conv3x3(config.in_channels, widths[0], rngs)
    module.time_embedding = TimestepEmbedding(widths[0], config.time_embed_dim, rngs)
    c_in = widths[0]
    for level, width in enumerate(widths):
        setattr(module, f"down_blocks_{level}", DownBlock(c_in, width, attention=config.attention[level],
                                                          downsample=level < len(widths) - 1, config=config,
                                                          rngs=rngs))
        c_in = width
    module.mid_block = MidBlock(widths[-1], config, rngs)


def run_encoder(module: nnx.Module, config: UNetConfig, latents, timesteps, context, added=None):
    """(the mid block's output, every skip connection, the time embedding) of `add_encoder`'s modules;
    `added` (ControlNet's hint features) is added to conv_in's output."""
    temb = module.time_embedding(time_features(timesteps, config.block_out_channels[0]).astype(latents.dtype))
    x = module.conv_in(latents)
    if added is not None:
        x = x + added
    skips = [x]
    for level in range(len(config.block_out_channels)):
        x, block_skips = getattr(module, f"down_blocks_{level}")(x, temb, context)
        skips += block_skips
    return module.mid_block(x, temb, context), skips, temb


class UNet(nnx.Module):
    """ε_θ(z_t, t, context, residuals): noisy latents (B, h, w, C) → predicted noise (B, h, w, C).

    `down_residuals` (one per skip connection, `skip_channels`) and `mid_residual` are ControlNet's
    outputs, added to the skip connections and to the mid block's output.
    """

    def __init__(self, config: UNetConfig, rngs: nnx.Rngs):
        self.config = config
        widths = config.block_out_channels
        add_encoder(self, config, rngs)
        skips = skip_channels(config)
        c_prev = widths[-1]
        per_block = config.layers_per_block + 1
        for level, width in enumerate(reversed(widths)):
            mine = skips[len(skips) - per_block * (level + 1):len(skips) - per_block * level][::-1]
            attention = config.attention[len(widths) - 1 - level]
            setattr(self, f"up_blocks_{level}", UpBlock(c_prev, width, mine, attention=attention,
                                                        upsample=level < len(widths) - 1, config=config, rngs=rngs))
            c_prev = width
        self.conv_norm_out = nnx.GroupNorm(widths[0], num_groups=config.norm_num_groups, epsilon=config.norm_eps, use_fast_variance=False,
                                           rngs=rngs)
        self.conv_out = conv3x3(widths[0], config.out_channels, rngs)

    def __call__(self, latents, timesteps, context, down_residuals=None, mid_residual=None):
        """latents (B, h, w, in_channels), timesteps (B,), context (B, T, cross_attention_dim)."""
        config = self.config
        chex.assert_rank([latents, timesteps, context], [4, 1, 3])
        chex.assert_axis_dimension(latents, 3, config.in_channels)
        chex.assert_axis_dimension(context, 2, config.cross_attention_dim)
        if latents.shape[1] % config.downsample_factor or latents.shape[2] % config.downsample_factor:
            raise ValueError(f"latents {latents.shape[1:3]} are not a multiple of the UNet's {config.downsample_factor}")
        x, skips, temb = run_encoder(self, config, latents, timesteps, context)
        if down_residuals is not None:
            if len(down_residuals) != len(skips):
                raise ValueError(f"{len(down_residuals)} ControlNet residuals for {len(skips)} skip connections")
            skips = [s + r for s, r in zip(skips, down_residuals)]
        if mid_residual is not None:
            x = x + mid_residual
        per_block = config.layers_per_block + 1
        for level in range(len(config.block_out_channels)):
            x = getattr(self, f"up_blocks_{level}")(x, skips[len(skips) - per_block:], temb, context)
            skips = skips[:len(skips) - per_block]
        return self.conv_out(nnx.silu(self.conv_norm_out(x)))
