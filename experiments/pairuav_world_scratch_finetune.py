"""Stage II on the real PairUAV data, phase (ii), the paper's fine-tune: UNet frozen, LoRA on the ControlNet and the
UNet's up blocks, the pose encoder, hint block and zero convs trained, starting from `pairuav_world_scratch.py`'s run
(phase (i), which stands in for SD-1.5's pretrained prior where its weights cannot be had). For a GPU; not yet run by
us, and, like phase (i), waiting for the scale-out issue's memory savings at batch 128."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "/data/pairUAV") -> WorldTrainConfig:
    pretrain = load_experiment(Path(__file__).with_name("pairuav_world_scratch.py"), data_root=data_root)
    return dataclasses.replace(
        pretrain, name="pairuav_world_scratch_finetune",
        world=dataclasses.replace(pretrain.world, phase="finetune"),
        init_from=f"runs/{pretrain.name}",
        steps=20_000, learning_rate=5e-4, warmup_steps=8_000)
