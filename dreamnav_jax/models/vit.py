"""Vision Transformer with a linear regression head (Stage I: 5-channel dual-cue input → (d̂, ŝ, ĉ)).

Parameter names and layouts follow big_vision's ViT (`embedding`, `pos_embedding`, `cls`,
`Transformer/encoderblock_i/{LayerNorm_0, MultiHeadDotProductAttention_0, LayerNorm_1, MlpBlock_0}`,
`Transformer/encoder_norm`, `head`), so AugReg checkpoints in `.npz` map onto it (`load_big_vision_npz`).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import load_npz

# width, depth, heads, mlp dim; "mu" (a CPU run of minutes) and "nano" (tests) are ours
VARIANTS = {"nano": (32, 2, 2, 64), "mu": (96, 4, 4, 384), "Ti": (192, 12, 3, 768), "S": (384, 12, 6, 1536), "B": (768, 12, 12, 3072)}


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    variant: str = "S"
    patch_px: int = 16
    # None: the stage that builds the model sets them (e.g. `coarse.model.build_model`), from its own config
    image_px: int | None = None
    in_channels: int | None = None
    outputs: int | None = None
    pool: str = "tok"  # "tok": the class token, as AugReg; "gap": mean of the patch tokens

    @property
    def grid(self) -> int:
        if self.image_px is None:
            raise UserError("ViTConfig.image_px is unset; build the model through its stage (or set it)")
        if self.image_px % self.patch_px:
            raise UserError(f"image_px={self.image_px} is not a multiple of patch_px={self.patch_px}")
        return self.image_px // self.patch_px


class MlpBlock(nnx.Module):
    def __init__(self, width: int, mlp_dim: int, rngs: nnx.Rngs):
        self.Dense_0 = nnx.Linear(width, mlp_dim, rngs=rngs)
        self.Dense_1 = nnx.Linear(mlp_dim, width, rngs=rngs)

    def __call__(self, x):
        return self.Dense_1(nnx.gelu(self.Dense_0(x), approximate=False))


class EncoderBlock(nnx.Module):
    def __init__(self, width: int, heads: int, mlp_dim: int, rngs: nnx.Rngs):
        self.LayerNorm_0 = nnx.LayerNorm(width, epsilon=1e-6, rngs=rngs)
        self.MultiHeadDotProductAttention_0 = nnx.MultiHeadAttention(
            num_heads=heads, in_features=width, qkv_features=width, decode=False, rngs=rngs)
        self.LayerNorm_1 = nnx.LayerNorm(width, epsilon=1e-6, rngs=rngs)
        self.MlpBlock_0 = MlpBlock(width, mlp_dim, rngs)

    def __call__(self, x):
        y = self.LayerNorm_0(x)
        x = x + self.MultiHeadDotProductAttention_0(y, y, y)
        return x + self.MlpBlock_0(self.LayerNorm_1(x))


class Transformer(nnx.Module):
    def __init__(self, width, depth, heads, mlp_dim, rngs):
        self.blocks = nnx.List([EncoderBlock(width, heads, mlp_dim, rngs) for _ in range(depth)])
        self.encoder_norm = nnx.LayerNorm(width, epsilon=1e-6, rngs=rngs)

    def __call__(self, x):
        for block in self.blocks:
            x = block(x)
        return self.encoder_norm(x)


class ViT(nnx.Module):
    """images (B, H, W, C) → outputs (B, config.outputs)."""

    def __init__(self, config: ViTConfig, rngs: nnx.Rngs):
        if config.variant not in VARIANTS:
            raise UserError(f"ViT variant {config.variant!r} is not one of {', '.join(VARIANTS)}")
        unset = [f for f in ("image_px", "in_channels", "outputs") if getattr(config, f) is None]
        if unset:
            raise UserError(f"ViTConfig {', '.join(unset)} unset; build the model through its stage (or set them)")
        width, depth, heads, mlp_dim = VARIANTS[config.variant]
        self.config = config
        p = config.patch_px
        self.embedding = nnx.Conv(config.in_channels, width, (p, p), strides=(p, p), padding="VALID", rngs=rngs)
        self.pos_embedding = nnx.Param(0.02 * jax.random.normal(rngs.params(), (1, config.grid ** 2, width)))
        self.cls = nnx.Param(jnp.zeros((1, 1, width)))
        self.Transformer = Transformer(width, depth, heads, mlp_dim, rngs)
        # a zero-initialised head starts every prediction at (0, 0, 0), as big_vision's head_zeroinit
        self.head = nnx.Linear(width, config.outputs, kernel_init=nnx.initializers.zeros, rngs=rngs)

    def __call__(self, images):
        x = self.embedding(images)
        b, gh, gw, d = x.shape
        x = x.reshape(b, gh * gw, d) + self.pos_embedding[...]
        if self.config.pool == "tok":
            x = jnp.concatenate([jnp.broadcast_to(self.cls[...], (b, 1, d)), x], axis=1)
        x = self.Transformer(x)
        pooled = x[:, 0] if self.config.pool == "tok" else x.mean(axis=1)
        return self.head(pooled)


def big_vision_name(path: tuple) -> str:
    """Our parameter path → big_vision's name, e.g. ('Transformer', 'blocks', 0, 'LayerNorm_0', 'scale')."""
    parts = [str(p) for p in path]
    if parts[:2] == ["Transformer", "blocks"]:
        parts = ["Transformer", f"encoderblock_{parts[2]}", *parts[3:]]
    return "/".join(parts)


