"""Fixed-size batches over a variable number of rows: the last one padded by repeating its last row, so that one
compiled shape serves every batch (XLA compiles once per shape)."""

from __future__ import annotations

from typing import Iterator

import numpy as np


def padded_chunks(n: int, size: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(chunk, padded) per batch of rows 0..n−1: `chunk` (≤ size,) the rows it holds, `padded` (size,) them and
    then its last row repeated. A caller keeps the first `len(chunk)` results of each batch."""
    for start in range(0, n, size):
        chunk = np.arange(start, min(start + size, n))
        yield chunk, np.concatenate([chunk, np.full(size - len(chunk), chunk[-1])])
