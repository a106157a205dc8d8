"""Vision Transformer with a linear regression head (Stage I: 5-channel dual-cue input → (d̂, ŝ, ĉ)).

Parameter names and layouts follow big_vision's ViT (`embedding`, `pos_embedding`, `cls`,
`Transformer/encoderblock_i/{LayerNorm_0, MultiHeadDotProductAttention_0, LayerNorm_1, MlpBlock_0}`,
`Transformer/encoder_norm`, `head`), so big_vision checkpoints in `.npz` map onto it, and the published AugReg
files (vision_transformer's older names, `from_vit_jax_name`) too (`load_big_vision_npz`).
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
    # GELU's tanh approximation, as big_vision and vision_transformer (Flax's default), which trained the AugReg
    # weights; False: the exact (erf) one (timm's). They differ by < 1e-3 per activation
    approximate_gelu: bool = False

    @property
    def grid(self) -> int:
        if self.image_px is None:
            raise UserError("ViTConfig.image_px is unset; build the model through its stage (or set it)")
        if self.image_px % self.patch_px:
            raise UserError(f"image_px={self.image_px} is not a multiple of patch_px={self.patch_px}")
        return self.image_px // self.patch_px


class MlpBlock(nnx.Module):
    def __init__(self, width: int, mlp_dim: int, rngs: nnx.Rngs, *, approximate_gelu: bool = False):
        self.Dense_0 = nnx.Linear(width, mlp_dim, rngs=rngs)
        self.Dense_1 = nnx.Linear(mlp_dim, width, rngs=rngs)
        self.approximate_gelu = approximate_gelu

    def __call__(self, x):
        return self.Dense_1(nnx.gelu(self.Dense_0(x), approximate=self.approximate_gelu))


class EncoderBlock(nnx.Module):
    def __init__(self, width: int, heads: int, mlp_dim: int, rngs: nnx.Rngs, *, approximate_gelu: bool = False):
        self.LayerNorm_0 = nnx.LayerNorm(width, epsilon=1e-6, rngs=rngs)
        self.MultiHeadDotProductAttention_0 = nnx.MultiHeadAttention(
            num_heads=heads, in_features=width, qkv_features=width, decode=False, rngs=rngs)
        self.LayerNorm_1 = nnx.LayerNorm(width, epsilon=1e-6, rngs=rngs)
        self.MlpBlock_0 = MlpBlock(width, mlp_dim, rngs, approximate_gelu=approximate_gelu)

    def __call__(self, x):
        y = self.LayerNorm_0(x)
        x = x + self.MultiHeadDotProductAttention_0(y, y, y)
        return x + self.MlpBlock_0(self.LayerNorm_1(x))


class Transformer(nnx.Module):
    def __init__(self, width, depth, heads, mlp_dim, rngs, *, approximate_gelu: bool = False):
        self.blocks = nnx.List([EncoderBlock(width, heads, mlp_dim, rngs, approximate_gelu=approximate_gelu)
                                for _ in range(depth)])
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
        self.Transformer = Transformer(width, depth, heads, mlp_dim, rngs, approximate_gelu=config.approximate_gelu)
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


# the published AugReg / original ViT `.npz` files (google-research/vision_transformer) keep pre-linen Flax names:
# one index counter per block, and the position embedding inside the encoder, with a row for the class token
_VIT_JAX_BLOCK = {"LayerNorm_0": "LayerNorm_0", "MultiHeadDotProductAttention_1": "MultiHeadDotProductAttention_0",
                  "LayerNorm_2": "LayerNorm_1", "MlpBlock_3": "MlpBlock_0"}
VIT_JAX_POS = "Transformer/posembed_input/pos_embedding"


def from_vit_jax_name(name: str) -> str:
    """A vision_transformer (AugReg) array name → big_vision's: `encoderblock_i/MlpBlock_3` → `MlpBlock_0`,
    `Transformer/posembed_input/pos_embedding` → `pos_embedding`; others are the same."""
    if name == VIT_JAX_POS:
        return "pos_embedding"
    parts = name.split("/")
    if len(parts) > 2 and parts[0] == "Transformer" and parts[1].startswith("encoderblock_"):
        parts[2] = _VIT_JAX_BLOCK.get(parts[2], parts[2])
    return "/".join(parts)


def big_vision_arrays(weights: dict) -> tuple[dict, str]:
    """(big_vision-named arrays, the layout they came in: "big_vision" or "vit_jax") of a ViT checkpoint. The
    vit_jax layout adds its position embedding after the class token is prepended; big_vision before: the class
    token's row is folded into the class token, which computes the same."""
    layout = "vit_jax" if VIT_JAX_POS in weights else "big_vision"
    out = {from_vit_jax_name(k) if layout == "vit_jax" else k: v for k, v in weights.items()
           if not k.startswith("pre_logits/")}
    if "Transformer/pos_embedding" in out:  # big_vision's own files before 2022
        out["pos_embedding"] = out.pop("Transformer/pos_embedding")
    if "pos_embedding" not in out:
        return out, layout
    pos = np.asarray(out["pos_embedding"], np.float32)
    if "cls" in out and int(np.sqrt(pos.shape[1] - 1)) ** 2 == pos.shape[1] - 1:
        out["cls"] = np.asarray(out["cls"], np.float32) + pos[:, :1]
        out["pos_embedding"] = pos[:, 1:]
    return out, layout


def load_big_vision_npz(model: ViT, path: str | os.PathLike, *, load_head: bool = False) -> dict:
    """Loads a ViT `.npz` into `model` in place, in big_vision's layout or the published AugReg files' (vit_jax's,
    `big_vision_arrays`); returns a report of what changed.

    The patch embedding is widened from the checkpoint's channels (3, RGB) to the model's (5): RGB
    weights are copied, the extra (displacement) channels start at zero, so the pretrained network
    sees the source image exactly as before. The position embedding is resized bilinearly when the
    patch grid differs. The head is kept as initialised unless `load_head` (output counts differ).
    """
    path = Path(path)
    raw = {k.replace(".", "/"): v for k, v in load_npz(path, what="pretrained weights").items()}
    weights, layout = big_vision_arrays(raw)
    graphdef, state = nnx.split(model, nnx.Param)
    flat = nnx.to_flat_state(state)
    report = {"layout": layout, "loaded": 0, "widened": [], "resized": [], "kept": []}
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
            side_in, side_out = int(round(np.sqrt(theirs.shape[1]))), model.config.grid
            if side_in ** 2 != theirs.shape[1]:
                raise UserError(f"{path}: pos_embedding {theirs.shape} is not a square grid of patches")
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
