"""A small ResNet regressor: the paper's ablation baseline (RGB source ‖ target → pose), in Flax NNX.

GroupNorm instead of BatchNorm keeps the model a function of its parameters alone (no batch
statistics to thread through the jitted step), which is also what makes it shardable without care.
"""

from __future__ import annotations

import dataclasses

from flax import nnx

from dreamnav_jax.errors import UserError


@dataclasses.dataclass(frozen=True)
class ResNetConfig:
    widths: tuple = (32, 64, 128, 256)  # per stage; each stage after the first halves the resolution
    blocks: tuple = (2, 2, 2, 2)  # ResNet-18's layout
    # None: the stage that builds the model sets them (e.g. `coarse.model.build_model`), from its own config
    in_channels: int | None = None
    outputs: int | None = None
    groups: int = 8


class ResidualBlock(nnx.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, groups: int, rngs: nnx.Rngs):
        self.conv_0 = nnx.Conv(c_in, c_out, (3, 3), strides=(stride, stride), use_bias=False, rngs=rngs)
        self.norm_0 = nnx.GroupNorm(c_out, num_groups=groups, rngs=rngs)
        self.conv_1 = nnx.Conv(c_out, c_out, (3, 3), use_bias=False, rngs=rngs)
        # the second norm starts at zero: each block begins as the identity (Goyal et al.)
        self.norm_1 = nnx.GroupNorm(c_out, num_groups=groups, scale_init=nnx.initializers.zeros, rngs=rngs)
        self.project = (nnx.Conv(c_in, c_out, (1, 1), strides=(stride, stride), use_bias=False, rngs=rngs)
                        if stride != 1 or c_in != c_out else None)

    def __call__(self, x):
        y = nnx.relu(self.norm_0(self.conv_0(x)))
        y = self.norm_1(self.conv_1(y))
        return nnx.relu(y + (x if self.project is None else self.project(x)))


class ResNet(nnx.Module):
    """images (B, H, W, C) → outputs (B, config.outputs)."""

    def __init__(self, config: ResNetConfig, rngs: nnx.Rngs):
        if len(config.widths) != len(config.blocks):
            raise UserError(f"ResNet widths {config.widths} and blocks {config.blocks} differ in length")
        if config.in_channels is None or config.outputs is None:
            raise UserError("ResNetConfig in_channels / outputs unset; build the model through its stage (or set them)")
        self.config = config
        self.stem = nnx.Conv(config.in_channels, config.widths[0], (7, 7), strides=(2, 2), use_bias=False, rngs=rngs)
        self.stem_norm = nnx.GroupNorm(config.widths[0], num_groups=config.groups, rngs=rngs)
        blocks, c_in = [], config.widths[0]
        for stage, (width, count) in enumerate(zip(config.widths, config.blocks)):
            for i in range(count):
                blocks.append(ResidualBlock(c_in, width, 2 if (i == 0 and stage > 0) else 1, config.groups, rngs))
                c_in = width
        self.blocks = nnx.List(blocks)
        self.head = nnx.Linear(c_in, config.outputs, kernel_init=nnx.initializers.zeros, rngs=rngs)

    def __call__(self, images):
        x = nnx.relu(self.stem_norm(self.stem(images)))
        for block in self.blocks:
            x = block(x)
        return self.head(x.mean(axis=(1, 2)))
