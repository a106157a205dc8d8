"""The training machinery both stages share: parameter rules by path, the optimizer, orbax checkpoints
with resume, the run's `log.jsonl`, its curves, and the loop (`fit`). A stage brings its own step.

A run folder holds `config.json` (`config.write_record`), `checkpoints/`, `log.jsonl` (one JSON record
per logged step, `"kind": "train"`, and per validation, `"kind": "val"`) and `curves.png`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, NamedTuple, Sequence

import jax
import optax

from dreamnav_jax import config as config_lib
from dreamnav_jax import sharding
from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import atomic_path, lock_folder, open_no_follow, writable_folder, write_text_atomic

# ----------------------------------------------------------------------------------------------------
# Parameter rules: one mechanism for weight decay now, freezing and LoRA later


def param_path(key_path: Sequence) -> str:
    """A pytree key path as 'a/b/0/kernel' (NNX's trailing '.value' dropped)."""
    parts = [str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in key_path]
    if parts and parts[-1] == "value":
        parts.pop()
    return "/".join(parts)


def label_params(params, rules: Sequence[tuple[str, Any]], default: Any):
    """A pytree like `params` holding, per leaf, the label of the first rule whose regex fully matches
    the leaf's path (`param_path`), or `default`. Rules are (regex, label) pairs, as big_vision's."""
    compiled = [(re.compile(pattern), label) for pattern, label in rules]

    def label(key_path, _):
        path = param_path(key_path)
        return next((lab for pattern, lab in compiled if pattern.fullmatch(path)), default)

    return jax.tree_util.tree_map_with_path(label, params)


DECAY_RULES = ((r"(.*/)?kernel", True),)  # decay the weights of dense and conv layers only, as big_vision


def decay_mask(params):
    """True for the leaves weight decay applies to (`DECAY_RULES`): kernels, not biases, norms or embeddings."""
    return label_params(params, DECAY_RULES, False)


def trainable_mask(params, trainable: Sequence[str] | None):
    """"train" or "frozen" per leaf: the leaves whose paths fully match a regex of `trainable` train
    (None: every leaf)."""
    if trainable is None:
        return jax.tree.map(lambda _: "train", params)
    return label_params(params, [(pattern, "train") for pattern in trainable], "frozen")


def make_optimizer(params, *, learning_rate: float, warmup_steps: int, steps: int, weight_decay: float,
                   grad_clip: float, trainable: Sequence[str] | None = None) -> optax.GradientTransformation:
    """AdamW with linear warm-up and cosine decay to 1 % of the peak, clipped by global norm, decay masked.

    `trainable`: regexes of the parameter paths that train (`trainable_mask`); the others get exactly
    zero updates and keep no optimizer state. None: all train.
    """
    schedule = optax.warmup_cosine_decay_schedule(0.0, learning_rate, warmup_steps, max(steps, warmup_steps + 1),
                                                  end_value=0.01 * learning_rate)
    adamw = optax.chain(optax.clip_by_global_norm(grad_clip),
                        optax.adamw(schedule, weight_decay=weight_decay, mask=decay_mask))
    if trainable is None:
        return adamw
    mask = trainable_mask(params, trainable)
    if "train" not in jax.tree.leaves(mask):
        raise UserError(f"no parameter path matches the trainable rules {list(trainable)}: nothing would train")
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, mask)


def stop_frozen_gradients(params, trainable: Sequence[str] | None):
    """`params` with `jax.lax.stop_gradient` on the leaves `trainable` leaves frozen (`trainable_mask`): inside a
    loss, autodiff then skips the frozen weights' gradients (their x^T·dy products), while gradients still flow
    through the frozen layers to what trains before them. None: the params as they are."""
    if trainable is None:
        return params
    return jax.tree.map(lambda x, m: x if m == "train" else jax.lax.stop_gradient(x), params,
                        trainable_mask(params, trainable))


# ----------------------------------------------------------------------------------------------------
# Mixed precision: float32 master weights, optimizer and loss; the network's arithmetic in bfloat16 on request

