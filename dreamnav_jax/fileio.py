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
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; the result should look like any new folder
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


def check_plain_name(value: str, what: str) -> str:
    """`value` if it names one file or folder inside another (a split, a run's name); a UserError if it could
    reach outside it (`..`, a separator) or names nothing."""
    text = str(value)
    if not text or text in (".", "..") or "/" in text or "\\" in text or "\0" in text or text != text.strip():
        raise UserError(f"{what} {text!r} is not a plain name: it must name one folder inside its parent "
                        "(no '/', no '..', not empty)")
    return text


def writable_folder(path: str | os.PathLike, what: str) -> Path:
    """Creates `path` (and its parents) and checks that a file can be written there, before any work starts."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UserError(f"{what} {path} is not writable ({e.strerror or e}); choose another folder") from None
    return path


def output_file(path: str | os.PathLike, what: str, *, inputs: Iterable = ()) -> Path:
    """`path` checked as a file a command is about to write, before any work starts: not an existing folder, not one
    of the command's `inputs` (the files it reads: an output never replaces them), and in a folder a file can be
    written to (created if missing)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path} is a folder; name the file to write")
    for source in inputs:
        source = Path(source)
        same = path.exists() and source.exists() and os.path.samefile(path, source)
        if same or path.resolve() == source.resolve():
            raise UserError(f"{what} {path} is {source}, a file this command reads; name another file to write")
    writable_folder(path.parent, f"the folder of {what}")
    return path


def open_no_follow(path: str | os.PathLike, flags: int, what: str) -> int:
    """`os.open(path, flags | O_NOFOLLOW | O_CREAT)`: a descriptor of a file the tools create or reuse, never of what a
    symbolic link at `path` points to (a copied run folder or data set can carry a link to a user's file, which a
    lock would empty). A link, or another OS error, is a UserError naming the path."""
    path = Path(path)
    if path.is_symlink():
        raise UserError(f"{what} {path} is a symbolic link; the tools never write through a link they did not make: "
                        "remove it and run again")
    try:
        return os.open(path, flags | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o666 & ~_umask())
    except OSError as e:
        raise UserError(f"cannot open {what} {path} ({e.strerror or e})") from None


_HELD_LOCKS: dict[Path, int] = {}  # folder -> the open lock file's descriptor, for as long as this process lives
LOCK_NAME = ".dreamnav.lock"


def lock_folder(path: str | os.PathLike, what: str) -> None:
    """Holds `path/.dreamnav.lock` (an exclusive `flock`) until this process ends, so that a second process
    writing into the same folder is refused with the holder's PID. The kernel drops the lock when its holder
    dies, so a killed run's lock file never blocks the next one; the same process may lock a folder again."""
    import fcntl

    path = Path(path).resolve()
    if path in _HELD_LOCKS:
        return
    lock = path / LOCK_NAME
    fd = open_no_follow(lock, os.O_RDWR, f"the lock file of {what}")
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise UserError(f"{what} {path} is in use by process {holder} (its lock {lock}); wait for it to end, or "
                        "use another folder") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD_LOCKS[path] = fd


def remove_orphaned_partials(folder: str | os.PathLike) -> list[Path]:
    """Deletes the `atomic_path` temporaries (`.<name>.partial-*`) a killed process left directly in `folder`; call it
    only while holding the folder's lock (`lock_folder`), so that no live writer's temporary is taken. Returns them."""
    folder = Path(folder)
    orphans = sorted(p for p in folder.glob(".*.partial-*")) if folder.is_dir() else []
    for orphan in orphans:
        if orphan.is_dir() and not orphan.is_symlink():
            shutil.rmtree(orphan, ignore_errors=True)
        else:
            orphan.unlink(missing_ok=True)
    return orphans


