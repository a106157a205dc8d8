"""The training run both stages share: its folder (whose checkpoints it holds), resume, and the loop (`fit`). A stage
brings its own step. The parameters and optimizer are `optim`'s, the checkpoints `checkpoints`', the log
`run_log`'s.

A run folder holds `config.json` (`config.write_record`), `checkpoints/`, `log.jsonl` (one JSON record
per logged step, `"kind": "train"`, and per validation, `"kind": "val"`) and `curves.png`.
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, NamedTuple

import jax

from dreamnav_jax import config as config_lib
from dreamnav_jax import sharding
from dreamnav_jax.checkpoints import checkpoint_manager, restore_latest, save_checkpoint, save_failure
from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import lock_folder, writable_folder
from dreamnav_jax.run_log import append_log, plot_curves, truncate_log

# ----------------------------------------------------------------------------------------------------
# Whose checkpoints a run folder holds


def check_same_run(config, workdir: Path, latest_step: int | None, resumable: Iterable[str], *,
                   purpose: str = "resume") -> None:
    """Refuses to use checkpoints that another config made, or whose config record is missing.

    `resumable`: the dotted fields that may differ (for a resumed run: how long it trains, where the data
    is). `purpose`: "resume" or "evaluate", for the message.
    """
    if latest_step is None:
        return
    old = config_lib.read_record(workdir)
    advice = (f"Train into another workdir, or delete {workdir}." if purpose == "resume" else
              "Evaluate with the config (and --set overrides) the run was trained with.")
    if old is None:
        raise UserError(f"{workdir} holds checkpoints (step {latest_step}) but no {config_lib.RECORD_NAME}, so "
                        "nothing says which config made them (an older version of dreamnav-jax wrote config.txt). "
                        + advice)
    differ = config_lib.differences(old, config_lib.to_record(config), ignore=resumable,
                                    defaults=config_lib.defaults_record(config))
    if differ:
        shown = "; ".join(differ[:6]) + (f"; and {len(differ) - 6} more" if len(differ) > 6 else "")
        what = ("resuming them under this one would mix two recipes" if purpose == "resume" else
                "evaluating them under this one would score another model than the one trained")
        raise UserError(f"{workdir} holds checkpoints (step {latest_step}) of another config; {what}. "
                        f"The run's config differs in: {shown}. {advice}")


# ----------------------------------------------------------------------------------------------------
# A run: its folder, resume, the loop


class Run(NamedTuple):
    workdir: Path
    manager: Any
    latest_step: int | None  # the newest checkpoint when the run opened (None: a fresh run)
    log_path: Path


def open_run(config, workdir: str | Path, resumable: Iterable[str]) -> Run:
    """Creates (or reopens) a run folder: refuses another config's checkpoints, records this config. With several
    processes, process 0 holds the folder's lock and writes the record; every process checks the config."""
    main = sharding.is_main_process()
    workdir = writable_folder(workdir, "the workdir") if main else Path(workdir)
    if main:
        lock_folder(workdir, "the workdir")
    sharding.sync("open_run: folder")
    manager = checkpoint_manager(workdir)
    latest_step = manager.latest_step()
    check_same_run(config, workdir, latest_step, resumable)
    sharding.sync("open_run: checked")
    if main:
        config_lib.write_record(workdir, config)
    return Run(workdir, manager, latest_step, workdir / "log.jsonl")


def resume(run: Run, state: dict):
    """(state, start step): the newest checkpoint's, or the fresh `state` at step 0; the log is cut back to
    the restored step (a run killed after its last checkpoint logged steps it will redo)."""
    restored = restore_latest(run.manager, state)
    start = 0
    if restored is not None:
        state, start = restored
        if sharding.is_main_process():
            print(f"resumed from the checkpoint of step {start} in {run.workdir / 'checkpoints'}")
    if sharding.is_main_process():
        truncate_log(run.log_path, start)
    return state, start


def train_run(run: Run, config, state, start: int, step_fn: Callable, batches: Iterator[dict], validate: Callable,
              curves: dict, *, progress: bool = True):
    """`fit` with the schedule of `config` (steps, batch_size, log_every, eval_every, checkpoint_every,
    name), then `curves.png` (`curves`: plot_curves' keys); returns (state, the last validation record,
    made now if the run had nothing left to train)."""
    state, last_val = fit(state, step_fn, batches, start=start, steps=config.steps, batch_size=config.batch_size,
                          log_every=config.log_every, eval_every=config.eval_every,
                          checkpoint_every=config.checkpoint_every, validate=validate, manager=run.manager,
                          log_path=run.log_path, desc=config.name, progress=progress)
    if not last_val:
        last_val = validate(state)
    if run.log_path.exists() and sharding.is_main_process():
        plot_curves(run.log_path, run.workdir / "curves.png", **curves)
    return state, last_val