COMPUTE_DTYPES = ("float32", "bfloat16")


def check_compute_dtype(name: str, source: str) -> None:
    if name not in COMPUTE_DTYPES:
        raise UserError(f"{source}: compute_dtype={name!r} is not allowed: it must be one of {', '.join(COMPUTE_DTYPES)}")


def cast_floating(tree, dtype):
    """The floating-point leaves of a pytree cast to `dtype` (a name or a dtype); others kept. Inside a loss, the
    cast of float32 parameters makes the forward run in `dtype` while their gradients arrive in float32."""
    import jax.numpy as jnp

    dtype = jnp.dtype(dtype)
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


# ----------------------------------------------------------------------------------------------------
# Checkpoints


def checkpoint_manager(workdir: str | Path):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    return ocp.CheckpointManager((Path(workdir) / "checkpoints").absolute(), options=options)


def restore_latest(manager, target: dict, *, step: int | None = None):
    """(state, step) from the newest intact checkpoint (or exactly `step`), or None if there is none.

    A checkpoint holds the items of a state dict (e.g. "params", "opt_state") apart, so `target`, a dict
    of pytrees shaped like the saved ones, may name only some: {"params": ...} restores the weights
    without the optimizer (evaluation, or a fine-tune starting from a pretraining run).

    A newest checkpoint that cannot be read (a file cut short, an empty `_METADATA`: a kill or a full disk while
    it was written) is moved aside to `checkpoints-damaged/<step>`, said so, and the next older one is tried; when
    none can be read, a UserError says why for the newest.
    """
    if step is not None:
        return _restore(manager, target, step), step
    failures = []
    for candidate in sorted(manager.all_steps(), reverse=True):
        try:
            state = _restore(manager, target, candidate)
        except UserError as e:
            failures.append((candidate, e))
            continue
        for damaged, error in failures:
            if sharding.is_main_process():  # one line, on stderr: `predict --json` keeps its output JSON
                try:
                    where = f"moved it to {_move_aside(manager, damaged)}"
                except OSError as e:  # a read-only run folder: restore the older one anyway
                    where = f"left it in place ({e.strerror or e})"
                print(f"note: the checkpoint of step {damaged} cannot be read ({_one_line(error.__cause__ or error)}); "
                      f"{where} and restored step {candidate} instead", file=sys.stderr)
        if failures:
            sharding.sync("restore_latest: moved aside")
            manager.reload()
        return state, candidate
    if failures:
        raise failures[0][1]
    return None


def _restore(manager, target: dict, step: int) -> dict:
    import orbax.checkpoint as ocp

    args = {name: ocp.args.StandardRestore(jax.tree.map(ocp.utils.to_shape_dtype_struct, tree))
            for name, tree in target.items()}
    try:
        restored = manager.restore(step, args=ocp.args.Composite(**args))
    except Exception as e:  # orbax and tensorstore raise many kinds: say where, not only what they say
        _drop_unraisable_reads()
        differences = _shape_differences(Path(manager.directory) / str(step), target)
        if differences:
            raise UserError(f"the checkpoint of step {step} in {manager.directory} holds another model than this config "
                            f"builds: {'; '.join(differences[:3])}{' ...' if len(differences) > 3 else ''}. The config "
                            "differs from the one the run was trained with (its config.json edited, or a --set of the "
                            "model's size): use the run's own config, or train the new size into a new workdir") from e
        raise UserError(f"the checkpoint of step {step} in {manager.directory} cannot be read, or does not fit this "
                        "model, or was written by a version of dreamnav-jax before checkpoints held params and "
                        f"opt_state apart ({type(e).__name__}: {str(e)[:300]}); train into a new workdir") from e
    return {name: restored[name] for name in target}


def _drop_unraisable_reads() -> None:
    """Collects the reads a failed restore left pending, with Python's "Exception ignored in <coroutine>" reports
    dropped: tensorstore's traceback per array would otherwise follow the one-line message at some later moment."""
    import gc

    previous = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        gc.collect()
    finally:
        sys.unraisablehook = previous


