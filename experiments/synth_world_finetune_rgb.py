"""Stage II's fine-tune with the paper's RGB pose-consistency loss (λ_rgb = 0.1): `synth_world_finetune.py`
plus L_rgb from the frozen RGB ResNet of ablation row (b) (`synth_rgb_resnet_trig.py`, trained by the demo),
reading the image decoded from the predicted clean latent, with its gradient (`refine.rgb_loss`)."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.rgb_loss import RGBLossConfig
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "runs/demo/data") -> WorldTrainConfig:
    here = Path(__file__).parent
    finetune = load_experiment(here / "synth_world_finetune.py", data_root=data_root)
    predictor = load_experiment(here / "synth_rgb_resnet_trig.py", data_root=data_root)
    return dataclasses.replace(
        finetune, name="synth_world_finetune_rgb",
        rgb_loss=RGBLossConfig(predictor=predictor, predictor_workdir=str(Path(data_root).parent / predictor.name),
                               weight=0.1))
