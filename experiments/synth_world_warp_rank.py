"""The ranking fine-tune (past the paper): the demo's geometry-aware world model (`make demo`'s `synth_world_warp`,
500 steps; 800 at `make demo FULL=1`'s size) fine-tuned in a phase of its own with the ranking term beside L_diff: at
each example's (t, ε) draw, the true action against its look-alikes a turn away (±90 steps) and its neighbouring
frames (±5 steps), the denoising error in x₀ space as the energy (`refine.model.RankingConfig`). The paper's
finetune phase trains (LoRA, the pose path, the ControlNet); 200 steps."""

import dataclasses
from pathlib import Path

from dreamnav_jax.refine.model import RankingConfig


def get_config(data_root: str = "runs/demo/data"):
    from dreamnav_jax.demo import DemoConfig, experiments

    geometry = experiments(DemoConfig(), Path(data_root))["geometry"]
    return dataclasses.replace(
        geometry, name="synth_world_warp_rank", init_from=str(Path(data_root).parent / geometry.name),
        world=dataclasses.replace(geometry.world, phase="finetune"), steps=200, warmup_steps=20,
        eval_every=100, checkpoint_every=100, ranking=RankingConfig(weight=1.0, space="x0"))
