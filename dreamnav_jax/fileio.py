"""Files: writes that a crash or an error never leaves half-done, reads whose errors name the file,
and the thread pool that decodes images."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

from dreamnav_jax.errors import UserError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, is_dir: bool = False) -> Iterator[Path]:
    """Yields a temporary path beside `path`; renames it onto `path` only if the block succeeds.

    The temporary lives in the same folder, so the final rename is atomic on POSIX file systems.
    With `is_dir=True` the temporary is an (empty) folder, and an existing folder at `path` is replaced.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}.partial-"
    if is_dir:
        tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=path.parent))
    else:
        fd, name = tempfile.mkstemp(prefix=prefix, dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the result should look like any new file
    try:
        yield tmp
        if is_dir and path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def save_npz_atomic(path: str | os.PathLike, **arrays) -> None:
    """`np.savez` to exactly `path` (no `.npz` appended), atomically."""
    import numpy as np

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def load_npz(path: str | os.PathLike, *, what: str, required: Iterable[str] = (),
             error: type[Exception] = UserError) -> dict:
    """The arrays of an `.npz` as a dict, read whole; every failure is an `error` naming the file.

    `what` names the file for the message ("predictions file", "pretrained weights"); `required` lists
    arrays it must hold.
    """
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path} does not exist")
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):  # a .npy array
            raise ValueError("an .npy array, not an .npz archive")
        with loaded as z:
            arrays = {name: z[name] for name in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise error(f"{what} {path} is not a readable .npz ({type(e).__name__}: {e})") from None
    missing = sorted(set(required) - set(arrays))
    if missing:
        raise error(f"{what} {path} lacks array(s) {missing}")
    return arrays


def map_threads(fn: Callable, items: Sequence, *, desc: str, progress: bool = True, unit: str = "img") -> Iterator:
    """`fn(item)` for every item, in order, on a thread per core, with a progress bar.

    For I/O and OpenCV work, which release the GIL.
    """
    from concurrent.futures import ThreadPoolExecutor

    from tqdm.auto import tqdm

    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 1)) as pool:
        yield from tqdm(pool.map(fn, items), total=len(items), desc=desc, unit=unit, disable=not progress, leave=False)
