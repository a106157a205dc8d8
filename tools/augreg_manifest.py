"""Writes `tests/fixtures/parity/augreg_vit_manifest.json`: every array name and shape of the published AugReg ViT-S/16
and ViT-B/16 `.npz` checkpoints (ImageNet-21k, 224 px), from the code that wrote them, with no weights. Not run by
`make test`. Needs the project's venv (JAX, Flax) and a checkout of google-research/vision_transformer:

    .venv/bin/python tools/augreg_manifest.py /path/to/vision_transformer

The model is `vit_jax.models_vit.VisionTransformer` at `vit_jax/configs/models.py`'s S/16 and B/16 sizes, built with
`jax.eval_shape`. Its Flax-linen names are turned into the checkpoints' older names (one index counter per parent
module, pre-linen Flax's: `LayerNorm_0, MultiHeadDotProductAttention_1, LayerNorm_2, MlpBlock_3`), and
`flax.training.checkpoints.convert_pre_linen`, which `vit_jax.checkpoint.load` applies to every npz it reads, must
turn them back: the names are the files' own.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax import traverse_util
from flax.training import checkpoints

OUT = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "parity" / "augreg_vit_manifest.json"
SIZES = {"S/16": (384, 1536, 6, 12), "B/16": (768, 3072, 12, 12)}  # vit_jax/configs/models.py
NUM_CLASSES = 21843  # the ImageNet-21k checkpoints (augreg's `i21k` files); fine-tuned ones differ in head only


def pre_linen(tree: dict, path: tuple, calls: list) -> dict:
    """linen's per-type indices → pre-linen's one counter per parent, over the children that hold parameters, in the
    order they were first called (`calls`; pre-linen dropout was a function, not a module, so it took no index)."""
    children = [c[len(path)] for c in calls if len(c) == len(path) + 1 and c[:len(path)] == path and c[-1] in tree]
    order = list(dict.fromkeys(children)) + sorted(set(tree) - set(children))
    out = {}
    for i, name in enumerate(order):
        new = re.sub(r"_\d+$", f"_{i}", name) if re.fullmatch(r"[A-Z]\w*_\d+", name) else name
        out[new] = pre_linen(tree[name], path + (name,), calls) if isinstance(tree[name], dict) else tree[name]
    return out


class Patches:
    size = (16, 16)


def main(repo: str) -> None:
    sys.path.insert(0, repo)
    from vit_jax import models_vit

    manifest = {}
    for name, (width, mlp, heads, layers) in SIZES.items():
        model = models_vit.VisionTransformer(
            num_classes=NUM_CLASSES, patches=Patches(), hidden_size=width,
            transformer=dict(mlp_dim=mlp, num_heads=heads, num_layers=layers, attention_dropout_rate=0.0,
                             dropout_rate=0.0), classifier="token", representation_size=None)
        calls = []

        def record(next_fun, args, kwargs, context):
            if context.method_name == "__call__":
                calls.append(tuple(context.module.path))
            return next_fun(*args, **kwargs)

        with nn.intercept_methods(record):
            shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 224, 224, 3)), train=False))
        linen = jax.tree.map(lambda s: list(s.shape), shapes["params"])
        old = {block: pre_linen(children, ("Transformer", block), calls) if block.startswith("encoderblock_")
               else children for block, children in linen["Transformer"].items()}
        old = {**linen, "Transformer": old}
        if checkpoints.convert_pre_linen(old) != linen:
            raise SystemExit(f"{name}: flax's convert_pre_linen does not give the linen names back")
        flat = traverse_util.flatten_dict(old, sep="/")
        manifest[name] = dict(sorted(flat.items()))
        print(f"ViT-{name}: {len(flat)} arrays")
    OUT.write_text(json.dumps(manifest, indent=0) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.1f} KiB)")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
