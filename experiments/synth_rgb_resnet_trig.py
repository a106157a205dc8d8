"""Ablation row (b): row (a) with the trigonometric angle loss of eq. 5."""

import dataclasses
from pathlib import Path

from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.config import load_experiment


def get_config(data_root: str = "runs/demo/data") -> TrainConfig:
    row_a = load_experiment(Path(__file__).with_name("synth_rgb_resnet_plain.py"), data_root=data_root)
    return dataclasses.replace(row_a, name="synth_rgb_resnet_trig",
                               coarse=dataclasses.replace(row_a.coarse, angle_loss="trig"))
