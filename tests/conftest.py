"""Shared fixtures: small data sets in the PairUAV layout, written once per session where read-only."""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from dreamnav_jax import compiles
from dreamnav_jax.synth import layout

import schedule

# the suite's fixtures of one shape, its two workers and a rerun share compiled programs, as the commands do
compiles.enable_cache()
# the suite compiles more than it computes: LLVM's level 0 for XLA's CPU code and XLA's older fusion emitters
# (`compiles.fast_compiles`; a compile-bound test 148 s instead of 278 s at XLA's default level, and 124 s instead of
# 147 with the older emitters, README "make test"), each unless XLA_FLAGS name it. Set before JAX's backend starts;
# the tests' subprocesses get them too (`parallel_runs.cpu_env`). The programs that compute more than they compile
# keep XLA's defaults whatever the process's (`compiles.COMPUTE_BOUND`).
compiles.fast_compiles()


def _log_compiles(path: str) -> None:
    """Appends one tab-separated line per JAX compile event to `path`: the test (pytest's current one), the function,
    the event and its seconds. `DREAMNAV_COMPILE_LOG=FILE make test` says which tests compile what (README "make
    test")."""
    from jax import monitoring

    def write(fun_name: str, event: str, seconds: float) -> None:
        test = os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" ", 1)[0]
        with open(path, "a") as f:  # the workers' lines are short appends, which do not interleave
            f.write(f"{test}\t{fun_name}\t{event.rsplit('/', 1)[-1]}\t{seconds:.4f}\n")

    def on_duration(event: str, seconds: float, fun_name: str = "", **_) -> None:
        if event.startswith("/jax/core/compile/"):
            write(fun_name, event, seconds)

    def on_event(event: str, **_) -> None:
        if event == "/jax/compilation_cache/cache_hits":  # the compile just logged was the cache's load
            write("", event, 0.0)

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)


if os.environ.get("DREAMNAV_COMPILE_LOG"):
    _log_compiles(os.environ["DREAMNAV_COMPILE_LOG"])

_file_seconds: defaultdict[str, float] = defaultdict(float)  # this run's, where DREAMNAV_FILE_SECONDS=record


def pytest_configure(config):
    config.option.loadscopereorder = False  # xdist's own order (by test count) off: files go out as sorted below


def pytest_collection_modifyitems(config, items):
    schedule.slowest_files_first(items, schedule.read_seconds())


def pytest_runtest_logreport(report):
    if os.environ.get("DREAMNAV_FILE_SECONDS") == "record":  # the controller sees every worker's reports
        _file_seconds[Path(report.nodeid.split("::")[0]).name] += report.duration


def pytest_sessionfinish(session, exitstatus):
    """`DREAMNAV_FILE_SECONDS=record make test` rewrites tests/file_seconds.json from the controller, after a run of
    the whole suite that passed: a narrowed, failed or stopped run's sums would understate its files."""
    config = session.config
    if os.environ.get("DREAMNAV_FILE_SECONDS") != "record" or hasattr(config, "workerinput"):
        return
    option = config.option
    narrowed = (config.args_source != pytest.Config.ArgsSource.TESTPATHS or option.keyword or option.markexpr
                or option.deselect or getattr(option, "lf", False) or getattr(option, "failedfirst", False))
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if narrowed or exitstatus != 0:
        reporter.write_sep("-", f"DREAMNAV_FILE_SECONDS=record: {schedule.SECONDS_FILE} left as it was (only a "
                           "whole suite that passes is recorded)")
        return
    schedule.record(dict(_file_seconds))
    reporter.write_sep("-", f"DREAMNAV_FILE_SECONDS=record: {len(_file_seconds)} files' seconds in "
                       f"{schedule.SECONDS_FILE}")


def noise_frames(seed: int, size_px: int = 16) -> dict[int, np.ndarray]:
    """54 frames of random pixels: cheap stand-ins where only the layout matters."""
    rng = np.random.default_rng(seed)
    return {f: rng.integers(0, 256, (size_px, size_px, 3), dtype=np.uint8) for f in range(1, 55)}


def colour_frames(frames, size_px: int = 16) -> dict[int, np.ndarray]:
    """Frames of one flat colour each (grey level 4·f), so a decoded image tells which frame it was."""
    return {f: np.full((size_px, size_px, 3), 4 * f, np.uint8) for f in frames}


def frame_from_colour(image: np.ndarray) -> int:
    return int(round(float(image.mean()) / 4))


class StepCompiled(Exception):
    """Raised by `step_options_asked`'s spy: the run stopped where its step would compile."""


@pytest.fixture
def step_options_asked(monkeypatch):
    """`asked(train_call) -> compiler options`: what a training run asks `DataParallel.step` to compile its step with,
    the run stopped there (nothing compiles, nothing trains)."""
    from dreamnav_jax import sharding

    asked = []

    def spy(self, fn, compiler_options=None):
        asked.append(compiler_options)
        raise StepCompiled

    monkeypatch.setattr(sharding.DataParallel, "step", spy)

    def run(train_call):
        with pytest.raises(StepCompiled):
            train_call()
        return asked.pop()

    return run


@pytest.fixture(scope="session")
def full_root(tmp_path_factory):
    """Read-only for tests: 3 full train buildings (54 frames, 2,916 pairs each) and a masked test split of 2."""
    root = tmp_path_factory.mktemp("pairuav_full")
    for b in range(3):
        layout.write_building(root, "train", f"{b + 1:04d}", noise_frames(b))
    layout.write_masked_test(root, [(f"t{b}", colour_frames(range(1, 55))) for b in range(2)], seed=0)
    return root


@pytest.fixture
def small_root(tmp_path):
    """A fresh, writable root per test: one train building of frames 1..3 (9 pairs)."""
    layout.write_building(tmp_path, "train", "0001", colour_frames([1, 2, 3]))
    return tmp_path
