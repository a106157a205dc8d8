"""Scale-out (issue 15), continued: two processes with JAX's distributed runtime train like one, and bfloat16
compute keeps float32 weights and stays close to float32. Apart from test_parallel.py so that the two test
workers share the load."""

import dataclasses
import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dreamnav_jax.errors import UserError

sys.path.insert(0, str(Path(__file__).parent))
import parallel_runs  # noqa: E402

from numerics import adam_atol, bulk_atol  # noqa: E402

TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return parallel_runs.make_root(tmp_path_factory.mktemp("distributed"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def two_processes(*args: str) -> list[str]:
    """Runs `dreamnav ARGS --distributed --quiet` as processes 0 and 1 of one run on 127.0.0.1; their outputs."""
    port = free_port()
    procs = [subprocess.Popen([sys.executable, "-m", "dreamnav_jax", *args, "--distributed", "--quiet"],
                              env=parallel_runs.cpu_env(DREAMNAV_COORDINATOR=f"127.0.0.1:{port}",
                                                        DREAMNAV_NUM_PROCESSES="2", DREAMNAV_PROCESS_ID=str(i)),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outputs)
    return outputs


def experiment_file(path: Path, function: str, root: Path) -> Path:
    path.write_text(f"import sys\nsys.path.insert(0, {str(TESTS)!r})\nfrom parallel_runs import {function}\n"
                    f"def get_config():\n    return {function}({str(root)!r})\n")
    return path


def test_two_processes_train_and_evaluate_like_one_and_their_checkpoints_restore_on_one(root, tmp_path):
    from dreamnav_jax.coarse.evaluate import evaluate
    from dreamnav_jax.coarse.train import train
    from dreamnav_jax.pairuav.predictions import load_predictions
    from dreamnav_jax.refine import autoencoder

    experiment = experiment_file(tmp_path / "tiny_parallel.py", "coarse_config", root)
    workdir = tmp_path / "two"
    two_processes("train-coarse", "--config", str(experiment), "--workdir", str(workdir))
    assert len(parallel_runs.losses(workdir)) == 3  # process 0 alone wrote the log (one record per step, not two)
    config = parallel_runs.coarse_config(root)
    train(config, tmp_path / "one", progress=False)
    losses = parallel_runs.losses(workdir), parallel_runs.losses(tmp_path / "one")
    np.testing.assert_allclose(*losses, rtol=1e-5)
    two = parallel_runs.final_state(config, workdir, parallel_runs.coarse_state(config))  # restored on 1 process
    one = parallel_runs.final_state(config, tmp_path / "one", parallel_runs.coarse_state(config))
    # one process against two: the all-reduce sums the gradients in another order, and Adam's normalised steps
    # can turn that rounding into a whole step for a near-zero-gradient component (numerics.adam_atol)
    difference = parallel_runs.max_difference(two, one)
    bulk = parallel_runs.bulk_difference(two, one)
    assert difference <= adam_atol(config.learning_rate, config.steps)
    assert bulk <= bulk_atol(config.learning_rate, config.steps), bulk

    # the two evaluate together: the predictions gathered in the split's order, the files and the table written once
    outputs = two_processes("eval-coarse", "--config", str(experiment), "--workdir", str(workdir), "--split", "val",
                            "--set", "batch_size=64")
    assert "MAE" in outputs[0] and "MAE" not in outputs[1]
    evaluate(dataclasses.replace(config, batch_size=64), tmp_path / "one", "val", progress=False)
    gathered = load_predictions(workdir / "predictions-val.npz")
    alone = load_predictions(tmp_path / "one" / "predictions-val.npz")
    assert gathered.keys.tolist() == alone.keys.tolist()
    prediction_difference = float(np.max(np.abs(gathered.heading_deg - alone.heading_deg)))
    assert prediction_difference < 0.05

    # the VAE: its training, validation and latent scale
    vae_experiment = experiment_file(tmp_path / "tiny_vae.py", "vae_config", root)
    two_processes("train-vae", "--config", str(vae_experiment), "--workdir", str(tmp_path / "vae_two"))
    vae_config = parallel_runs.vae_config(root)
    autoencoder.train(vae_config, tmp_path / "vae_one", progress=False)
    _, vae_params, _, _ = autoencoder.init_state(vae_config)
    vae_two = parallel_runs.final_state(vae_config, tmp_path / "vae_two", {"params": vae_params})
    vae_one = parallel_runs.final_state(vae_config, tmp_path / "vae_one", {"params": vae_params})
    vae_difference = parallel_runs.max_difference(vae_two, vae_one)  # 1.2e-4 seen under fast-math numerics
    vae_bulk = parallel_runs.bulk_difference(vae_two, vae_one)
    assert vae_difference <= adam_atol(vae_config.learning_rate, vae_config.steps)
    assert vae_bulk <= bulk_atol(vae_config.learning_rate, vae_config.steps), vae_bulk
    scales = [json.loads((tmp_path / f"vae_{n}" / "latent_scale.json").read_text())["scaling_factor"]
              for n in ("two", "one")]
    np.testing.assert_allclose(*scales, rtol=1e-4)
    print(f"2 processes against 1: losses {losses}, state max abs difference {difference:.2e} (99.9 % within "
          f"{bulk:.2e}), predictions' heading {prediction_difference:.2e} deg; VAE parameters {vae_difference:.2e} "
          f"(99.9 % within {vae_bulk:.2e}), latent scale {scales}")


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
            lowered = make_step(dtype).lower(p, o, b, jax.random.key(1))  # traced once: its text, then its run
            assert ("bf16" in lowered.as_text()) == (dtype == "bfloat16"), name  # the arithmetic is in bfloat16
            step = lowered.compile()
            p1, o1, _ = step(p, o, b, jax.random.key(1))  # the warm-up's first step has a learning rate of 0
            results[dtype] = step(p1, o1, b, jax.random.key(1))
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
