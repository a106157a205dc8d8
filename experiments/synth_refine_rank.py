"""`synth_refine_posterior.py` with the ranking fine-tune's world model (`synth_world_warp_rank.py`): the same pairs,
prior and candidates, to measure what the ranking term adds to the denoising scorer."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment


def get_config(data_root: str = "runs/demo/data"):
    here, runs = Path(__file__).parent, Path(data_root).parent
    base = load_experiment(here / "synth_refine_posterior.py", data_root=data_root)
    world = load_experiment(here / "synth_world_warp_rank.py", data_root=data_root)
    return dataclasses.replace(base, name="synth_refine_rank", world=world, world_workdir=str(runs / world.name),
                               methods=("denoise/top27", "denoise/top54"))
