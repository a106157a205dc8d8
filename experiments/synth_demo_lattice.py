"""Stage I with the lattice head (past the paper): `synth_demo.py`'s model, data and steps, plus a 211-way head over
the label lattice trained by cross-entropy beside the paper's regression losses (`CoarseConfig.lattice_weight`).
Its softmax is Stage II's prior and candidates (`synth_refine_posterior.py`)."""

import dataclasses
from pathlib import Path

from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.config import load_experiment


def get_config(data_root: str = "runs/demo/data") -> TrainConfig:
    base = load_experiment(Path(__file__).with_name("synth_demo.py"), data_root=data_root)
    return dataclasses.replace(base, name="synth_demo_lattice",
                               coarse=dataclasses.replace(base.coarse, lattice_weight=1.0))
