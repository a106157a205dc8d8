"""Scale-out (issue 15): the same training on 4 simulated devices, on 2×2 with FSDP-sharded parameters, on 2
processes with JAX's distributed runtime, and on 1 device gives the same losses and parameters (to float tolerance);
a checkpoint written on one layout restores on another. The runs are subprocesses (`parallel_runs.py`): the device
count and the distributed runtime must be set before JAX starts."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dreamnav_jax import sharding
from dreamnav_jax.errors import UserError
from dreamnav_jax.synth import world
from dreamnav_jax.synth.scene import SceneConfig

sys.path.insert(0, str(Path(__file__).parent))
import parallel_runs  # noqa: E402

TESTS = Path(__file__).parent


def cpu_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_", "DREAMNAV_"))}
    return {**env, "JAX_PLATFORMS": "cpu", **extra}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from dreamnav_jax.coarse.train import load_data

    root = tmp_path_factory.mktemp("parallel")
    world.synth_split(root, buildings=2, split="train", size_px=32, config=SceneConfig(extent_m=128), progress=False)
    load_data(parallel_runs.coarse_config(root), progress=False)  # the caches, before several processes read them
    return root


def test_four_devices_fsdp_and_one_device_train_alike_and_checkpoints_move_between_them(root, tmp_path):
    out = tmp_path / "mesh.json"
    done = subprocess.run([sys.executable, str(TESTS / "parallel_runs.py"), "mesh", str(root), str(out)],
                          env=cpu_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"), capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["devices"] == 4
    one = result["coarse_losses"]["one"]
    for name in ("data4", "fsdp2x2"):
        np.testing.assert_allclose(result["coarse_losses"][name], one, rtol=1e-5)
        assert result["coarse_param_diff"][name] < 1e-4  # the updates themselves are ~1e-2
    assert 0 < result["fsdp_sharded_leaves"] < result["fsdp_leaves"]  # large kernels split, biases and norms not
    assert result["coarse_resumed_param_diff"] < 1e-4  # a 4-device checkpoint resumed on 1 device
    assert "batch_size=6 does not split over the 4 device(s)" in result["odd_batch_error"]
    np.testing.assert_allclose(result["world_losses"]["data4"], result["world_losses"]["one"], rtol=1e-5)
    assert result["world_param_diff"] < 1e-5 < 1e-3 < result["world_param_change"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_train_like_one_and_their_checkpoint_restores_on_one(root, tmp_path):
    from dreamnav_jax.coarse.train import train

    experiment = tmp_path / "tiny_parallel.py"
    experiment.write_text(f"import sys\nsys.path.insert(0, {str(TESTS)!r})\nfrom parallel_runs import coarse_config\n"
                          f"def get_config():\n    return coarse_config({str(root)!r})\n")
    port = free_port()
    workdir = tmp_path / "two"
    command = [sys.executable, "-m", "dreamnav_jax", "train-coarse", "--config", str(experiment), "--workdir",
               str(workdir), "--distributed", "--quiet"]
    procs = [subprocess.Popen(command, env=cpu_env(DREAMNAV_COORDINATOR=f"127.0.0.1:{port}", DREAMNAV_NUM_PROCESSES="2",
                                                   DREAMNAV_PROCESS_ID=str(i)),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outputs)
    # process 0 alone wrote the log (one record per step, not two)
    assert len(parallel_runs.losses(workdir)) == 3

    config = parallel_runs.coarse_config(root)
    train(config, tmp_path / "one", progress=False)
    np.testing.assert_allclose(parallel_runs.losses(workdir), parallel_runs.losses(tmp_path / "one"), rtol=1e-5)
    two = parallel_runs.final_state(config, workdir, parallel_runs.coarse_state(config))  # restored on 1 process
    one = parallel_runs.final_state(config, tmp_path / "one", parallel_runs.coarse_state(config))
    assert parallel_runs.max_difference(two, one) < 1e-4


def test_distributed_without_its_environment_is_a_clear_error(monkeypatch):
    for name in ("DREAMNAV_COORDINATOR", "JAX_COORDINATOR_ADDRESS", "SLURM_JOB_ID"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(UserError, match="--distributed needs DREAMNAV_COORDINATOR"):
        sharding.initialize()
    monkeypatch.setenv("DREAMNAV_COORDINATOR", "127.0.0.1:1234")
    monkeypatch.setenv("DREAMNAV_NUM_PROCESSES", "two")
    with pytest.raises(UserError, match="DREAMNAV_NUM_PROCESSES and DREAMNAV_PROCESS_ID to integers"):
        sharding.initialize()


def test_the_fsdp_rule_splits_large_leaves_along_an_axis_the_model_axis_divides():
    from jax.sharding import PartitionSpec as P

    assert sharding.leaf_spec((64, 256), 2, 1024) == P(None, "model")
    assert sharding.leaf_spec((3, 3, 64, 96), 4, 1024) == P(None, None, None, "model")  # 96 > 64, and 4 divides it
    assert sharding.leaf_spec((3, 3, 7, 9), 2, 10) == P()  # no axis divides
    assert sharding.leaf_spec((256,), 2, 1024) == P()  # small: replicated
    assert sharding.leaf_spec((64, 256), 1, 0) == P()
    with pytest.raises(UserError, match="model_axis=3 does not fit the 1 device"):
        sharding.make_mesh(sharding.ParallelConfig(model_axis=3))


def _tiny_batch(rng, B, S, k):
    return {"src_rgb": rng.integers(0, 256, (B, S, S, 3)).astype(np.uint8),
            "tgt_rgb": rng.integers(0, 256, (B, S, S, 3)).astype(np.uint8),
            "kp_src": rng.uniform(0, S, (B, k, 2)).astype(np.float32),
            "kp_tgt": rng.uniform(0, S, (B, k, 2)).astype(np.float32),
            "desc_src": rng.integers(0, 256, (B, k, 128)).astype(np.uint8),
            "desc_tgt": rng.integers(0, 256, (B, k, 128)).astype(np.uint8),
            "valid_src": np.ones((B, k), bool), "valid_tgt": np.ones((B, k), bool),
            "heading_deg": rng.uniform(-180, 180, B).astype(np.float32),
            "range_m": rng.uniform(-132, 132, B).astype(np.float32)}


def test_bfloat16_compute_keeps_float32_weights_and_stays_close_to_float32():
    import jax
    import jax.numpy as jnp

    from dreamnav_jax.coarse.model import make_functions as coarse_functions
    from dreamnav_jax.coarse.train import init_state
    from dreamnav_jax.refine import train as world_train
    from dreamnav_jax.refine.model import make_functions as world_functions

    rng = np.random.default_rng(0)
    config = parallel_runs.coarse_config("/unused")
    graphdef, params, optimizer, opt_state = init_state(config)
    batch = {k: jnp.asarray(v) for k, v in _tiny_batch(rng, 8, 32, 32).items()}
    world_cfg = parallel_runs.world_config("/unused", "/unused")
    wgraphdef, wparams = world_train.build(world_cfg)
    woptimizer = world_train.make_optimizer(world_cfg, wparams)
    wbatch = {"src_rgb": jnp.asarray(rng.integers(0, 256, (8, 32, 32, 3)), jnp.uint8),
              "tgt_latent": jnp.asarray(rng.normal(size=(8, 16, 16, 8)), jnp.float32),
              "heading_deg": batch["heading_deg"], "range_m": batch["range_m"]}
    cases = {"Stage I": (lambda d: coarse_functions(config.coarse, graphdef, optimizer, jnp.array([32.0, 32.0]), d).train_step,
                         params, opt_state, batch),
             "world model": (lambda d: world_functions(wgraphdef, woptimizer, 1.0, world_cfg.world.diffusion,
                                                       compute_dtype=d).train_step,
                             wparams, woptimizer.init(wparams), wbatch)}
    for name, (make_step, p, o, b) in cases.items():
        results = {}
        for dtype in ("float32", "bfloat16"):
            step = make_step(dtype)
            p1, o1, _ = step(p, o, b, jax.random.key(1))  # the warm-up's first step has a learning rate of 0
            results[dtype] = step(p1, o1, b, jax.random.key(1))
            hlo = step.lower(p, o, b, jax.random.key(1)).as_text()
            assert ("bf16" in hlo) == (dtype == "bfloat16"), name  # the arithmetic really is in bfloat16
        (p32, _, m32), (p16, _, m16) = results["float32"], results["bfloat16"]
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(p16)), name  # master weights stay float32
        assert np.isfinite(float(m16["loss"])) and np.isfinite(float(m16["grad_norm"])), name
        np.testing.assert_allclose(float(m16["loss"]), float(m32["loss"]), rtol=0.03, err_msg=name)
        np.testing.assert_allclose(float(m16["grad_norm"]), float(m32["grad_norm"]), rtol=0.1, err_msg=name)
        # the update moves the weights the same way: the two updates' cosine
        u32 = np.concatenate([np.ravel(a - c) for a, c in zip(jax.tree.leaves(p32), jax.tree.leaves(p))])
        u16 = np.concatenate([np.ravel(a - c) for a, c in zip(jax.tree.leaves(p16), jax.tree.leaves(p))])
        assert float(u32 @ u16 / np.linalg.norm(u32) / np.linalg.norm(u16)) > 0.95, name
    with pytest.raises(UserError, match="compute_dtype='float16' is not allowed"):
        parallel_runs.coarse_config("/unused").__class__(name="x", data_root="/d", compute_dtype="float16")
