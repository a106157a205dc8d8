"""The geometry-aware world model (`synth_world_warp.py`) with the recipe items that make a diffusion model use its
conditions: timesteps drawn more often where the noise is high (`timestep_sampling="high_noise"`: density rising
to twice the uniform's at the noisiest step, where the layout is decided) and sampling from an exponential moving
average of the weights (decay 0.995, warmed up: a window of about 200 of the 800 steps)."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "runs/demo/data") -> WorldTrainConfig:
    base = load_experiment(Path(__file__).with_name("synth_world_warp.py"), data_root=data_root)
    return dataclasses.replace(base, name="synth_world_warp_recipe", timestep_sampling="high_noise", ema_decay=0.995)
