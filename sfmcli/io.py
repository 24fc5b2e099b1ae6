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