def _one_line(error: BaseException) -> str:
    """An exception as one short line: its type and its message's first line."""
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0][:200] if text else ''}"


def _shape_differences(folder: Path, target: dict) -> list[str]:
    """What differs between the arrays a checkpoint holds and `target`'s ("params/x/kernel: (3, 4) there, (3, 5)
    here", "... only there"), read from the array shapes orbax records (`<item>/_METADATA`); [] when they agree or
    the record cannot be read (another orbax version: the generic message then)."""
    out = []
    for item, tree in target.items():
        try:
            record = json.loads((folder / item / "_METADATA").read_text())["tree_metadata"]
            saved = {tuple(str(k["key"]) for k in entry["key_metadata"]): tuple(entry["value_metadata"]["write_shape"])
                     for entry in record.values()}
        except (OSError, ValueError, KeyError, TypeError):
            return []
        wanted = {tuple(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path):
                  tuple(getattr(leaf, "shape", ())) for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}
        for key in sorted(saved.keys() | wanted.keys()):
            name = "/".join((item, *key))
            if key not in wanted:
                out.append(f"{name} only there")
            elif key not in saved:
                out.append(f"{name} only here")
            elif saved[key] != wanted[key]:
                out.append(f"{name}: {saved[key]} there, {wanted[key]} here")
    return out


def _move_aside(manager, step: int) -> Path:
    """Moves a damaged checkpoint out of orbax's sight, keeping it (nothing is deleted)."""
    folder = Path(manager.directory) / str(step)
    aside = Path(manager.directory).parent / "checkpoints-damaged" / str(step)
    aside.parent.mkdir(parents=True, exist_ok=True)
    if aside.exists():
        aside = aside.with_name(f"{step}-{int(time.time())}")
    os.replace(folder, aside)
    return aside


def save_checkpoint(manager, step: int, state: dict) -> None:
    import orbax.checkpoint as ocp

    manager.save(step, args=ocp.args.Composite(**{name: ocp.args.StandardSave(tree) for name, tree in state.items()}))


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
# log.jsonl


