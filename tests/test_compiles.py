"""JAX's persistent compilation cache as the commands and the suite turn it on, and the compile accounting the
demo's phases report."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from dreamnav_jax import compiles

from numerics import EPS32

# a program, its compile accounting and the cache's folder, in a process of its own (JAX reads the cache's settings
# once per process)
PROGRAM = """
import json, sys
from dreamnav_jax import compiles
folder = compiles.enable_cache()
import jax, jax.numpy as jnp
compiles.totals()
x = jnp.arange(64.0).reshape(8, 8)
y = jax.jit(lambda a: jnp.tanh(a @ a.T).sum(axis=0))(x)
print(json.dumps({"folder": str(folder), "totals": compiles.totals(), "y": [float(v) for v in y]}))
"""


def run_program(env: dict) -> dict:
    done = subprocess.run([sys.executable, "-c", PROGRAM], env={**os.environ, **env}, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.splitlines()[-1])


def test_a_second_process_loads_what_the_first_compiled_and_computes_the_same(tmp_path):
    # every program cached, however fast it compiled: this one takes milliseconds
    env = {compiles.ENV: str(tmp_path / "cache"), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    first = run_program(env)
    assert first["folder"] == str(tmp_path / "cache")
    assert first["totals"]["compiles"] >= 1 and first["totals"]["cache_hits"] == 0 and first["totals"]["seconds"] > 0
    assert any((tmp_path / "cache").iterdir())
    second = run_program(env)
    assert second["totals"]["cache_hits"] == second["totals"]["compiles"] == first["totals"]["compiles"]
    assert second["y"] == first["y"]


def test_the_cache_is_off_where_asked_and_a_users_jax_setting_counts_where_ours_is_unset(tmp_path, monkeypatch):
    for off in ("off", "", "0"):
        monkeypatch.setenv(compiles.ENV, off)
        assert compiles.cache_dir() is None
    every = {"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    run_program({compiles.ENV: str(tmp_path / "warm"), **every})
    # "off" wins over a JAX setting inherited from a parent (the suite's own cache folder, say)
    off = run_program({compiles.ENV: "off", "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "warm"), **every})
    assert off["folder"] == "None" and off["totals"]["compiles"] >= 1 and off["totals"]["cache_hits"] == 0
    monkeypatch.delenv(compiles.ENV)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "theirs"))
    assert compiles.cache_dir() == tmp_path / "theirs"
    monkeypatch.setenv(compiles.ENV, str(tmp_path / "ours"))
    assert compiles.cache_dir() == tmp_path / "ours"


def test_a_folder_that_cannot_be_made_turns_the_cache_off(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    # (in a process of its own: turning the cache off here would turn it off for the rest of the suite's worker)
    assert run_program({compiles.ENV: str(blocker / "cache")})["folder"] == "None"


def test_a_virtual_environment_keeps_the_cache_inside_it(monkeypatch):
    monkeypatch.delenv(compiles.ENV, raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setattr(sys, "prefix", "/somewhere/.venv")
    monkeypatch.setattr(sys, "base_prefix", "/usr")
    assert compiles.cache_dir() == Path("/somewhere/.venv/jax-compile-cache")


def test_fast_compiles_adds_level_0_and_the_older_emitters_unless_the_flags_name_them_and_computes_the_same(tmp_path):
    emitters = [compiles.OLDER_EMITTERS_FLAG] if compiles.KNOWS_EMITTERS else []
    fast = " ".join([compiles.FAST_COMPILE_FLAG, *emitters])
    env = {}
    compiles.fast_compiles(env)
    assert env["XLA_FLAGS"] == fast
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    compiles.fast_compiles(env)
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=4 {fast}"
    env = {"XLA_FLAGS": "--xla_backend_optimization_level=3"}
    compiles.fast_compiles(env)  # the user's level stands
    assert env["XLA_FLAGS"] == " ".join(["--xla_backend_optimization_level=3", *emitters])
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    compiles.fast_compiles(env)  # and the user's emitters
    assert env["XLA_FLAGS"] == f"--xla_cpu_use_fusion_emitters=true {compiles.FAST_COMPILE_FLAG}"
    # the same program at both levels: the same values to float32 rounding, each level its own cache entry (the
    # suite's programs are never served to the demo, QUICK included, nor the demo's to the suite)
    every = {compiles.ENV: str(tmp_path / "cache"), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    default = run_program({**every, "XLA_FLAGS": "--xla_backend_optimization_level=3"})
    quick = run_program({**every, "XLA_FLAGS": fast})
    assert quick["totals"]["cache_hits"] == 0 < quick["totals"]["compiles"]
    np.testing.assert_allclose(quick["y"], default["y"], rtol=8 * EPS32)


# the orbit renderer's program (a `compiles.COMPUTE_BOUND` one) and the public `render` vmapped, on the same poses
# (the first process writes them: made eagerly, they take the process's level's digits), in a process of its own;
# and `render_orbit` from the orbit states: a digest of each one's bytes
RENDER = """
import functools, hashlib, json, os, sys
import jax, jax.numpy as jnp, numpy as np
from dreamnav_jax.pairuav import geometry
from dreamnav_jax.synth import render as renderer, world
from dreamnav_jax.synth.scene import SceneConfig, generate_scene
scene = world.to_device(generate_scene(3, config=SceneConfig(extent_m=128)))
azimuth, distance = np.linspace(0, 300, 6).astype(np.float32), np.linspace(40, 120, 6).astype(np.float32)
if not os.path.exists(sys.argv[1]):
    np.savez(sys.argv[1], *map(np.asarray, geometry.camera_pose(jnp.asarray(azimuth), jnp.asarray(distance))))
poses = np.load(sys.argv[1])
position, rotation = jnp.asarray(poses["arr_0"]), jnp.asarray(poses["arr_1"])
digest = lambda images: hashlib.sha256(np.asarray(images).tobytes()).hexdigest()
program = renderer._render_poses(scene, position, rotation, size_px=32, supersample=1, hfov_deg=60.0)
plain = jax.vmap(functools.partial(renderer.render, size_px=32), in_axes=(None, 0, 0))(scene, position, rotation)
orbit = renderer.render_orbit(scene, azimuth, distance, size_px=32)
print(json.dumps({"program": digest(program), "plain": digest(plain), "orbit": digest(orbit)}))
"""


def test_a_compute_bound_program_compiles_at_xlas_default_level_in_a_level_0_process(tmp_path):
    """The renderer's program at XLA's defaults in a process of the suite's settings (`compiles.fast_compiles`):
    the bytes of a level-3 process on the same poses. And `render_orbit` computes what the public `render` computes
    at the same level (its poses made outside the program, as `render`'s caller makes them: inside, fusion moved
    0.4 % of the pixels' bytes)."""
    def run(flags):
        env = {**os.environ, compiles.ENV: "off", "XLA_FLAGS": flags}
        done = subprocess.run([sys.executable, "-c", RENDER, str(tmp_path / "poses.npz")], env=env,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout.splitlines()[-1])

    default = run("--xla_backend_optimization_level=3")
    suite = {}
    compiles.fast_compiles(suite)
    fast = run(suite["XLA_FLAGS"])
    assert default["program"] == default["plain"] == default["orbit"]
    assert fast["program"] == default["program"]
