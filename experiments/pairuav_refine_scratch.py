"""Stage I + Stage II on the real PairUAV test split without Stable Diffusion's weights: `pairuav_refine.py` with
`pairuav_world_scratch_finetune.py`'s world model instead of the SD-1.5 one, every pair (`pairs=0`), so that each
row's submission zip is written (`runs/pairuav_refine_scratch/submission-test-imagine-grid.zip`). The test split is
unlabelled: no metrics, and no oracle rows (they need the synthetic world)."""

import dataclasses
from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.refine_eval import RefineEvalConfig


def get_config(data_root: str = "/data/pairUAV") -> RefineEvalConfig:
    here = Path(__file__).parent
    paper = load_experiment(here / "pairuav_refine.py", data_root=data_root)
    world = load_experiment(here / "pairuav_world_scratch_finetune.py", data_root=data_root)
    return dataclasses.replace(paper, name="pairuav_refine_scratch", world=world, world_workdir=f"runs/{world.name}")
