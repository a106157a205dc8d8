"""JAX's compiles: the persistent compilation cache (on for every `dreamnav` command and for the test suite), and
the seconds spent compiling (the demo's phases report them).

On CPU a short run spends much of its time compiling. The cache keeps each compiled program on disk, so a rerun, a
second model of one shape (the demo's rows) and the suite's fixtures of one shape load it instead of compiling it
again. JAX keys an entry by the program itself (its HLO, not its source lines), the compile options, the device and
the jax and jaxlib versions, so an entry left by another version or another program is never used: a stale cache
costs disk, never a wrong result. Delete the folder at any time to reclaim the space.

Where it lives: `$DREAMNAV_COMPILE_CACHE` where set (`off`, `0` or empty turns it off); otherwise JAX's own
`$JAX_COMPILATION_CACHE_DIR` where a user set it; otherwise inside the virtual environment the command runs from
(`.venv/jax-compile-cache`, gone with the venv), or `~/.cache/dreamnav/jax-compile-cache` outside one. The processes
a command starts inherit the choice.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV = "DREAMNAV_COMPILE_CACHE"
# JAX's defaults (cache what took 1 s to compile, at least a file system's block) are made for accelerators; on
# CPU every program is kept, however short its compile: the eager ops that initialise a model (one per parameter
# shape) take 0.03 to 0.1 s each at LLVM's level 0 and were compiled again in every process under a 0.1 s floor. A
# process initialising QUICK's VAE and three world models, its cache filled by another: 7.3 to 7.8 s with the 0.1 s
# floor, 3.9 to 4.7 s with none (three runs each; 126 entries against 38, 1.4 MB against 1.0)
SETTINGS = {"jax_persistent_cache_min_compile_time_secs": 0.0, "jax_persistent_cache_min_entry_size_bytes": -1}


def cache_dir() -> Path | None:
    """The folder the cache uses, or None where `$DREAMNAV_COMPILE_CACHE` turns it off."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off", "no", "false") else Path(value).expanduser()
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    if sys.prefix != sys.base_prefix:  # a virtual environment: the cache goes where the compiled code came from
        return Path(sys.prefix) / "jax-compile-cache"
    from dreamnav_jax.fileio import user_cache_dir

    return user_cache_dir() / "jax-compile-cache"


def enable_cache() -> Path | None:
    """Turns the cache on (or off, as `cache_dir` says) for this process and the processes it starts; returns its
    folder. A folder that cannot be made or written turns it off, where JAX would warn at every entry: a run without
    the cache only compiles more."""
    directory = cache_dir()
    if directory is not None:
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError:
            directory = None
    if directory is not None and not os.access(directory, os.W_OK):
        directory = None
    settings = {"jax_enable_compilation_cache": directory is not None}
    if directory is not None:
        settings["jax_compilation_cache_dir"] = str(directory)
        settings.update({name: value for name, value in SETTINGS.items() if name.upper() not in os.environ})
    os.environ[ENV] = str(directory) if directory is not None else "off"
    for name, value in settings.items():
        os.environ[name.upper()] = str(value).lower() if isinstance(value, bool) else str(value)  # jax reads these
        if "jax" in sys.modules:  # at import; where it is imported already, they are set in place
            import jax

            jax.config.update(name, value)
    return directory


