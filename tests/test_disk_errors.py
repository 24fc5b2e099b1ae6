"""Disk and permission faults: a full disk (a small tmpfs where this machine lets us mount one, else an injected
write error), a read-only output folder and an output path under a file each end in one `Error:` line naming
the path, exit code 2, with the previous outputs intact and no temporary file left behind."""

from __future__ import annotations

import errno
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from sfmcli.errors import InputError
from sfmcli.io import atomic_write


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", *args], capture_output=True, text=True, timeout=120)


def _one_error_line(res: subprocess.CompletedProcess, named: Path) -> None:
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()  # native libraries may print a line of their own first (libpng)
    errors = [line for line in lines if line.startswith("Error: ")]
    assert errors == lines[-1:] and str(named) in errors[0], lines
    assert "Traceback" not in res.stderr


@pytest.fixture
def disk(tmp_path):
    """An 8 MiB tmpfs at tmp_path/disk (skipped where mounting is not allowed: the injected-error test below
    covers the same code)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=True)


def _fill(folder: Path) -> None:
    """Fill the file system of `folder` to the last byte."""
    try:
        with open(folder / "filler", "wb") as f:
            while True:
                f.write(b"\0" * 4096)
                f.flush()
    except OSError as exc:
        assert exc.errno == errno.ENOSPC


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> tuple[Path, Path]:
    from sfmcli.synth.render import render_scene, write_scene

    out = tmp_path_factory.mktemp("scene")
    write_scene(render_scene(2, num_views=2, image_size=(160, 120)), out)
    return out / "images" / "0000.png", out / "images" / "0001.png"


def test_full_disk_keeps_previous_outputs(disk, images, tmp_path):
    """match --json, match-pairs and synth scene on a full disk: one error, the files of the earlier run
    unchanged, nothing new on the disk."""
    a, b = images
    out_json = disk / "m.json"
    assert _cli("match", str(a), str(b), "--prune", "never", "--min-inliers", "5", "--json",
                str(out_json)).returncode == 0
    (disk / "pairs.txt").write_text(f"{a.name} {b.name}\n")
    mp_args = ["match-pairs", "--pairs", str(disk / "pairs.txt"), "--images", str(a.parent), "-o",
               str(disk / "m.h5"), "--prune", "never", "--max-keypoints", "500", "-q", "--cache-dir",
               str(tmp_path / "cache")]
    assert _cli(*mp_args).returncode == 0
    before = {p.name: p.read_bytes() for p in disk.iterdir()}
    _fill(disk)
    res = _cli("match", str(a), str(b), "--prune", "never", "--min-inliers", "5", "--ratio", "0.7", "--json",
               str(out_json))
    _one_error_line(res, out_json)
    assert "No space left" in res.stderr
    _one_error_line(_cli(*mp_args), disk)  # a rerun rewrites both files
    _one_error_line(_cli("synth", "scene", "-o", str(disk / "scene"), "--views", "2", "--size", "64x48"),
                    disk / "scene")
    after = {p.name: p.read_bytes() for p in disk.iterdir() if p.is_file() and p.name != "filler"}
    leftovers = set(after) - set(before)
    assert not [p for p in (disk / "scene").rglob("*") if p.is_file()]  # at most its empty folders
    assert not leftovers and all(after[k] == v for k, v in before.items() if k in after)
    with h5py.File(disk / "m.h5", "r") as f:  # the earlier matches are still there
        assert len(f) == 1


def test_read_only_folder_and_output_under_a_file(disk, images):
    a, b = images
    (disk / "keep.json").write_text("{}")
    subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
    _one_error_line(_cli("match", str(a), str(b), "--prune", "never", "--json", str(disk / "keep.json")),
                    disk / "keep.json")
    assert (disk / "keep.json").read_text() == "{}"
    subprocess.run(["mount", "-o", "remount,rw", str(disk)], check=True)
    under = disk / "keep.json" / "x.json"
    _one_error_line(_cli("match", str(a), str(b), "--prune", "never", "--min-inliers", "5", "--json", str(under)),
                    under)
    assert (disk / "keep.json").read_text() == "{}"


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES, errno.EROFS])
def test_injected_write_errors_leave_the_target_and_no_temporary_file(tmp_path, code):
    """The same guarantee without a mount: a writer failing half-way gives an InputError naming the target,
    the old file unchanged and no temporary file."""
    target = tmp_path / "out.h5"
    with h5py.File(target, "w") as f:
        f["x"] = np.arange(3)
    old = target.read_bytes()
    with pytest.raises(InputError, match=str(target)), atomic_write(target) as tmp:
        tmp.write_bytes(b"half")
        raise OSError(code, "injected", str(tmp))
    assert target.read_bytes() == old and sorted(p.name for p in tmp_path.iterdir()) == ["out.h5"]
    with pytest.raises(InputError, match="cannot write"):
        with atomic_write(target / "below-a-file.json") as tmp:
            tmp.write_text("{}")


def test_cli_image_output_under_a_file(images, tmp_path):
    a, b = images
    (tmp_path / "f").write_text("x")
    _one_error_line(_cli("match", str(a), str(b), "--prune", "never", "--draw", str(tmp_path / "f" / "d.png")),
                    tmp_path / "f" / "d.png")
    assert cv2.imread(str(tmp_path / "f")) is None and (tmp_path / "f").read_text() == "x"
