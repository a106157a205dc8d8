"""Stage II's world model, phase (ii), the paper's fine-tune: UNet frozen, LoRA on the ControlNet and the
UNet's up blocks, and the pose encoder, hint block and zero convs trained; starts from phase (i)."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "runs/demo/data") -> WorldTrainConfig:
    pretrain = load_experiment(Path(__file__).with_name("synth_world_pretrain.py"), data_root=data_root)
    return dataclasses.replace(
        pretrain, name="synth_world_finetune",
        world=dataclasses.replace(pretrain.world, phase="finetune"),
        init_from=str(Path(data_root).parent / pretrain.name),
        steps=500, learning_rate=5e-4, warmup_steps=50)