def _jaxlib_version() -> tuple[int, ...]:
    """(major, minor) of the installed jaxlib; () where it cannot be read (a build without package metadata), which
    counts as older than every version named here."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return tuple(int(part) for part in version("jaxlib").split(".")[:2] if part.isdigit())
    except PackageNotFoundError:
        return ()


# What the suite compiles with (tests/conftest.py), where compiling matters more than the code's speed. LLVM's
# optimisation level 0 for XLA's CPU code: XLA's convolutions and matrix products call prebuilt library kernels, so
# the level changes only the fused elementwise loops LLVM compiles: at 0 a compile-bound test took 98 s instead of
# 183 s, a training-bound one 239 s either way (measured from an empty cache). Elementwise-heavy work pays: QUICK's
# rendering took 337 s instead of 75 and its Stage I evaluation (matching, RANSAC, splatting) 339 instead of 120, so
# the demo, QUICK included, keeps XLA's default (3). And XLA's older fusion emitters (`make test-numerics`' "isa"
# variant runs them too): side by side from empty caches, the compile-bound test took 124 s instead of 147 and the
# VAE test (convolutions) 368 s either way. A model trained with these settings trains to other last digits than in
# users' commands; `make test-numerics`' "isa" variant runs the suite at level 3, theirs. XLA stops at a flag it does
# not know, so the emitters are named only where jaxlib is the version they were measured on (0.10) or later.
FAST_COMPILE_FLAG = "--xla_backend_optimization_level=0"
OLDER_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters=false"
KNOWS_EMITTERS = _jaxlib_version() >= (0, 10)


# XLA's default level (3) for the programs that compute far more than they compile, whatever level the process asks
# for: rendering, Stage I's matching, RANSAC and splatting over a split's pairs (`CoarseFunctions.evaluation_options`)
# and the geometric baseline's matching. Their loops are elementwise, where level 0 costs most, and each compiles once
# per shape. On the demo test's tiny config at level 0 from an empty cache, it took the run from 1,274 s to 1,138
# (rendering 49 s to 16, Stage I evaluation 295 to 197). The warp scorers and eval-world's warped views stay at the
# process's level: there they compiled more than they saved (servo 54 s to 67, fidelity 68 to 77). jax takes the
# options only on a top-level jit: `jax.jit(fn, compiler_options=compiles.COMPUTE_BOUND)`. They keep XLA's newer
# fusion emitters too, where the suite (`make test-numerics`' variants included) takes the older: with the older, the
# demo test's data phase took 29 s instead of 23, side by side. So these programs compute in the suite as in users'
# commands, and a user's own `--xla_cpu_use_fusion_emitters=false` does not reach them. (The option is part of the
# persistent cache's key: a cache filled before it compiles these programs once more.)
COMPUTE_BOUND = {"xla_backend_optimization_level": 3,
                 **({"xla_cpu_use_fusion_emitters": True} if KNOWS_EMITTERS else {})}

# A Stage I, VAE or world-model training run of this many steps computes more than its step compiles, so its step
# compiles as `COMPUTE_BOUND` whatever the process's level. Measured on the suite's VAE (convolutions, 400 steps),
# one run after the other with the cores to themselves: at level 0 0.41 s a step and a 14 s compile, at
# `COMPUTE_BOUND` 0.26 s and 26 s; its test's fixture 196 s against 167. Users' commands compile at XLA's default,
# which these options are, unless their own XLA_FLAGS say otherwise: for these steps the options then override a
# user's level and emitters.
LONG_RUN_STEPS = 200
# A run shorter than this compiles far more than it computes, so its step (and the world model's validation loss)
# compiles as `FAST_COMPILES` whatever the process's level: what the suite's runs (2 to 60 steps) compiled with
# already, and `make demo QUICK=1`'s (10 to 40 steps), whose world model's steps took 24 to 33 s each to compile at
# XLA's default. Between the two thresholds a step takes the process's level: the default demo's 150-step finetune
# keeps the programs (and the last digits) it had.
SHORT_RUN_STEPS = 100
# LLVM's level 0 and XLA's older fusion emitters as a top-level jit's options (`fast_compiles` sets them for a
# whole process)
FAST_COMPILES = {"xla_backend_optimization_level": 0,
                 **({"xla_cpu_use_fusion_emitters": False} if KNOWS_EMITTERS else {})}


def train_step_options(steps: int) -> dict | None:
    """The compiler options of a training run's step: `COMPUTE_BOUND` for a run of `LONG_RUN_STEPS` or more,
    `FAST_COMPILES` for one shorter than `SHORT_RUN_STEPS`, else None (the process's)."""
    if steps >= LONG_RUN_STEPS:
        return COMPUTE_BOUND
    return short_run_options(steps)


def short_run_options(steps: int) -> dict | None:
    """The compiler options of a short run's programs other than its step (the world model's validation loss, run
    once a validation): `FAST_COMPILES` for a run shorter than `SHORT_RUN_STEPS`, else None (the process's)."""
    return FAST_COMPILES if steps < SHORT_RUN_STEPS else None


def fast_compiles(env: dict | None = None) -> None:
    """Adds `FAST_COMPILE_FLAG` and `OLDER_EMITTERS_FLAG` to `env`'s `XLA_FLAGS` (default: this process's
    environment, which the processes it starts inherit), each unless the flags name it themselves. XLA reads its
    flags once, when JAX's backend starts: call this before the first computation."""
    env = os.environ if env is None else env
    flags = env.get("XLA_FLAGS", "")
    wanted = [FAST_COMPILE_FLAG] + ([OLDER_EMITTERS_FLAG] if KNOWS_EMITTERS else [])
    added = [flag for flag in wanted if flag.split("=")[0] not in flags]
    env["XLA_FLAGS"] = " ".join([flags, *added]).strip()


# what JAX spends before a program runs: tracing to a jaxpr, lowering to MLIR, and XLA's compile (or the cache's load)
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")
_totals = {"seconds": 0.0, "compiles": 0, "cache_hits": 0}
_listening = False


def totals() -> dict:
    """Since the first call, in this process: {"seconds": tracing, lowering and compiling, "compiles": XLA compiles
    asked for, "cache_hits": those the persistent cache answered}. Subtract two readings for a span."""
    global _listening
    if not _listening:
        from jax import monitoring

        monitoring.register_event_duration_secs_listener(_on_duration)
        monitoring.register_event_listener(_on_event)
        _listening = True
    return dict(_totals)


def _on_duration(event: str, seconds: float, **_) -> None:
    if event in _COMPILE_EVENTS:
        _totals["seconds"] += seconds
        _totals["compiles"] += event == _COMPILE_EVENTS[-1]


def _on_event(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _totals["cache_hits"] += 1
