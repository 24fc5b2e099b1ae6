"""One writer per output and outputs checked before the work (docs/reliability.md), through the CLI:
a second run on a locked output stops at once with one `Error:` line naming the output and the other
process; a lock left by a killed run (kill -9), or kept by a forked child of it, blocks nothing; a bad
output path or --pairs value is one error line before any work and leaves nothing behind."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sfmcli.lock import lock_path, output_lock

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}

HOLDER = """
import os, sys, time
from sfmcli.lock import output_lock
with output_lock(sys.argv[1], folder=sys.argv[2] == "folder"):
    if sys.argv[3] != "fork":
        print("locked", flush=True)
    elif os.fork() == 0:  # a forked child (a pool worker) that outlives its killed parent
        print("locked", flush=True)  # it runs Python code only after closing its copy of the lock
        time.sleep(60)
        os._exit(0)
    time.sleep(60)
"""


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", *args], capture_output=True, text=True, timeout=timeout,
                          env=ENV, cwd=REPO)


def _hold(output: Path, folder: bool, fork: bool = False) -> subprocess.Popen:
    """A process holding the lock of `output` (started in its own session, so killpg reaches its children)."""
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(output), "folder" if folder else "file",
                             "fork" if fork else "-"], stdout=subprocess.PIPE, text=True, env=ENV,
                            start_new_session=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def _one_error_line(res: subprocess.CompletedProcess, *named: str) -> str:
    assert res.returncode == 2, (res.returncode, res.stderr)
    lines = [line for line in res.stderr.strip().splitlines() if not line.startswith("DeprecationWarning")]
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "Traceback" not in res.stderr, res.stderr
    for text in named:
        assert text in lines[0], (text, lines[0])
    return lines[0]


# (command, its output, whether the output is a folder); inputs need not exist: the lock comes first
def _writers(tmp: Path) -> list[tuple[list[str], Path, bool]]:
    return [
        (["colmap", str(tmp / "imgs"), "-o", str(tmp / "rec")], tmp / "rec", True),
        (["match-pairs", "--pairs", str(tmp / "p.txt"), "--images", str(tmp), "-o", str(tmp / "m.h5")],
         tmp / "m.h5", False),
        (["dataset", "from-model", str(tmp / "model"), "--images", str(tmp), "-o", str(tmp / "d.h5")],
         tmp / "d.h5", False),
        (["synth", "dataset", "-o", str(tmp / "s.h5"), "--pairs", "2"], tmp / "s.h5", False),
        (["train", "--train", str(tmp / "t.h5"), "-o", str(tmp / "run")], tmp / "run", True),
    ]


@pytest.mark.parametrize("index", range(5), ids=["colmap", "match-pairs", "dataset from-model", "synth dataset",
                                                  "train"])
def test_a_second_writer_stops_before_writing(tmp_path, index):
    argv, output, folder = _writers(tmp_path)[index]
    holder = _hold(output, folder)
    try:
        before = sorted(tmp_path.rglob("*"))
        _one_error_line(_cli(*argv), str(output), f"pid {holder.pid}", "in use by another run")
        assert sorted(tmp_path.rglob("*")) == before  # nothing written
    finally:
        os.killpg(holder.pid, signal.SIGKILL)
        holder.wait()


@pytest.mark.parametrize("fork", [False, True], ids=["process", "process with a forked child"])
def test_a_killed_runs_lock_blocks_nothing(tmp_path, fork):
    out = tmp_path / "rec"
    holder = _hold(out, folder=True, fork=fork)
    os.kill(holder.pid, signal.SIGKILL)  # the parent only: a forked child lives on
    holder.wait()
    try:
        with output_lock(out):  # at once: the kernel dropped the flock, the child closed its copy
            assert lock_path(out, True).read_text().startswith(f"{os.getpid()} ")
    finally:
        with contextlib.suppress(ProcessLookupError):  # the forked child
            os.killpg(holder.pid, signal.SIGKILL)
    assert not lock_path(out, True).exists()


def test_a_folder_made_for_the_lock_goes_when_the_run_fails(tmp_path):
    res = _cli("colmap", str(tmp_path / "no-such-folder"), "-o", str(tmp_path / "rec"))
    _one_error_line(res, "not found")
    assert not (tmp_path / "rec").exists()


def test_two_real_runs_on_one_output(tmp_path):
    """A second `colmap` run started while a first one works on the same output (held stopped with SIGSTOP
    once it has the lock, so that the two overlap on any machine): the second is one error line naming the
    first, which then finishes."""
    scene = tmp_path / "scene"
    assert _cli("synth", "scene", "-o", str(scene), "--views", "3", "--size", "160x120").returncode == 0
    argv = [sys.executable, "-m", "sfmcli", "colmap", str(scene / "images"), "-o", str(tmp_path / "rec"),
            "--prune", "never", "--camera-mode", "single", "--workers", "1", "-q", "--no-reconstruct"]
    first = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
    lock = lock_path(tmp_path / "rec", True)
    deadline = time.monotonic() + 60
    while not (lock.exists() and lock.read_text()) and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    first.send_signal(signal.SIGSTOP)
    try:
        second = _cli(*argv[3:])
    finally:
        first.send_signal(signal.SIGCONT)
    first.communicate(timeout=120)
    assert first.returncode == 0
    _one_error_line(second, str(tmp_path / "rec"), f"pid {first.pid}: sfmcli colmap {scene / 'images'}")
    assert (tmp_path / "rec" / "database.db").is_file() and not lock.exists()


@pytest.fixture
def a_file(tmp_path) -> Path:
    path = tmp_path / "afile"
    path.write_text("keep")
    return path


@pytest.mark.parametrize("option", ["--json", "--draw"])
def test_match_checks_its_outputs_before_the_work(tmp_path, a_file, option):
    img = tmp_path / "x.png"  # never read: the check comes first
    for target, cause in ((a_file / "m.png", f"{a_file} is a file, not a folder"),
                          (Path("/proc/sfmcli/m.png"), "cannot write in /proc")):
        res = _cli("match", str(img), str(img), option, str(target))
        _one_error_line(res, option, cause)
        assert "status" not in res.stdout
    assert a_file.read_text() == "keep"


def test_colmap_checks_options_before_making_a_folder(tmp_path, a_file):
    res = _cli("colmap", str(tmp_path), "-o", str(tmp_path / "rec"), "--pairs", "sequentail:5")
    _one_error_line(res, "sequentail:5")
    assert res.stdout.strip() == "" and not (tmp_path / "rec").exists()
    _one_error_line(_cli("colmap", str(tmp_path), "-o", str(a_file / "rec")), "is a file, not a folder")


def test_threads_leave_the_busy_cores_alone():
    """With every core kept busy by another process, the default is one thread; --threads overrides."""
    import torch

    from sfmcli.threads import auto_threads, cores, set_threads

    assert 1 <= auto_threads() <= cores()
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cores())]
    try:
        time.sleep(0.3)
        assert auto_threads() == 1
        before = torch.get_num_threads()
        assert set_threads(None) == 1 == torch.get_num_threads()
        assert set_threads(cores() + 1) == cores() == torch.get_num_threads()  # never more than the cores
        torch.set_num_threads(before)
    finally:
        for p in spinners:
            p.kill()
            p.wait()


def test_threads_set_before_torch_loads():
    """set_threads before torch's import leaves the import to whoever needs torch, with the count it set."""
    code = ("import sys; from sfmcli.threads import set_threads; assert set_threads(1) == 1; "
            "assert 'torch' not in sys.modules; import torch; print(torch.get_num_threads())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
