"""LoRA: low-rank adapters on chosen linear layers, W x + (α/r)·B A x, with B zero-initialised.

`add_lora(model, config)` replaces, in place, every `nnx.Linear` whose module path fully matches one of
`config.targets` by a `LoRALinear` that keeps the layer's own `kernel` and `bias` (their paths, and so
pretrained-weight names, are unchanged) and adds `lora_down` (A: in → r) and `lora_up` (B: r → out, zero).
At initialisation the model computes exactly what it did. Which parameters then train is a path rule
(`optim.label_params`): for the paper's fine-tune, the `lora_down`/`lora_up` leaves, not the kernels.
"""

from __future__ import annotations

import dataclasses
import re

from flax import nnx

LORA_PARAM_PATTERN = r"(.*/)?lora_(down|up)/kernel"


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    rank: int = 8
    alpha: float = 8.0
    # module paths (regexes, '/'-joined) of the linear layers to adapt; the default is the paper's: every
    # `nnx.Linear` of the ControlNet and of the UNet's up (decoder) blocks (attention, feed-forward, time
    # projections; SD-1.5's 1×1-conv proj_in / proj_out are convs and are not adapted)
    targets: tuple = (r"controlnet/.*", r"unet/up_blocks_\d+/.*")


class LoRALinear(nnx.Module):
    """A linear layer with a low-rank adapter: x (…, in) → (…, out)."""

    def __init__(self, base: nnx.Linear, rank: int, alpha: float, rngs: nnx.Rngs):
        self.kernel = base.kernel
        self.bias = base.bias
        self.in_features, self.out_features = base.in_features, base.out_features
        rank = min(rank, self.in_features, self.out_features)
        self.scale = alpha / rank
        # A as PyTorch's LoRA: small random; B zero, so the adapter starts as no change at all
        self.lora_down = nnx.Linear(self.in_features, rank, use_bias=False,
                                    kernel_init=nnx.initializers.normal(1.0 / rank), rngs=rngs)
        self.lora_up = nnx.Linear(rank, self.out_features, use_bias=False, kernel_init=nnx.initializers.zeros,
                                  rngs=rngs)

    def __call__(self, x):
        y = x @ self.kernel[...]
        if self.bias is not None:
            y = y + self.bias[...]
        return y + self.scale * self.lora_up(self.lora_down(x))


def add_lora(model: nnx.Module, config: LoRAConfig, rngs: nnx.Rngs) -> list[str]:
    """Wraps the matching `nnx.Linear` layers of `model` in place; returns their paths, sorted."""
    patterns = [re.compile(p) for p in config.targets]
    wrapped = []
    for path, parent in list(nnx.iter_modules(model)):
        for name, child in list(vars(parent).items()):
            if not isinstance(child, nnx.Linear):
                continue
            full = "/".join(str(p) for p in (*path, name))
            if any(p.fullmatch(full) for p in patterns):
                setattr(parent, name, LoRALinear(child, config.rank, config.alpha, rngs))
                wrapped.append(full)
    return sorted(wrapped)
