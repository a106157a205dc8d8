"""Benchmark submissions: `result.txt` in the sorted test-pair order, zipped, and their validation.

The zip's root holds only `result.txt`: one line per test pair, `heading range` separated by one space
(the protocol accepts one comma instead, so a file may use commas, but one separator throughout), in the
order of the test JSON files sorted by (group, file id) as integers,
which is `PairIndex` order. The official test split has 2,773,116 pairs.
"""

from __future__ import annotations

import math
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import atomic_path
from dreamnav_jax.pairuav import geometry

OFFICIAL_TEST_PAIRS = 2_773_116
RESULT_NAME = "result.txt"
MAX_LINE_BYTES = 64  # a line of two numbers, generously: "-179.123456789 -131.123456789\n" is 30
_SEPARATORS = {" ": "a space", ",": "a comma"}


class SubmissionError(UserError):
    """A submission file that the benchmark would reject."""


def format_result(heading_deg, range_m) -> str:
    """The text of result.txt for predictions (N,), one `heading range` line each."""
    heading_deg, range_m = np.asarray(heading_deg, np.float64), np.asarray(range_m, np.float64)
    if heading_deg.shape != range_m.shape or heading_deg.ndim != 1:
        raise ValueError(f"heading_deg and range_m must be (N,) of one length; got {heading_deg.shape}, {range_m.shape}")
    if not (np.all(np.isfinite(heading_deg)) and np.all(np.isfinite(range_m))):
        bad = int(np.flatnonzero(~(np.isfinite(heading_deg) & np.isfinite(range_m)))[0])
        raise SubmissionError(f"prediction {bad} (line {bad + 1}) is not finite: {heading_deg[bad]} {range_m[bad]}")
    # str.format over Python floats: 5.5x numpy's np.char for the test split's 2.8 M lines (3 s against 16 s)
    return "\n".join(map("{:.4f} {:.4f}".format, heading_deg.tolist(), range_m.tolist())) + "\n"


def write_submission(path: str | os.PathLike, heading_deg, range_m) -> Path:
    """Writes the submission zip (only result.txt at its root) atomically; returns its path."""
    text = format_result(heading_deg, range_m)
    path = Path(path)
    if path.is_dir():
        raise SubmissionError(f"{path} is a folder; name the .zip file to write (e.g. {path / 'submission.zip'})")
    blocker = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        raise SubmissionError(f"cannot write {path}: {blocker} is a file, not a folder")
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as z:
            z.writestr(RESULT_NAME, text)
    return path


def read_submission(path: str | os.PathLike, expected_lines: int | None = OFFICIAL_TEST_PAIRS):
    """Reads and validates a submission zip.

    Returns: `(heading_deg (N,), range_m (N,), warnings)`. Raises SubmissionError naming the file and
    what is wrong: not a zip, anything but result.txt at its root, a wrong line count, a line that does
    not parse as two numbers, a value that is not finite, a separator other than one space or one comma
    (`1 2`, `1,2`; not `1, 2` or `1  2`) or one that changes from line to line (the first line sets it).
    """
    path = Path(path)
    if not path.is_file():
        raise SubmissionError(f"submission {path} does not exist")
    try:
        with zipfile.ZipFile(path) as z:
            names = [n for n in z.namelist() if not n.endswith("/")]
            if names != [RESULT_NAME]:
                raise SubmissionError(f"{path}: the zip's root must hold only {RESULT_NAME}; it holds {names[:5]}")
            # what the split can need (a line is two numbers of at most MAX_LINE_BYTES together), read no further:
            # a small zip can unpack to gigabytes, and its header's size can lie
            cap = MAX_LINE_BYTES * (expected_lines or OFFICIAL_TEST_PAIRS) + 1024
            with z.open(RESULT_NAME) as member:
                raw = member.read(cap + 1)
            if len(raw) > cap:
                raise SubmissionError(f"{path}: {RESULT_NAME} unpacks to more than {cap:,} bytes, more than "
                                      f"{expected_lines or OFFICIAL_TEST_PAIRS:,} lines can need; refused unread")
    except zipfile.BadZipFile as e:
        raise SubmissionError(f"{path} is not a zip file ({e})") from None
    except (RuntimeError, NotImplementedError, EOFError, OSError, zlib.error) as e:
        # an encrypted member (RuntimeError), a compression method zipfile lacks (NotImplementedError), a cut stream
        raise SubmissionError(f"{path}: {RESULT_NAME} cannot be unpacked ({e}); zip it again without a password, "
                              "stored or deflated") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SubmissionError(f"{path}: {RESULT_NAME} is not UTF-8 text") from None
    lines = text.splitlines()
    if expected_lines is not None and len(lines) != expected_lines:
        raise SubmissionError(f"{path}: {RESULT_NAME} has {len(lines)} lines, expected {expected_lines} (one per test pair)")
    values = np.empty((len(lines), 2), np.float64)
    separator = next((c for c in (lines[0].strip() if lines else "") if c in _SEPARATORS), " ")
    other = ("," if separator == " " else " ")
    bad = []
    for i, line in enumerate(lines):
        stripped = line.strip()
        parts = stripped.split(separator)
        try:
            if len(parts) != 2 or other in stripped:
                raise ValueError
            h, r = float(parts[0]), float(parts[1])
            if not (math.isfinite(h) and math.isfinite(r)):
                raise ValueError
            values[i] = h, r
        except ValueError:
            bad.append(f"line {i + 1}: {line[:60]!r}")
            if len(bad) >= 5:
                break
    if bad:
        raise SubmissionError(f"{path}: {RESULT_NAME} lines that are not two finite numbers 'heading range' with "
                              f"{_SEPARATORS[separator]} between them, as line 1 has (one space, or one comma on "
                              "every line):\n  " + "\n  ".join(bad))
    warnings = []
    if separator == ",":
        warnings.append("heading and range are separated by a comma: the protocol accepts it, but the usual "
                        "format (and what dreamnav submit writes) is a space")
    out_h = int(np.sum(np.abs(values[:, 0]) > geometry.MAX_ABS_HEADING_DEG))
    out_r = int(np.sum(np.abs(values[:, 1]) > geometry.MAX_ABS_RANGE_M))
    if out_h:
        warnings.append(f"{out_h} heading(s) outside [-180, 180] deg (scored after wrapping)")
    if out_r:
        warnings.append(f"{out_r} range(s) outside [-132, 132] m, where no label lies")
    return values[:, 0], values[:, 1], warnings
