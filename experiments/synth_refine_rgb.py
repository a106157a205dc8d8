"""`synth_refine.py` with the world model fine-tuned with L_rgb (`synth_world_finetune_rgb.py`): the rows that
use the world model, for the comparison with and without the RGB pose-consistency loss."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.refine_eval import RefineEvalConfig


def get_config(data_root: str = "runs/demo/data") -> RefineEvalConfig:
    here = Path(__file__).parent
    base = load_experiment(here / "synth_refine.py", data_root=data_root)
    world = load_experiment(here / "synth_world_finetune_rgb.py", data_root=data_root)
    return dataclasses.replace(base, name="synth_refine_rgb", world=world,
                               world_workdir=str(Path(data_root).parent / world.name),
                               methods=("imagine/grid", "denoise/grid", "denoise/lattice", "denoise/hybrid"))
