"""An ablation row of the geometry-aware world model (`synth_world_warp.py`): the source concatenated with the noisy
latent as it is, unwarped (the paper's hint and pose tokens otherwise). What concatenation alone gives, before
geometry."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "runs/demo/data") -> WorldTrainConfig:
    base = load_experiment(Path(__file__).with_name("synth_world_pretrain.py"), data_root=data_root)
    return dataclasses.replace(base, name="synth_world_concat_source",
                               world=dataclasses.replace(base.world, concat="source"))