def load_big_vision_npz(model: ViT, path: str | os.PathLike, *, load_head: bool = False) -> dict:
    """Loads a big_vision / AugReg ViT `.npz` into `model` in place; returns a report of what changed.

    The patch embedding is widened from the checkpoint's channels (3, RGB) to the model's (5): RGB
    weights are copied, the extra (displacement) channels start at zero, so the pretrained network
    sees the source image exactly as before. The position embedding is resized bilinearly when the
    patch grid differs. The head is kept as initialised unless `load_head` (output counts differ).
    """
    path = Path(path)
    weights = {k.replace(".", "/"): v for k, v in load_npz(path, what="pretrained weights").items()}
    graphdef, state = nnx.split(model, nnx.Param)
    flat = nnx.to_flat_state(state)
    report = {"loaded": 0, "widened": [], "resized": [], "kept": []}
    new_values = {}
    for key_path, variable in flat:
        name = big_vision_name(key_path)
        ours = variable.get_value()
        if name.startswith("head/") and not load_head:
            report["kept"].append(name)
            continue
        if name not in weights:
            raise UserError(f"{path}: no array {name!r} for this {model.config.variant} model (has e.g. {sorted(weights)[:3]})")
        theirs = np.asarray(weights[name], np.float32)
        if name == "embedding/kernel" and theirs.shape[2] != ours.shape[2]:
            widened = np.zeros(ours.shape, np.float32)
            channels = min(theirs.shape[2], ours.shape[2])
            widened[:, :, :channels] = theirs[:, :, :channels]
            theirs = widened
            report["widened"].append(name)
        if name == "pos_embedding" and theirs.shape != ours.shape:
            if int(np.sqrt(theirs.shape[1] - 1)) ** 2 == theirs.shape[1] - 1:
                theirs = theirs[:, 1:]  # vit_jax-style checkpoints carry the class token's row first
            side_in, side_out = int(round(np.sqrt(theirs.shape[1]))), model.config.grid
            grid = theirs.reshape(side_in, side_in, -1)
            theirs = np.asarray(jax.image.resize(grid, (side_out, side_out, grid.shape[-1]), "bilinear")).reshape(ours.shape)
            report["resized"].append(name)
        if theirs.shape != ours.shape:
            raise UserError(f"{path}: {name} has shape {theirs.shape}, this model needs {ours.shape}")
        new_values[key_path] = jnp.asarray(theirs, ours.dtype)
        report["loaded"] += 1
    for key_path, variable in flat:
        if key_path in new_values:
            variable.set_value(new_values[key_path])
    nnx.update(model, nnx.from_flat_state(flat))
    return report
