"""The geometry-aware world model (`synth_world_warp.py`) with the recipe's other two items: self-pairs in training
(10 % of the examples: the target is the source at the action (0°, 0 m), so the path that copies the warp forms
early) and condition dropout (10 % of the examples see no hint, no warp, no pose), which classifier-free guidance
needs: `--set world.guidance_scale=S` at eval-world or refine-eval imagines with uncond + S · (cond − uncond)."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "runs/demo/data") -> WorldTrainConfig:
    base = load_experiment(Path(__file__).with_name("synth_world_warp.py"), data_root=data_root)
    return dataclasses.replace(base, name="synth_world_warp_guided", self_pair_fraction=0.1, condition_dropout=0.1)