def user_cache_dir() -> Path:
    """`$XDG_CACHE_HOME/dreamnav`, `~/.cache/dreamnav` where it is unset. The XDG spec: a value that is empty or not
    an absolute path is ignored."""
    cache_home = os.environ.get("XDG_CACHE_HOME", "")
    return (Path(cache_home) if os.path.isabs(cache_home) else Path.home() / ".cache") / "dreamnav"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def parse_json(data: bytes | str, *, where: str, what: str):
    """The JSON value of text a user may have written, edited or damaged, or one UserError naming `where` (a file) and
    `what` it should be: not UTF-8 (a file saved in Latin-1), not JSON (with its line and column), or nested deeper
    than the parser goes."""
    import json

    try:
        text = data.decode("utf-8-sig") if isinstance(data, bytes) else data
    except UnicodeDecodeError as e:
        raise UserError(f"{where}: {what} is not UTF-8 text (byte {e.start} is {data[e.start:e.start + 1]!r}); save it "
                        "as UTF-8") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise UserError(f"{where}: {what} is not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise UserError(f"{where}: {what} nests its JSON deeper than a reader follows; it is not such a file") from None


def read_json(path: str | os.PathLike, *, what: str):
    """`parse_json` of a file's bytes (an OSError as a UserError naming the file)."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise UserError(f"{path}: {what} cannot be read ({e.strerror or e})") from None
    return parse_json(data, where=str(path), what=what)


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
        if zipfile.is_zipfile(path):
            _check_npy_headers(path, what, error)
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):  # a .npy array
            raise ValueError("an .npy array, not an .npz archive")
        with loaded as z:
            names = list(z.files)
            twice = sorted({name for name in names if names.count(name) > 1})
            if twice:  # a zip may hold a member twice; which one np.load returns is an accident
                raise error(f"{what} {path} holds the array {twice[0]!r} more than once; write each array once")
            arrays = {name: z[name] for name in names}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, RuntimeError, NotImplementedError) as e:
        # RuntimeError: an encrypted member; NotImplementedError: a compression method zipfile lacks
        raise error(f"{what} {path} is not a readable .npz ({type(e).__name__}: {e})") from None
    missing = sorted(set(required) - set(arrays))
    if missing:
        raise error(f"{what} {path} lacks array(s) {missing}")
    return arrays


def _check_npy_headers(path: Path, what: str, error: type[Exception]) -> None:
    """Refuses an .npz member whose .npy header claims more data than the member holds (a header can claim 10¹³
    values, which np.load would try to allocate before it finds the data missing)."""
    import math

    import numpy as np

    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            if not info.filename.endswith(".npy"):
                continue
            with z.open(info) as member:
                version = np.lib.format.read_magic(member)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(member)
                claimed = math.prod(shape) * dtype.itemsize
                if claimed > info.file_size:
                    raise error(f"{what} {path}: array {info.filename[:-4]!r} claims shape {shape} ({claimed:,} bytes) "
                                f"but its member holds {info.file_size:,} bytes; the file is damaged")


def map_threads(fn: Callable, items: Sequence, *, desc: str, progress: bool = True, unit: str = "img") -> Iterator:
    """`fn(item)` for every item, in order, on a thread per core, with a progress bar.

    For I/O and OpenCV work, which release the GIL.
    """
    from concurrent.futures import ThreadPoolExecutor

    from tqdm.auto import tqdm

    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 1)) as pool:
        yield from tqdm(pool.map(fn, items), total=len(items), desc=desc, unit=unit, disable=not progress, leave=False)


def cached_rows(path: str | os.PathLike, shape: tuple, dtype, fill: Callable, *, key: str, desc: str,
                progress: bool = True, rebuild: bool = False, chunk_rows: int = 512, unit: str = "img"):
    """A cache of one array (a `.npy` file at `path`, returned memory-mapped read-only) built in chunks of rows, and
    resumable: what the real data's sizes need (90 k images: 18 GB of 256 px pixels, ~6 GB of SIFT features).

    `fill(rows (n,) int) -> array (n, *shape[1:])` computes rows (use threads inside it for OpenCV work).
    `key` names what the cache is of (e.g. the image list with each file's size and time); it is stored beside
    the array (`<name>.sha1`), and a cache of another key, another shape or dtype, or one that cannot be read is
    built again, said so. A killed build leaves `<name>.building` (the memory-mapped array) and
    `<name>.building-rows.npy` (the rows done, saved after each chunk is flushed); the next call with the same
    key continues from there. One process builds at a time: others wait on `<name>.lock` and then read its result.
    """
    import fcntl

    import jax
    import numpy as np
    from tqdm.auto import tqdm

    path = Path(path)
    dtype = np.dtype(dtype)
    key_path = path.with_suffix(".sha1")
    rebuild = rebuild and jax.process_index() == 0  # one rebuild for a multi-host run: the others wait and read it

    def current():
        if rebuild or not (path.exists() and key_path.exists() and key_path.read_text() == key):
            return None, None
        try:
            cached = np.load(path, mmap_mode="r")
        except (OSError, ValueError, EOFError) as e:
            return None, f"cannot be read: {e}"
        if cached.shape != tuple(shape) or cached.dtype != dtype:
            return None, f"holds {cached.dtype} {cached.shape}"
        return cached, None

    cached, problem = current()
    if cached is not None:
        return cached
    path.parent.mkdir(parents=True, exist_ok=True)
    with os.fdopen(open_no_follow(path.with_suffix(".lock"), os.O_RDWR, "the cache's lock file"), "r+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or when a killed holder dies
        cached, problem = current()
        if cached is not None:  # another process built it while this one waited
            return cached
        if problem:
            print(f"the cache {path} {problem}; building it again")
        building = path.with_name(path.name + ".building")
        rows_path = path.with_name(path.name + ".building-rows.npy")
        building_key = path.with_name(path.name + ".building-key")
        done = None
        if not rebuild and building.exists() and rows_path.exists() and building_key.exists() and \
                building_key.read_text() == key:
            try:
                array = np.load(building, mmap_mode="r+")
                done = np.load(rows_path)
                if array.shape != tuple(shape) or array.dtype != dtype or done.shape != (shape[0],):
                    done = None
            except (OSError, ValueError, EOFError):
                done = None
        if done is None:
            for stale in (building, rows_path, building_key):
                stale.unlink(missing_ok=True)
            building_key.write_text(key)
            array = np.lib.format.open_memmap(building, mode="w+", dtype=dtype, shape=tuple(shape))
            done = np.zeros(shape[0], bool)
        elif done.any():
            print(f"resuming the cache {path}: {int(done.sum()):,} of {shape[0]:,} rows were built")
        todo = np.flatnonzero(~done)
        with tqdm(total=shape[0], initial=int(done.sum()), desc=desc, unit=unit, disable=not progress,
                  leave=False) as bar:
            for start in range(0, len(todo), chunk_rows):
                rows = todo[start:start + chunk_rows]
                array[rows] = fill(rows)
                array.flush()
                done[rows] = True
                with atomic_path(rows_path) as tmp, open(tmp, "wb") as f:
                    np.save(f, done)  # after the flush: a row marked done is on disk
                bar.update(len(rows))
        del array
        key_path.unlink(missing_ok=True)  # no moment where new rows sit under the old key
        os.replace(building, path)
        write_text_atomic(key_path, key)  # a kill before this leaves no key: rebuilt, never served wrong
        rows_path.unlink(missing_ok=True)
        building_key.unlink(missing_ok=True)
    return np.load(path, mmap_mode="r")