def append_log(path: Path, record: dict) -> None:
    """Appends one record as a line of strict JSON: a non-finite number is written as null (JSON has no NaN) and
    named under "non_finite"."""
    bad = [k for k, v in record.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        record = {**{k: (None if k in bad else v) for k, v in record.items()}, "non_finite": bad}
    with os.fdopen(open_no_follow(path, os.O_WRONLY | os.O_APPEND, "the run's log"), "a") as f:
        f.write(json.dumps(record, allow_nan=False) + "\n")


def read_log(log_path: Path) -> list[dict]:
    """The records of a run's `log.jsonl`, in order.

    A last line cut short (no newline: the run was killed while writing it) is dropped; any other line
    that is not JSON is a UserError naming it.
    """
    text = Path(log_path).read_text()
    lines = text.split("\n")
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            if number == len(lines) and not text.endswith("\n"):
                break  # a torn last write
            raise UserError(f"{log_path}, line {number}: not JSON") from None
        step = record.get("step") if isinstance(record, dict) else None
        if not isinstance(step, int) or isinstance(step, bool) or step < 0 or not isinstance(record.get("kind"), str):
            raise UserError(f"{log_path}, line {number}: not a log record (an object with a text 'kind' and a whole "
                            f"'step' >= 0): {line[:80]}")
        odd = [k for k, v in record.items() if k not in ("kind", "non_finite")
               and (isinstance(v, bool) or not isinstance(v, (int, float, type(None))))]
        if odd:  # every other field is a measured number (null: not finite)
            raise UserError(f"{log_path}, line {number}: field {odd[0]!r} is {str(record[odd[0]])[:40]!r}, not a number")
        records.append(record)
    return records


def truncate_log(log_path: Path, step: int) -> None:
    """Keeps the records up to `step`: a run killed after its last checkpoint logged steps it will redo."""
    if log_path.exists():
        kept = [r for r in read_log(log_path) if r["step"] <= step]
        write_text_atomic(log_path, "".join(json.dumps(r) + "\n" for r in kept))


def last_validation(workdir: str | Path) -> dict:
    """The newest validation record of a run's `log.jsonl` (step, and the stage's metrics)."""
    log_path = Path(workdir) / "log.jsonl"
    if not log_path.is_file():
        raise UserError(f"{log_path} does not exist: the run has no validation record (train it first)")
    records = [r for r in read_log(log_path) if r.get("kind") == "val"]
    if not records:
        raise UserError(f"{log_path} holds no validation record (a run validates every eval_every steps)")
    return max(records, key=lambda r: r["step"])


def plot_curves(log_path: Path, out_path: Path, *, train_keys: dict[str, str], val_keys: dict[str, str]) -> None:
    """`curves.png`: the training losses `train_keys` ({record key: legend}) on a log scale, then one panel
    per validation metric of `val_keys` ({record key: title})."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_log(log_path)
    train = [r for r in records if r.get("kind") == "train"]
    val = [r for r in records if r.get("kind") == "val"]
    fig, axes = plt.subplots(1, 1 + len(val_keys), figsize=(5 * (1 + len(val_keys)), 4), squeeze=False)
    axes = axes[0]
    for key, legend in train_keys.items():
        axes[0].plot([r["step"] for r in train if key in r], [r[key] for r in train if key in r], label=legend,
                     alpha=1.0 if key == "loss" else 0.7)
    axes[0].set_yscale("log")
    axes[0].set_title("training loss")
    axes[0].legend()
    for ax, (key, title) in zip(axes[1:], val_keys.items()):
        ax.plot([r["step"] for r in val if key in r], [r[key] for r in val if key in r], marker="o")
        ax.set_title(title)
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)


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


class CheckpointSaveError(UserError):
    """A checkpoint could not be written (no space, no permission): training stopped; older checkpoints are intact."""


def _save_failure(manager, step: int, error: BaseException) -> CheckpointSaveError:
    """The one-line error of a failed save: the step (read from the failed folder's name when the failure surfaced
    later, orbax writing in the background), the reason, and the newest intact checkpoint."""
    text = str(error)
    failed = re.search(r"checkpoints/(\d+)\.orbax-checkpoint-tmp", text)
    step = int(failed.group(1)) if failed else step
    cause = error
    while cause is not None and not isinstance(cause, OSError):
        cause = cause.__cause__ or cause.__context__
    known = None
    if cause is not None and cause.strerror:
        reason = known = f"{cause.strerror}" + (f" ({cause.filename})" if cause.filename else "")
    else:
        known = re.search(r"(No space left on device|Permission denied|Read-only file system|File name too long"
                          r"|Disk quota exceeded)", text)
        reason = known.group(1) if known else (text.splitlines() or [type(error).__name__])[0][:300]
    with contextlib.suppress(Exception):  # let the saves in flight end, so that they count as intact
        manager.wait_until_finished()
    folder = Path(manager.directory)
    try:  # orbax names a finished checkpoint by its step alone (an unfinished one has a suffix)
        steps = sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit() and p.is_dir())
    except OSError:
        steps = []
    where = f"the newest intact checkpoint is step {steps[-1]}" if steps else "no checkpoint was written yet"
    advice = "Free space or fix the folder's permissions" if known else "Fix the cause"
    return CheckpointSaveError(f"could not save step {step} in {folder}: {reason}; {where}. {advice}, then run the "
                               "same command to resume")


class _QuietSaveThreads:
    """Drops orbax's own logged tracebacks of a failed background save while `fit` runs: `fit` reports the
    failure itself, in one line (`_save_failure`)."""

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
            raise _save_failure(manager, saving, e) from None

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
                    raise _save_failure(manager, done, e) from None
                saving = done
        finish_saves()
    except BaseException:  # an interrupted run (Ctrl-C) still completes the checkpoint it was writing
        with contextlib.suppress(Exception):  # ... without hiding why it stopped
            manager.wait_until_finished()
        raise
    finally:
        logging.getLogger("absl").removeFilter(quiet)
    return state, last_val
