"""The runs `test_parallel.py` compares, started in a subprocess: the device count (XLA_FLAGS) and JAX's distributed
runtime must be set before JAX starts, so they cannot run inside the test process.

    python tests/parallel_runs.py mesh ROOT OUT.json      # one process of 4 (simulated) devices
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np


def cpu_env(**extra) -> dict:
    """The environment of a run's subprocess: this one's, without its XLA, JAX and DREAMNAV settings, on the CPU, with
    the LLVM level and the fusion emitters of this process (conftest's `compiles.fast_compiles`, or what its
    XLA_FLAGS name)."""
    import os

    from dreamnav_jax import compiles

    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_", "DREAMNAV_"))}
    env = {**env, "JAX_PLATFORMS": "cpu", **extra}
    for name in (flag.split("=")[0] for flag in (compiles.FAST_COMPILE_FLAG, compiles.OLDER_EMITTERS_FLAG)):
        mine = [f for f in os.environ.get("XLA_FLAGS", "").split() if f.startswith(name)]
        if mine and name not in env.get("XLA_FLAGS", ""):
            env["XLA_FLAGS"] = " ".join([*env.get("XLA_FLAGS", "").split(), *mine])
    return env


def make_root(root: Path) -> Path:
    """Two synthetic buildings at 32 px, with their caches built (before several processes read them)."""
    from dreamnav_jax.coarse.train import load_data
    from dreamnav_jax.synth import world
    from dreamnav_jax.synth.scene import SceneConfig

    world.synth_split(root, buildings=2, split="train", size_px=32, config=SceneConfig(extent_m=128), progress=False)
    load_data(coarse_config(root), progress=False)
    return root


def coarse_config(root, **parallel):
    from dreamnav_jax.coarse.cues import CueConfig
    from dreamnav_jax.coarse.model import CoarseConfig
    from dreamnav_jax.coarse.train import TrainConfig
    from dreamnav_jax.data.features import FeatureConfig
    from dreamnav_jax.models.vit import ViTConfig
    from dreamnav_jax.sharding import ParallelConfig

    return TrainConfig(name="tiny_parallel", data_root=str(root),
                       coarse=CoarseConfig(image_px=32, vit=ViTConfig(variant="nano", patch_px=8),
                                           cues=CueConfig(sigma_px=3.0)),
                       features=FeatureConfig(max_keypoints=32), val_buildings=1, batch_size=8, steps=3,
                       learning_rate=3e-3, warmup_steps=1, log_every=1, eval_every=3, checkpoint_every=3, val_pairs=16,
                       parallel=ParallelConfig(**parallel))


def vae_config(root, **parallel):
    from dreamnav_jax.models.vae import VAEConfig
    from dreamnav_jax.refine.autoencoder import VAETrainConfig
    from dreamnav_jax.sharding import ParallelConfig

    return VAETrainConfig(name="tiny_parallel_vae", data_root=str(root),
                          vae=VAEConfig(block_out_channels=(8, 16), layers_per_block=1, norm_num_groups=4),
                          image_px=32, val_buildings=1, batch_size=8, steps=3, learning_rate=1e-3, warmup_steps=1,
                          log_every=1, eval_every=3, checkpoint_every=3, val_images=8, parallel=ParallelConfig(**parallel))


def world_config(root, vae_workdir, **parallel):
    from dreamnav_jax.models.controlnet import ControlNetConfig
    from dreamnav_jax.models.pose_encoder import PoseEncoderConfig
    from dreamnav_jax.models.unet import UNetConfig
    from dreamnav_jax.refine.model import WorldConfig
    from dreamnav_jax.refine.train import WorldTrainConfig
    from dreamnav_jax.sharding import ParallelConfig

    return WorldTrainConfig(
        name="tiny_parallel_world", data_root=str(root), vae=vae_config(root), vae_workdir=str(vae_workdir),
        world=WorldConfig(unet=UNetConfig(in_channels=4, out_channels=4, block_out_channels=(8, 16),
                                          attention=(False, True), layers_per_block=1, num_heads=2,
                                          cross_attention_dim=8, norm_num_groups=4),
                          controlnet=ControlNetConfig(hint_block_channels=(4, 8)),
                          pose=PoseEncoderConfig(hidden=16, num_tokens=2)),
        val_buildings=1, batch_size=8, steps=3, learning_rate=3e-3, warmup_steps=1, log_every=1, eval_every=3,
        checkpoint_every=3, val_pairs=8, parallel=ParallelConfig(**parallel))


def final_state(config, workdir, init_state):
    """(params, opt_state) of a run's newest checkpoint, as numpy."""
    import jax

    from dreamnav_jax.checkpoints import checkpoint_manager, restore_latest

    restored, _ = restore_latest(checkpoint_manager(workdir), init_state)
    return jax.tree.map(np.asarray, restored)


