"""Closed-loop servoing on the demo's unseen test campuses (`dreamnav servo`): the geometric baseline, the demo's
Stage I run, and Stage I refined by the world model of `synth_world_finetune.py` over the paper's 3×3 grid."""

from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.servo import ServoConfig


def get_config(data_root: str = "runs/demo/data") -> ServoConfig:
    here, runs = Path(__file__).parent, Path(data_root).parent
    world = load_experiment(here / "synth_world_finetune.py", data_root=data_root)
    coarse = load_experiment(here / "synth_demo.py", data_root=data_root)
    return ServoConfig(name="synth_servo", data_root=data_root, coarse=coarse, coarse_workdir=str(runs / coarse.name),
                       world=world, world_workdir=str(runs / world.name), split="test_labelled", episodes=24,
                       max_steps=5)
