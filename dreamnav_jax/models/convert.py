"""Pretrained Stable Diffusion weights into this project's VAE, UNet and ControlNet.

    report = load_weights(unet, "unet/diffusion_pytorch_model.safetensors", kind="unet")

Reads `.safetensors` files (float32, float16 or bfloat16, memory-mapped) in either layout:
- diffusers' (`AutoencoderKL`, `UNet2DConditionModel`, `ControlNetModel`: `down_blocks.0.resnets.1.conv1.weight`),
  also the VAE's older attention names (`query`, `key`, `value`, `proj_attn`);
- the original single-file one (LDM: SD-1.5's `v1-5-pruned-emaonly.safetensors`, which holds the UNet under
  `model.diffusion_model.` and the VAE under `first_stage_model.`; lllyasviel's ControlNets under
  `control_model.`), named by `ldm_names`.

Our modules carry diffusers' names with list indices as suffixes (`down_blocks_0/resnets_1/conv1/kernel`), so a
diffusers key is ours with `_i/` for `.i.`; convolution kernels go from PyTorch's OIHW to HWIO, linear ones are
transposed, norm weights are `scale`. The load is all or nothing: every parameter of the module must come from
the file with its exact shape, and every tensor of the file (under the model's prefix) must be used, except the
parameter paths the caller names in `allow` (regexes; e.g. the cross-attention's key/value projections when the
context tokens are not SD's 768 wide), which keep their initial values and are reported. Pickled checkpoints
(`.ckpt`, `.pt`, `.pth`, `.bin`) are refused: nothing here unpickles.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Iterable

import jax
import ml_dtypes
import numpy as np
from flax import nnx

from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import parse_json
from dreamnav_jax.models.ldm_names import LDM_PREFIXES, unet_key_to_ldm, vae_key_to_ldm

KINDS = ("unet", "controlnet", "vae")
PICKLE_SUFFIXES = (".ckpt", ".pt", ".pth", ".bin", ".pkl")
_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "BF16": ml_dtypes.bfloat16,
           "I64": np.int64, "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_}
# markers of each layout, by model kind: a key that only that layout has
_DIFFUSERS_MARKER = {"unet": "time_embedding.linear_1.weight", "controlnet": "controlnet_cond_embedding.conv_in.weight",
                     "vae": "encoder.down_blocks.0.resnets.0.norm1.weight"}
_LDM_MARKER = {"unet": "input_blocks.0.0.weight", "controlnet": "input_hint_block.0.weight",
               "vae": "encoder.down.0.block.0.norm1.weight"}
_OLD_VAE_ATTENTION = {"query": "to_q", "key": "to_k", "value": "to_v", "proj_attn": "to_out.0"}


def _convert_hint(path: Path) -> str:
    out = path.with_suffix(".safetensors")
    return (f"convert it once where PyTorch is installed: python -c \"import torch; from safetensors.torch import "
            f"save_file; sd = torch.load('{path}', map_location='cpu', weights_only=True); sd = sd.get('state_dict', sd); "
            f"save_file({{k: v.contiguous() for k, v in sd.items()}}, '{out}')\" (weights_only=True refuses code in "
            "the pickle)")


def read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """name → array (memory-mapped, read-only) of a `.safetensors` file; pickles and damaged files refused."""
    path = Path(path)
    if path.suffix.lower() in PICKLE_SUFFIXES:
        raise UserError(f"{path}: a pickled PyTorch checkpoint; this project reads only .safetensors. "
                        + _convert_hint(path))
    if not path.is_file():
        raise UserError(f"{path}: no such weights file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if head[:2] == b"PK" or head[:1] == b"\x80":
            raise UserError(f"{path}: a pickled PyTorch checkpoint (zip or pickle), not safetensors. "
                            + _convert_hint(path))
        header_len = int.from_bytes(head, "little") if len(head) == 8 else -1
        if not 2 <= header_len <= min(size - 8, 100_000_000):
            raise UserError(f"{path}: not a safetensors file ({size} bytes; its header length reads {header_len})")
        try:
            header = parse_json(f.read(header_len), where=str(path), what="its header")
        except UserError as e:
            raise UserError(f"{path}: not a safetensors file ({str(e).removeprefix(f'{path}: ')})") from None
    if not isinstance(header, dict):
        raise UserError(f"{path}: not a safetensors file (its header is not a JSON object)")
    start = 8 + header_len
    data = np.memmap(path, np.uint8, mode="r", offset=start) if size > start else np.zeros(0, np.uint8)
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            dtype, shape, (begin, end) = np.dtype(_DTYPES[info["dtype"]]), tuple(info["shape"]), info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise UserError(f"{path}: tensor {name!r} has an unreadable entry {str(info)[:200]}") from None
        def natural(value):
            return isinstance(value, int) and not isinstance(value, bool) and value >= 0
        if not (all(map(natural, shape)) and natural(begin) and natural(end) and begin <= end):
            raise UserError(f"{path}: tensor {name!r} has a shape {list(shape)[:8]} or offsets {[begin, end]} that are "
                            "not whole numbers >= 0 in order; the file is damaged")
        if end > data.size or end - begin != dtype.itemsize * math.prod(shape):  # Python ints: no overflow
            raise UserError(f"{path}: tensor {name!r} needs bytes {begin}..{end} of {data.size}: the file is "
                            "truncated or damaged; download it again")
        out[name] = data[begin:end].view(dtype).reshape(shape)
    return out


def _find_prefix(tensors: dict, marker: str, kind: str, path) -> str | None:
    """The prefix under which `marker` appears (e.g. 'model.diffusion_model.'), None when it does not."""
    prefixes = sorted({k[:-len(marker)] for k in tensors if k.endswith(marker) and (k == marker or
                                                                                  k[:-len(marker)].endswith("."))})
    if kind == "unet":  # a ControlNet's file has input_blocks too
        prefixes = [p for p in prefixes if p + _LDM_MARKER["controlnet"] not in tensors]
    if len(prefixes) > 1:
        preferred = [p for p in prefixes if p == LDM_PREFIXES[kind]]
        if not preferred:
            raise UserError(f"{path}: several {kind}s in one file, under {prefixes}; pass prefix=")
        prefixes = preferred
    return prefixes[0] if prefixes else None


def detect_layout(tensors: dict, kind: str, path="the weights") -> tuple[str, str]:
    """("diffusers" | "ldm", prefix) of the `kind` model in `tensors`."""
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r} is not one of {KINDS}")
    for layout, markers in (("diffusers", _DIFFUSERS_MARKER), ("ldm", _LDM_MARKER)):
        prefix = _find_prefix(tensors, markers[kind], kind, path)
        if prefix is not None:
            if layout == "diffusers" and kind == "unet" and prefix + _DIFFUSERS_MARKER["controlnet"] in tensors:
                continue  # a diffusers ControlNet, not a UNet
            return layout, prefix
    some = ", ".join(sorted(tensors)[:3])
    raise UserError(f"{path}: no {kind} in diffusers' or the original layout (no '{_DIFFUSERS_MARKER[kind]}' or "
                    f"'{_LDM_MARKER[kind]}'; it holds e.g. {some})")


def diffusers_name(path: Iterable) -> str:
    """Our parameter path → diffusers' key: ('down_blocks_0', 'resnets_1', 'conv1', 'kernel') →
    'down_blocks.0.resnets.1.conv1.weight'. (`linear_1`, `linear_2` are diffusers' own names.)"""
    parts = []
    for segment in map(str, path):
        m = re.fullmatch(r"(.+?)_(\d+)", segment)
        parts += [m[1], m[2]] if m and not segment.startswith("linear_") else [segment]
    parts[-1] = {"kernel": "weight", "scale": "weight"}.get(parts[-1], parts[-1])
    return ".".join(parts)


def source_name(path: tuple, kind: str, layout: str, prefix: str, config) -> str:
    """The key a parameter of ours has in a file of `layout`. `config`: the module's UNetConfig or VAEConfig."""
    name = diffusers_name(path)
    if layout == "ldm":
        if kind == "vae":
            name = vae_key_to_ldm(name, len(config.block_out_channels))
        else:
            name = unet_key_to_ldm(name, config.layers_per_block, tuple(config.attention))
    return prefix + name


def plan(flat_state, kind: str, layout: str, prefix: str, config) -> list[tuple[str, str]]:
    """(our path, the file's key) of each entry of `nnx.to_flat_state(...)` (concrete or `abstract_module`'s)."""
    return [("/".join(map(str, key_path)), source_name(key_path, kind, layout, prefix, config))
            for key_path, _ in flat_state]


class _OneKey:
    """The `rngs` an abstract module is built with (`abstract_module`): one fixed key for every draw, since only
    shapes come out. `nnx.Rngs` counts its draws in an array that is traced there, and each count's update reads the
    tracer's `sharding` (flax's `Variable.set_value`), whose error message JAX builds by walking every operation
    traced so far: quadratic in the parameters. For the tiny reference UNet's 686 tensors: 30 s with `nnx.Rngs`, 5 s
    with this (jax 0.10.2, flax 0.12.8)."""

    def __init__(self):
        self._key = jax.random.key(0)

    def params(self):
        return self._key


def abstract_module(build) -> nnx.Module:
    """`build(rngs)`'s module with shapes and no values (`nnx.eval_shape`), for `load_weights` to fill. `rngs` has
    only `params()`, the one stream our modules draw from."""
    return nnx.eval_shape(lambda: build(_OneKey()))


def to_ours(value: np.ndarray, shape: tuple) -> np.ndarray:
    """A PyTorch tensor in our layout: conv OIHW → HWIO; linear (out, in) → (in, out), also from a 1×1 conv."""
    value = np.asarray(value)
    if len(shape) == 4 and value.ndim == 4:
        return value.transpose(2, 3, 1, 0)
    if len(shape) == 2 and value.ndim == 4 and value.shape[2:] == (1, 1):
        value = value[:, :, 0, 0]
    if len(shape) == 2 and value.ndim == 2:
        return value.T
    return value


def load_weights(module: nnx.Module, weights: str | os.PathLike | dict, *, kind: str, allow: Iterable[str] = (),
                 prefix: str | None = None, config=None) -> dict:
    """Loads a pretrained `kind` ("unet", "controlnet" or "vae") into `module` in place.

    `module` may be abstract (`abstract_module`), so that no random initialisation is paid for what the file
    fills; it then has no initial values to keep. weights: a `.safetensors` path, or name → array. allow: regexes over our parameter paths ('/'-joined) that
    may be missing from the file or differ in shape; they keep their values. config: the module's UNetConfig
    or VAEConfig (default: `module.config`, or `module.unet_config` for a ControlNet).
    Returns {"layout", "prefix", "loaded", "kept": [...], "missing", "unexpected", "mismatched": [...]}; any
    missing, unexpected or mismatched entry outside `allow` is a UserError listing them."""
    where = str(weights) if not isinstance(weights, dict) else f"the {kind} weights"
    tensors = read_safetensors(weights) if not isinstance(weights, dict) else weights
    layout, found_prefix = detect_layout(tensors, kind, where)
    prefix = found_prefix if prefix is None else prefix
    if config is None:
        config = module.unet_config if kind == "controlnet" else module.config
    if kind == "vae" and layout == "diffusers":
        tensors = {_renamed_old_attention(k): v for k, v in tensors.items()}
    allowed = [re.compile(p) for p in allow]
    is_allowed = lambda name: any(p.fullmatch(name) for p in allowed)  # noqa: E731
    graphdef, state = nnx.split(module, nnx.Param)
    flat = nnx.to_flat_state(state)
    report = {"layout": layout, "prefix": prefix, "loaded": 0, "kept": [], "missing": [], "unexpected": [],
              "mismatched": []}
    used, new_values, kept_abstract = set(), {}, []
    for (key_path, variable), (ours, source) in zip(flat, plan(flat, kind, layout, prefix, config)):
        target = variable.get_value()
        if source in tensors:
            used.add(source)
            value = to_ours(tensors[source], target.shape)
            if value.shape == target.shape:
                value = np.asarray(value, np.float32)
                if not np.isfinite(value).all():  # a NaN or inf would train and report nan, and exit 0
                    bad = int(value.size - np.isfinite(value).sum())
                    raise UserError(f"{where}: tensor {source} holds {bad} non-finite value(s) (NaN or inf) of "
                                    f"{value.size}; these weights cannot be used")
                new_values[key_path] = value.astype(target.dtype)
                report["loaded"] += 1
                continue
            problem, entry = "mismatched", f"{ours}: file {source} {tuple(tensors[source].shape)}, model {tuple(target.shape)}"
        else:
            problem, entry = "missing", f"{ours} (file: {source})"
        if is_allowed(ours):
            report["kept"].append(entry)
            if isinstance(target, jax.ShapeDtypeStruct):
                kept_abstract.append(entry)
        else:
            report[problem].append(entry)
    report["unexpected"] = sorted(k for k in tensors if k.startswith(prefix) and k not in used
                                  and not _ignored(k[len(prefix):], layout))
    if kept_abstract:
        raise UserError(f"{where}: {len(kept_abstract)} parameters to keep at their initial values have none, the "
                        f"module being abstract (abstract_module), e.g. {kept_abstract[0]}: build it for real to keep some")
    problems = [(what, report[what]) for what in ("missing", "unexpected", "mismatched") if report[what]]
    if problems:
        lines = "; ".join(f"{len(items)} {what} (e.g. {', '.join(items[:3])})" for what, items in problems)
        raise UserError(f"{where}: does not fit this {kind} ({layout} layout, prefix {prefix!r}): {lines}. Use the "
                        f"model config the weights were made for, or name the parameters expected to differ in allow=")
    for key_path, variable in flat:
        if key_path in new_values:
            variable.set_value(new_values[key_path])
    nnx.update(module, nnx.from_flat_state(flat))
    return report


def _renamed_old_attention(key: str) -> str:
    """diffusers' VAE attention before 0.14 (`mid_block.attentions.0.query.weight`) → today's names."""
    m = re.fullmatch(r"(.*mid_block\.attentions\.0\.)(query|key|value|proj_attn)(\.(?:weight|bias))", key)
    return f"{m[1]}{_OLD_VAE_ATTENTION[m[2]]}{m[3]}" if m else key


def _ignored(key: str, layout: str) -> bool:
    """Tensors of a checkpoint that are not parameters of ours: buffers and the training's bookkeeping."""
    return key.endswith(("num_batches_tracked", "position_ids")) or (layout == "ldm" and key.startswith("model_ema"))


def describe(report: dict) -> str:
    """One line of a load report, for logs."""
    kept = f", {len(report['kept'])} kept at their initial values ({', '.join(report['kept'][:3])})" if report["kept"] else ""
    return f"{report['loaded']} tensors loaded ({report['layout']} layout){kept}"