def losses(workdir) -> list[float]:
    records = [json.loads(line) for line in (Path(workdir) / "log.jsonl").read_text().splitlines()]
    return [r["loss"] for r in records if r["kind"] == "train"]


def max_difference(a, b) -> float:
    return float(np.max(_differences(a, b)))


def bulk_difference(a, b) -> float:
    """The 99.9th percentile over every parameter value of |a − b|: what the bulk of two runs' parameters differ
    by, past the few near-zero-gradient components Adam may move by a whole step in one run and not the other
    (numerics.adam_atol)."""
    return float(np.quantile(_differences(a, b), 0.999))


def _differences(a, b) -> np.ndarray:
    import jax

    return np.concatenate([np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)).ravel()
                           for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))])


def coarse_state(config):
    from dreamnav_jax.coarse.train import init_state

    _, params, _, opt_state = init_state(config)
    return {"params": params, "opt_state": opt_state}


def mesh(root: Path, out: Path) -> None:
    import jax

    from dreamnav_jax import sharding
    from dreamnav_jax.coarse import train as coarse_train
    from dreamnav_jax.errors import UserError
    from dreamnav_jax.refine import autoencoder
    from dreamnav_jax.refine import train as world_train

    work = out.parent / "mesh_runs"
    result = {"devices": len(jax.devices())}
    # Stage I: 4 devices on the data axis, 1 device, and 2 × 2 with FSDP-sharded parameters
    runs = {"data4": dict(data_axis=4), "one": dict(data_axis=1),
            "fsdp2x2": dict(data_axis=2, model_axis=2, min_shard_size=256)}
    for name, parallel in runs.items():
        coarse_train.train(coarse_config(root, **parallel), work / name, progress=False)
    config = coarse_config(root, data_axis=1)
    states = {name: final_state(config, work / name, coarse_state(config)) for name in runs}
    result["coarse_losses"] = {name: losses(work / name) for name in runs}
    result["coarse_param_diff"] = {name: max_difference(states[name]["params"], states["one"]["params"])
                                   for name in runs}
    result["coarse_param_bulk_diff"] = {name: bulk_difference(states[name]["params"], states["one"]["params"])
                                        for name in runs}
    result["coarse_optimizer"] = {"learning_rate": config.learning_rate, "steps": config.steps}
    fsdp = sharding.DataParallel(sharding.ParallelConfig(data_axis=2, model_axis=2, min_shard_size=256), 8)
    specs = jax.tree.leaves(fsdp.shardings_of(states["one"]["params"]))
    result["fsdp_sharded_leaves"] = sum(s.spec != jax.sharding.PartitionSpec() for s in specs)
    result["fsdp_leaves"] = len(specs)
    try:
        coarse_train.train(dataclasses.replace(coarse_config(root, data_axis=4), batch_size=6), work / "odd",
                           progress=False)
        result["odd_batch_error"] = None
    except UserError as e:
        result["odd_batch_error"] = str(e)

    # the world model (on a VAE trained on all 4 devices)
    autoencoder.train(vae_config(root, data_axis=4), work / "vae", progress=False)
    world_runs = ("data4", "one")
    for name in world_runs:
        world_train.train(world_config(root, work / "vae", data_axis=4 if name == "data4" else 1), work / f"world_{name}",
                          progress=False)
    wconfig = world_config(root, work / "vae", data_axis=1)
    graphdef, params = world_train.build(wconfig)
    optimizer, _ = world_train.functions_for(wconfig, graphdef, params, 1.0)
    init = {"params": params, "opt_state": optimizer.init(params)}
    wstates = {name: final_state(wconfig, work / f"world_{name}", init) for name in world_runs}
    result["world_losses"] = {name: losses(work / f"world_{name}") for name in world_runs}
    result["world_param_diff"] = max_difference(wstates["data4"]["params"], wstates["one"]["params"])
    result["world_param_bulk_diff"] = bulk_difference(wstates["data4"]["params"], wstates["one"]["params"])
    result["world_optimizer"] = {"learning_rate": wconfig.learning_rate, "steps": wconfig.steps}
    result["world_param_change"] = max_difference(wstates["one"]["params"], jax.tree.map(np.asarray, params))
    out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).parent))
    {"mesh": mesh}[sys.argv[1]](Path(sys.argv[2]), Path(sys.argv[3]))
