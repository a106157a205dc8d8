"""The predictions file: what every evaluator writes and `dreamnav submit` / `dreamnav score` read.

An `.npz` with `heading_deg` (N,) and `range_m` (N,) float32, `keys` (N,) bytes naming each pair
(`<building>/<pair file stem>`, see `PairIndex.keys`), and the `split` they belong to. Keys make the
file independent of row order: `align` puts predictions into any index's order and says what is missing.
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import load_npz, save_npz_atomic
from dreamnav_jax.pairuav.dataset import PairIndex


@dataclasses.dataclass(frozen=True)
class Predictions:
    heading_deg: np.ndarray  # (N,) float32
    range_m: np.ndarray  # (N,) float32
    keys: np.ndarray  # (N,) bytes
    split: str

    def __len__(self) -> int:
        return len(self.keys)


def save_predictions(path: str | os.PathLike, index: PairIndex, heading_deg, range_m) -> None:
    """Writes predictions for every pair of `index`, in its order (N = len(index))."""
    heading_deg, range_m = np.asarray(heading_deg, np.float32), np.asarray(range_m, np.float32)
    if heading_deg.shape != (len(index),) or range_m.shape != (len(index),):
        raise ValueError(f"need ({len(index)},) predictions for {index.split}, got {heading_deg.shape} and {range_m.shape}")
    save_npz_atomic(path, heading_deg=heading_deg, range_m=range_m, keys=index.keys, split=np.str_(index.split))


def load_predictions(path: str | os.PathLike) -> Predictions:
    z = load_npz(path, what="predictions file", required=("heading_deg", "range_m", "keys", "split"))
    for name in ("heading_deg", "range_m"):
        if not (np.issubdtype(z[name].dtype, np.floating) or np.issubdtype(z[name].dtype, np.integer)):
            raise UserError(f"predictions file {path}: {name} is stored as {z[name].dtype} "
                            f"({'text' if z[name].dtype.kind in 'US' else z[name].dtype.kind}), not as numbers")
    if z["keys"].dtype.kind not in "SU" or z["split"].dtype.kind not in "SU":
        raise UserError(f"predictions file {path}: keys and split must be text (bytes or str), not "
                        f"{z['keys'].dtype} and {z['split'].dtype}")
    # text keys are the index's UTF-8 bytes (`PairIndex.keys`), not numpy's ASCII default
    keys = np.char.encode(z["keys"], "utf-8") if z["keys"].dtype.kind == "U" else z["keys"].astype(bytes)
    pred = Predictions(z["heading_deg"].astype(np.float32), z["range_m"].astype(np.float32), keys,
                       str(z["split"]))
    if not (pred.heading_deg.shape == pred.range_m.shape == pred.keys.shape) or pred.keys.ndim != 1:
        raise UserError(f"predictions file {path}: heading_deg, range_m and keys must be 1-D of one length")
    return pred


EXTRA_ROWS = ("error", "warn")


def align(pred: Predictions, index: PairIndex, *, source: str = "predictions",
          extra_rows: str = "error") -> tuple[np.ndarray, np.ndarray]:
    """Predictions reordered to `index` order: `(heading_deg (N,), range_m (N,))`.

    Raises UserError if the file was made for another split, a pair of the index has no prediction, a key appears
    twice, or a prediction is not finite; predictions for pairs outside the index are an error too, or, with
    `extra_rows="warn"`, a warning that counts them.
    """
    if extra_rows not in EXTRA_ROWS:
        raise ValueError(f"extra_rows={extra_rows!r} is not one of {EXTRA_ROWS}")
    if pred.split != index.split:
        raise UserError(f"{source}: made for split {pred.split!r}, not {index.split!r}; score or submit it against "
                        f"--split {pred.split}")
    keys = index.keys
    order = np.argsort(pred.keys, kind="stable")
    sorted_keys = pred.keys[order]
    if len(sorted_keys) > 1 and np.any(sorted_keys[1:] == sorted_keys[:-1]):
        dup = sorted_keys[1:][sorted_keys[1:] == sorted_keys[:-1]][0].decode()
        raise UserError(f"{source}: pair {dup!r} predicted more than once")
    pos = np.searchsorted(sorted_keys, keys)
    pos = np.minimum(pos, max(len(sorted_keys) - 1, 0))
    found = (sorted_keys[pos] == keys) if len(sorted_keys) else np.zeros(len(keys), bool)
    if not np.all(found):
        missing = keys[~found]
        raise UserError(f"{source}: no prediction for {len(missing)} of the {len(keys)} pairs of "
                        f"{index.split} (first: {missing[0].decode()!r}); were they made for split {pred.split!r}?")
    rows = order[pos]
    extra = len(pred.keys) - len(keys)
    if extra:
        known = np.zeros(len(pred.keys), bool)
        known[rows] = True
        message = (f"{source}: {extra} prediction(s) for pairs that are not in {index.split} (first: "
                   f"{pred.keys[~known][0].decode()!r})")
        if extra_rows == "error":
            raise UserError(message + "; remove them, or pass --extra-rows warn to ignore them")
        print(f"warning: {message}; ignored", file=sys.stderr)
    heading, range_m = pred.heading_deg[rows], pred.range_m[rows]
    bad = ~(np.isfinite(heading) & np.isfinite(range_m))
    if np.any(bad):
        raise UserError(f"{source}: {int(bad.sum())} of the {len(keys)} predictions are not finite (first: pair "
                        f"{keys[bad][0].decode()!r}: heading {heading[bad][0]}, range {range_m[bad][0]})")
    return heading, range_m
