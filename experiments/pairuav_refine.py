"""Stage I + Stage II on the real PairUAV test split, for a GPU: `pairuav_vit_s.py`'s run refined by
`pairuav_world_sd15.py`'s world model, every pair (`pairs=0`), so that each row's submission zip is
written (`runs/pairuav_refine/submission-test-imagine-grid.zip` is the paper's method). The test split is
unlabelled: no metrics, and no oracle rows (they need the synthetic world)."""

from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.refine_eval import RefineEvalConfig


def get_config(data_root: str = "/data/pairUAV") -> RefineEvalConfig:
    here = Path(__file__).parent
    world = load_experiment(here / "pairuav_world_sd15.py", data_root=data_root)
    coarse = load_experiment(here / "pairuav_vit_s.py", data_root=data_root)
    return RefineEvalConfig(name="pairuav_refine", data_root=data_root, world=world, world_workdir=f"runs/{world.name}",
                            coarse=coarse, coarse_workdir=f"runs/{coarse.name}", split="test", pairs=0,
                            methods=("imagine/grid", "denoise/hybrid"), batch_pairs=64, pictures=0)
