"""Ablation row (a), the paper's baseline: a ResNet on the RGB pair (source ‖ target), plain angle loss."""

import dataclasses
from pathlib import Path

from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.config import load_experiment
from dreamnav_jax.models.resnet import ResNetConfig

ANGLE_LOSS = "plain"


def get_config(data_root: str = "runs/demo/data") -> TrainConfig:
    base = load_experiment(Path(__file__).with_name("synth_demo.py"), data_root=data_root)
    return dataclasses.replace(
        base, name=f"synth_rgb_resnet_{ANGLE_LOSS}",
        # Stage I's training recipe (image size, augmentation) with the paper's baseline network and input
        coarse=dataclasses.replace(base.coarse, inputs="rgb_pair", backbone="resnet", angle_loss=ANGLE_LOSS,
                                   resnet=ResNetConfig(widths=(8, 16, 32, 64), blocks=(2, 2, 2, 2), groups=4)))