class NonFiniteError(UserError):
    """Training produced a non-finite loss or gradient norm: stopped before it reached a checkpoint or the log."""


def check_finite(metrics: dict, step: int, manager) -> None:
    """Raises NonFiniteError naming the step when the step's loss (or gradient norm) is NaN or infinite; the
    state that step made is then never saved, and the newest checkpoint is the last finite one."""
    values = {k: float(metrics[k]) for k in ("loss", "grad_norm") if k in metrics}
    bad = {k: v for k, v in values.items() if not math.isfinite(v)}
    if bad:
        manager.wait_until_finished()
        kept = manager.latest_step()
        where = f"the newest checkpoint, step {kept}, is kept" if kept is not None else "no checkpoint was written yet"
        raise NonFiniteError(f"step {step}: {', '.join(f'{k} = {v}' for k, v in bad.items())}; training stopped before "
                             f"saving it ({where}, in {manager.directory}). Lower the learning rate or check the "
                             "data, then run the same command to resume from that checkpoint")


class _QuietSaveThreads:
    """Drops orbax's own logged tracebacks of a failed background save while `fit` runs: `fit` reports the
    failure itself, in one line (`checkpoints.save_failure`)."""

    def filter(self, record) -> bool:
        message = record.getMessage()
        return not any(text in message for text in ("background save thread", "Save Finalize thread",
                                                    "_SignalingThread.run() raised an exception"))


def fit(state, train_step: Callable, batches: Iterator[dict], *, start: int, steps: int, batch_size: int,
        log_every: int, eval_every: int, checkpoint_every: int, validate: Callable, manager, log_path: Path,
        desc: str, progress: bool = True):
    """Runs `train_step` from step `start` to `steps`; returns (state, the last validation record).

    train_step(state, batch, step) -> (state, metrics: a dict of scalars with at least "loss");
    validate(state) -> dict.
    Logs every `log_every` steps (metrics, images/s, the fraction of time spent waiting for data),
    validates every `eval_every`, checkpoints the whole `state` pytree every `checkpoint_every`, and
    always at the last step. With several processes, each runs this loop in step (the checkpoint is written
    collectively); process 0 alone writes the log and shows the progress bar.
    """
    from tqdm.auto import tqdm

    main = sharding.is_main_process()
    progress = progress and main

    last_val: dict = {}
    wait_s = step_s = 0.0
    window_steps, window_start = 0, time.perf_counter()
    bar = tqdm(range(start, steps), initial=start, total=steps, desc=desc, disable=not progress)
    saving = start

    def finish_saves():
        try:
            manager.wait_until_finished()
        except Exception as e:  # noqa: BLE001 - whatever orbax raises for a failed write
            raise save_failure(manager, saving, e) from None

    import logging

    quiet = _QuietSaveThreads()
    logging.getLogger("absl").addFilter(quiet)
    try:
        for step in bar:
            t0 = time.perf_counter()
            batch = next(batches)
            t1 = time.perf_counter()
            new_state, metrics = train_step(state, batch, step)
            jax.block_until_ready(metrics)  # so that step time and data wait are measured apart
            t2 = time.perf_counter()
            check_finite(metrics, step + 1, manager)
            state = new_state
            wait_s, step_s, window_steps = wait_s + (t1 - t0), step_s + (t2 - t1), window_steps + 1
            done = step + 1
            if done % log_every == 0 or done == steps:
                metrics = {k: float(v) for k, v in metrics.items()}
                elapsed = time.perf_counter() - window_start
                if main:
                    append_log(log_path, {"kind": "train", "step": done, **metrics, "seconds": elapsed,
                                          "images_per_s": window_steps * batch_size / max(elapsed, 1e-9),
                                          "data_wait_fraction": wait_s / max(wait_s + step_s, 1e-9)})
                bar.set_postfix(loss=f"{metrics['loss']:.3f}")
                wait_s = step_s = 0.0
                window_steps, window_start = 0, time.perf_counter()
            if done % eval_every == 0 or done == steps:
                last_val = validate(state)
                if main:
                    append_log(log_path, {"kind": "val", "step": done, **last_val})
                window_steps, window_start = 0, time.perf_counter()
            if done % checkpoint_every == 0 or done == steps:
                try:
                    save_checkpoint(manager, done, state)
                except Exception as e:  # noqa: BLE001 - this save's, or (surfacing now) the previous one's failure
                    raise save_failure(manager, done, e) from None
                saving = done
        finish_saves()
    except BaseException:  # an interrupted run (Ctrl-C) still completes the checkpoint it was writing
        with contextlib.suppress(Exception):  # ... without hiding why it stopped
            manager.wait_until_finished()
        raise
    finally:
        logging.getLogger("absl").removeFilter(quiet)
    return state, last_val
