"""Scale-out (issue 15): the same training on 4 simulated devices, on 2×2 with FSDP-sharded parameters, on 2
processes with JAX's distributed runtime, and on 1 device gives the same losses and parameters (to float tolerance);
a checkpoint written on one layout restores on another. The runs are subprocesses (`parallel_runs.py`): the device
count and the distributed runtime must be set before JAX starts."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dreamnav_jax import sharding
from dreamnav_jax.errors import UserError

sys.path.insert(0, str(Path(__file__).parent))
import parallel_runs  # noqa: E402

from numerics import adam_atol, bulk_atol  # noqa: E402

TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return parallel_runs.make_root(tmp_path_factory.mktemp("parallel"))


def test_four_devices_fsdp_and_one_device_train_alike_and_checkpoints_move_between_them(root, tmp_path):
    out = tmp_path / "mesh.json"
    done = subprocess.run([sys.executable, str(TESTS / "parallel_runs.py"), "mesh", str(root), str(out)],
                          env=parallel_runs.cpu_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"), capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["devices"] == 4
    one = result["coarse_losses"]["one"]
    for name in ("data4", "fsdp2x2"):
        np.testing.assert_allclose(result["coarse_losses"][name], one, rtol=1e-5)
        # another order of summation, through Adam (numerics.adam_atol); the updates themselves are ~1e-2
        assert result["coarse_param_diff"][name] <= adam_atol(**result["coarse_optimizer"])
        assert result["coarse_param_bulk_diff"][name] <= bulk_atol(**result["coarse_optimizer"])
    assert 0 < result["fsdp_sharded_leaves"] < result["fsdp_leaves"]  # large kernels split, biases and norms not
    assert "batch_size=6 does not split over the 4 device(s)" in result["odd_batch_error"]
    # (final_state restores each run's checkpoint, written on 4 devices or 2 × 2, into 1-device arrays)
    np.testing.assert_allclose(result["world_losses"]["data4"], result["world_losses"]["one"], rtol=1e-5)
    assert result["world_param_diff"] <= adam_atol(**result["world_optimizer"])
    assert result["world_param_change"] > 1e-3  # it trained
    assert result["world_param_bulk_diff"] <= bulk_atol(**result["world_optimizer"])


def test_distributed_without_its_environment_is_a_clear_error(monkeypatch):
    for name in ("DREAMNAV_COORDINATOR", "JAX_COORDINATOR_ADDRESS", "SLURM_JOB_ID"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(UserError, match="--distributed needs DREAMNAV_COORDINATOR"):
        sharding.initialize()
    monkeypatch.setenv("DREAMNAV_COORDINATOR", "127.0.0.1:1234")
    monkeypatch.setenv("DREAMNAV_NUM_PROCESSES", "two")
    with pytest.raises(UserError, match="DREAMNAV_NUM_PROCESSES and DREAMNAV_PROCESS_ID to integers"):
        sharding.initialize()


def test_a_step_compiles_with_the_options_it_is_given():
    import jax

    dp = sharding.DataParallel(sharding.ParallelConfig(), 2)
    batch = dp.place_batch({"x": np.ones((2, 3), np.float32)})

    def step(state, batch, extra):
        return {"w": state["w"] + batch["x"].sum()}, {"extra": extra}

    def run(options):
        state = dp.place_state({"w": np.zeros(2, np.float32)})  # a fresh state each time: the step donates it
        return dp.step(step, options)(state, batch, np.int32(1))

    for options in (None, {"xla_backend_optimization_level": 3}):
        np.testing.assert_array_equal(np.asarray(run(options)[0]["w"]), [6.0, 6.0])
    with pytest.raises(jax.errors.JaxRuntimeError, match="xla_no_such_option"):  # XLA read them
        run({"xla_no_such_option": 1})


def test_the_fsdp_rule_splits_large_leaves_along_an_axis_the_model_axis_divides():
    from jax.sharding import PartitionSpec as P

    assert sharding.leaf_spec((64, 256), 2, 1024) == P(None, "model")
    assert sharding.leaf_spec((3, 3, 64, 96), 4, 1024) == P(None, None, None, "model")  # 96 > 64, and 4 divides it
    assert sharding.leaf_spec((3, 3, 7, 9), 2, 10) == P()  # no axis divides
    assert sharding.leaf_spec((256,), 2, 1024) == P()  # small: replicated
    assert sharding.leaf_spec((64, 256), 1, 0) == P()
    with pytest.raises(UserError, match="model_axis=3 does not fit the 1 device"):
        sharding.make_mesh(sharding.ParallelConfig(model_axis=3))
