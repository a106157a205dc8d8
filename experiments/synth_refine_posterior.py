"""Refine as a posterior on the demo's data (past the paper): Stage I's lattice head as the prior over the 211 labels
and its candidates (the K most probable, the geometric and the warp estimates; or its 27 most probable and the gain
warp's best 27, "mix54"), scored by the warp and by the geometry-aware world model's denoising error, the two
combined with one weight chosen on held-out training buildings. The runs are the demo's (`make demo`): its lattice
Stage I, its geometry-aware world model."""

from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.refine.refine_eval import RefineEvalConfig


def get_config(data_root: str = "runs/demo/data") -> RefineEvalConfig:
    from dreamnav_jax.demo import DemoConfig, experiments

    runs, here = Path(data_root).parent, Path(__file__).parent
    demo = DemoConfig()
    exps = experiments(demo, Path(data_root))
    coarse = load_experiment(here / "synth_demo_lattice.py", data_root=data_root, val_buildings=demo.val_buildings,
                             overrides=demo.coarse_overrides)
    return RefineEvalConfig(
        name="synth_refine_posterior", data_root=data_root, world=exps["geometry"],
        world_workdir=str(runs / exps["geometry"].name), coarse=coarse, coarse_workdir=str(runs / coarse.name),
        split="test_labelled", pairs=64,
        methods=("warp/all", "prior/prior27", "warp/prior27", "warp/prior27:posterior", "denoise/prior27",
                 "denoise/prior27:posterior", "warp/top27", "warp/top27:posterior", "denoise/top27",
                 "denoise/top27:posterior", "denoise/hybrid", "warp-gain/mix54", "denoise/mix54",
                 "denoise/mix54:posterior"),
        denoise_draws=8, denoise_space="x0", val_pairs=48)
