"""Parameters and the optimizer both stages share: rules by parameter path (weight decay now, freezing and LoRA
later), the optimizer with its schedule, frozen gradients, and mixed precision (float32 master weights, optimizer
and loss; the network's arithmetic in bfloat16 on request)."""

from __future__ import annotations

import re
from typing import Any, Sequence

import jax
import optax

from dreamnav_jax.errors import UserError


def param_path(key_path: Sequence) -> str:
    """A pytree key path as 'a/b/0/kernel' (NNX's trailing '.value' dropped)."""
    parts = [str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in key_path]
    if parts and parts[-1] == "value":
        parts.pop()
    return "/".join(parts)


def label_params(params, rules: Sequence[tuple[str, Any]], default: Any):
    """A pytree like `params` holding, per leaf, the label of the first rule whose regex fully matches
    the leaf's path (`param_path`), or `default`. Rules are (regex, label) pairs, as big_vision's."""
    compiled = [(re.compile(pattern), label) for pattern, label in rules]

    def label(key_path, _):
        path = param_path(key_path)
        return next((lab for pattern, lab in compiled if pattern.fullmatch(path)), default)

    return jax.tree_util.tree_map_with_path(label, params)


DECAY_RULES = ((r"(.*/)?kernel", True),)  # decay the weights of dense and conv layers only, as big_vision


def decay_mask(params):
    """True for the leaves weight decay applies to (`DECAY_RULES`): kernels, not biases, norms or embeddings."""
    return label_params(params, DECAY_RULES, False)


def trainable_mask(params, trainable: Sequence[str] | None):
    """"train" or "frozen" per leaf: the leaves whose paths fully match a regex of `trainable` train
    (None: every leaf)."""
    if trainable is None:
        return jax.tree.map(lambda _: "train", params)
    return label_params(params, [(pattern, "train") for pattern in trainable], "frozen")


def make_optimizer(params, *, learning_rate: float, warmup_steps: int, steps: int, weight_decay: float,
                   grad_clip: float, trainable: Sequence[str] | None = None) -> optax.GradientTransformation:
    """AdamW with linear warm-up and cosine decay to 1 % of the peak, clipped by global norm, decay masked.

    `trainable`: regexes of the parameter paths that train (`trainable_mask`); the others get exactly
    zero updates and keep no optimizer state. None: all train.
    """
    schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, warmup_steps, max(steps, warmup_steps + 1),
                                                  end_value=0.01 * learning_rate)
    adamw = optax.chain(optax.clip_by_global_norm(grad_clip),
                        optax.adamw(schedule, weight_decay=weight_decay, mask=decay_mask))
    if trainable is None:
        return adamw
    mask = trainable_mask(params, trainable)
    if "train" not in jax.tree.leaves(mask):
        raise UserError(f"no parameter path matches the trainable rules {list(trainable)}: nothing would train")
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, mask)


def stop_frozen_gradients(params, trainable: Sequence[str] | None):
    """`params` with `jax.lax.stop_gradient` on the leaves `trainable` leaves frozen (`trainable_mask`): inside a
    loss, autodiff then skips the frozen weights' gradients (their x^T·dy products), while gradients still flow
    through the frozen layers to what trains before them. None: the params as they are."""
    if trainable is None:
        return params
    return jax.tree.map(lambda x, m: x if m == "train" else jax.lax.stop_gradient(x), params,
                        trainable_mask(params, trainable))


COMPUTE_DTYPES = ("float32", "bfloat16")


def check_compute_dtype(name: str, source: str) -> None:
    if name not in COMPUTE_DTYPES:
        raise UserError(f"{source}: compute_dtype={name!r} is not allowed: it must be one of {', '.join(COMPUTE_DTYPES)}")


def cast_floating(tree, dtype):
    """The floating-point leaves of a pytree cast to `dtype` (a name or a dtype); others kept. Inside a loss, the
    cast of float32 parameters makes the forward run in `dtype` while their gradients arrive in float32."""
    import jax.numpy as jnp

    dtype = jnp.dtype(dtype)
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)
