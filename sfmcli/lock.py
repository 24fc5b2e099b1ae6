"""One writer per output: `output_lock(path)` holds an exclusive lock on an output folder or file for the
length of a run, so that a second run on the same output stops with one error line naming the other process.

The lock is the OS's own `fcntl.flock` on a small file (`<folder>/.sfmcli.lock` for a folder,
`.<name>.lock` beside a file) that holds the owner's pid and command line. The kernel drops a flock when its
process dies, kill -9 included, so a killed run never blocks the next one; forked children (multiprocessing
pools) close their copy at once, so an orphaned worker does not keep it either. The lock file is removed on
release (safely: a run that locked a file which was removed meanwhile locks again).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from sfmcli.errors import InputError
from sfmcli.io import output_error

LOCK_NAME = ".sfmcli.lock"
_HELD: set[int] = set()  # descriptors of the locks this process holds (closed in forked children)


class OutputBusy(InputError):
    """Another process holds the lock on an output."""


def _close_in_child() -> None:
    for fd in _HELD:
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


os.register_at_fork(after_in_child=_close_in_child)


def lock_path(output: str | os.PathLike, folder: bool) -> Path:
    """The lock file of an output folder (inside it) or file (a hidden file beside it)."""
    out = Path(output)
    return out / LOCK_NAME if folder else out.with_name(f".{out.name}.lock")


def _owner(path: Path) -> str:
    """'pid N (command line)' from a held lock file; the owner writes it just after locking, so wait briefly."""
    for _ in range(20):
        with contextlib.suppress(OSError):
            text = path.read_text().strip()
            if text:
                pid, _, cmd = text.partition(" ")
                return f"pid {pid}" + (f": {cmd}" if cmd else "")
        time.sleep(0.05)
    return "pid unknown"


def _acquire(path: Path, output: Path) -> int:
    """Lock `path` (created if needed); its descriptor. OutputBusy when another process holds it."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise output_error(output, exc) from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputBusy(f"{output} is in use by another run ({_owner(path)}); wait for it to end or "
                             "choose another output") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:  # else the file was removed by the owner that released it: lock the new one
            return fd
        os.close(fd)


@contextlib.contextmanager
def output_lock(output: str | os.PathLike, folder: bool = True) -> Iterator[Path]:
    """Hold the lock of the output folder (created if missing; removed again at the end if this run created
    it and left it empty) or file `output` for the block. Raises OutputBusy (an InputError: one error line)
    naming the output and the other process, before anything else is written."""
    out = Path(output)
    if folder and out.exists() and not out.is_dir():
        raise InputError(f"output exists and is not a folder: {out}")
    parent = out if folder else out.parent
    created = folder and not out.exists()
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(out, exc) from exc
    path = lock_path(out, folder)
    fd = _acquire(path, out)
    _HELD.add(fd)
    try:
        prog = Path(sys.argv[0]).name
        cmd = " ".join(["sfmcli" if prog in ("__main__.py", "sfmcli") else prog, *sys.argv[1:]])
        with contextlib.suppress(OSError):  # only for the other run's message (a full disk leaves it empty)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {cmd[:200]}\n".encode())
        yield path
    finally:
        with contextlib.suppress(OSError):
            path.unlink()
        _HELD.discard(fd)
        os.close(fd)
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()  # only when empty
