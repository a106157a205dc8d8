"""Stage II, diffusion refinement: the noise schedule and DDIM (`diffusion`), the pose-conditioned world
model that imagines the view after a candidate action (`model`, trained by `train`, judged by
`fidelity`), and `inference.refine`, the function that picks the best candidate action.

Other JAX code calls `from dreamnav_jax.refine import refine, load_world_params` (loaded on first use).
"""

import importlib

_PUBLIC = {name: "dreamnav_jax.refine.inference" for name in (
    "refine", "WorldParams", "RefineResult", "load_world_params", "refine_over_lattice")}
_PUBLIC.update({name: "dreamnav_jax.refine.candidates" for name in ("grid_offsets", "grid_candidates", "lattice_candidates")})


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'dreamnav_jax.refine' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_PUBLIC))
