"""Stage II's evaluation on the demo's data (`make refine-eval`): the demo's Stage I run refined by the world
model of `synth_world_finetune.py`, every scorer × candidate set, on 64 seeded test pairs."""

from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.refine_eval import RefineEvalConfig


def get_config(data_root: str = "runs/demo/data") -> RefineEvalConfig:
    here, runs = Path(__file__).parent, Path(data_root).parent
    world = load_experiment(here / "synth_world_finetune.py", data_root=data_root)
    coarse = load_experiment(here / "synth_demo.py", data_root=data_root)
    return RefineEvalConfig(name="synth_refine", data_root=data_root, world=world, world_workdir=str(runs / world.name), coarse=coarse,
                            coarse_workdir=str(runs / coarse.name), split="test_labelled", pairs=64)
