"""A run folder's `log.jsonl` (one JSON record per logged step, `"kind": "train"`, and per validation, `"kind": "val"`):
appended, read back (a torn last line tolerated), cut back to a step on resume, its last validation (what the
evaluators and refine read of a finished run), and its curves."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import atomic_path, open_no_follow, write_text_atomic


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
