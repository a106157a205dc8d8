"""A run's orbax checkpoints: saved per step, restored from the newest intact one (a damaged one moved aside, or left
in place in a read-only folder, and said in one line), and a failed save or restore said in one line that names the
step, the folder and what to do."""

from __future__ import annotations

import contextlib
import json
import os
import re
import sys
import time
from pathlib import Path

import jax

from dreamnav_jax import sharding
from dreamnav_jax.errors import UserError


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


class CheckpointSaveError(UserError):
    """A checkpoint could not be written (no space, no permission): training stopped; older checkpoints are intact."""


def save_failure(manager, step: int, error: BaseException) -> CheckpointSaveError:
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
