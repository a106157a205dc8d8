"""Stage II's geometry-aware world model on the demo data (past the paper): the network sees, pixel-aligned with its
output, the source warped to the candidate's pose by the protocol's ground-plane homography and the warp's validity
mask, concatenated with the noisy latent (space-to-depth onto the 16×16 grid) and as the ControlNet's hint; the pose
tokens stay. It only has to learn what the warp gets wrong (the buildings' parallax, what the source never saw).
The sizes, schedule and steps of `synth_world_pretrain.py`, trained whole in one phase."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "runs/demo/data") -> WorldTrainConfig:
    base = load_experiment(Path(__file__).with_name("synth_world_pretrain.py"), data_root=data_root)
    return dataclasses.replace(base, name="synth_world_warp",
                               world=dataclasses.replace(base.world, hint="warp", concat="warp"))
