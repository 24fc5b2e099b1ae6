"""Small I/O helpers shared by every stage: atomic writes, and output errors (no space, no permission, a
file in the way) turned into one-line user errors."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from sfmcli.errors import InputError

# errno values that mean "this output cannot be written here" (a user's problem, not a bug)
OUTPUT_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EACCES, errno.EPERM, errno.EROFS,
                           errno.ENOTDIR, errno.EISDIR, errno.EEXIST})


def output_error(path: str | os.PathLike, exc: OSError) -> InputError:
    """The InputError for failing to write `path` with `exc` (one line: path and reason)."""
    return InputError(f"cannot write {path}: {exc.strerror or exc}")


def check_writable(path: str | os.PathLike, option: str, folder: bool = False) -> None:
    """Check before the work that the output file (or `folder`) `path` can be written: not a folder (a file),
    and its nearest existing parent a folder in which a file can be created (every output, file or folder, makes
    its missing folders). InputError naming `option`, `path` and the real cause otherwise."""
    out = Path(path)
    if out.exists() and out.is_dir() != folder:
        raise InputError(f"{option} {out}: " + ("a file is in the way" if folder else "is a folder"))
    parent = out if folder else out.parent
    while not parent.exists() and not parent.is_symlink():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{option} {out}: {parent} is a file, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".sfmcli-check.", dir=parent)
    except OSError as exc:
        raise InputError(f"{option} {out}: cannot write in {parent}: {exc.strerror or exc}") from None
    os.close(fd)
    os.unlink(tmp)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` when the block succeeds.

    On an exception the temporary file is removed and `path` is left untouched; an OSError of OUTPUT_ERRNOS
    (full disk, no permission, a file where a folder should be) becomes an InputError naming `path`.
    `suffix` defaults to the suffix of `path`, so writers that pick a format by extension (cv2.imwrite,
    h5py) still work.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix if suffix is None else suffix,
                                   dir=path.parent)
    except OSError as exc:
        raise output_error(path, exc) from exc
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp_path, path)
    except OSError as exc:
        tmp_path.unlink(missing_ok=True)
        if exc.errno in OUTPUT_ERRNOS:
            raise output_error(path, exc) from exc
        raise
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def native_stderr_silenced(silence: bool = True) -> Iterator[None]:
    """Send what native code writes to file descriptor 2 (e.g. faiss's k-means warnings) to /dev/null in the block
    (Python's own sys.stderr is flushed first and works again after it)."""
    if not silence:
        yield
        return
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
