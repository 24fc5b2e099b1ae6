"""Kill -9 soak of the resumable commands, shared by tests/test_soak.py (a short run in CI) and
benchmarks/reproduce/soak.py (the long one).

Each command is one `Resumable` entry in COMMANDS: how to make its small input, its command line (asked again
before every start, so it may depend on what the output already holds) and what its output holds, read with
the project's own readers. `soak` runs the command once uninterrupted, then again and again in a fresh output
folder, SIGKILLs each run at a seeded random moment, checks after every kill that every file it left is
accepted by its reader, and checks that the run that finally completes holds exactly what the uninterrupted
one does. A run that completes before its kill moment is compared too, and the soak goes on in a new folder.
Kill moments are drawn between the moment the uninterrupted run first wrote to its output and the end of the
work that is probably left (its duration, less what the runs killed before had time to do).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SFMCLI = [sys.executable, "-m", "sfmcli"]


@dataclass(frozen=True)
class Resumable:
    """A resumable command: `prepare(inputs)` writes its input into the folder `inputs` (once per soak),
    `command(inputs, out)` is the argv of one start writing into the folder `out`, and `contents(out)` reads
    everything the output holds into plain values (numpy arrays, dicts, lists), raising when a reader rejects
    a file; it must accept an output at any stage (files missing)."""

    name: str
    prepare: Callable[[Path], None]
    command: Callable[[Path, Path], list[str]]
    contents: Callable[[Path], dict]


@dataclass
class SoakResult:
    """What one soak did: kills delivered, starts, runs that completed (each compared with the reference) and
    the wall time."""

    name: str
    kills: int
    starts: int
    completed: int
    seconds: float


# --- readers -------------------------------------------------------------------------------------------

def plain(value):
    """Tensors to numpy arrays, recursively through dicts, lists and tuples (for comparing checkpoints)."""
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def h5_contents(path: Path) -> dict | None:
    """{object path: array or attributes} of a whole HDF5 file (None when absent); raises if unreadable."""
    import h5py

    if not path.exists():
        return None
    out: dict = {}
    with h5py.File(path, "r") as f:
        out["/"] = dict(f.attrs)

        def visit(name, obj):
            out[name] = (obj[()] if isinstance(obj, h5py.Dataset) else None, dict(obj.attrs))

        f.visititems(visit)
    return out


def oanet_contents(path: Path) -> dict | None:
    """An OANet-layout file read with its reader (every pair), plus everything h5py sees; None when absent."""
    from sfmcli.datasets.oanet_h5 import OANetH5

    if not path.exists():
        return None
    with OANetH5(path) as ds:
        pairs = [ds[i] for i in range(len(ds))]
    return {"pairs": pairs, "h5": h5_contents(path)}


def journal_contents(folder: Path) -> dict | None:
    """The pairs of a PairJournal folder (None when absent); its reader raises for a damaged chunk."""
    from sfmcli.batch import PairJournal

    if not folder.exists():
        return None
    return {k: vars(v) for k, v in PairJournal(folder, {}).load().items()}


def assert_same(a, b, where: str = "") -> None:
    """Deep equality of plain values (arrays exactly, NaN equal to NaN)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and a.dtype == b.dtype, f"{where}: {a.shape} {a.dtype} vs {b.shape} {b.dtype}"
        assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"), f"{where}: arrays differ"
    elif isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), f"{where}: keys {sorted(map(str, a))} vs {sorted(map(str, b))}"
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        assert len(a) == len(b), f"{where}: length {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b or (a != a and b != b), f"{where}: {a!r} vs {b!r}"


# --- the commands --------------------------------------------------------------------------------------

def _scene(inputs: Path) -> None:
    """A rendered scene (5 views, 320x240) in inputs/scene and an hloc pairs file of its 10 pairs."""
    from sfmcli.synth.render import render_scene, write_scene

    if not (inputs / "scene").exists():
        write_scene(render_scene(0, num_views=5, image_size=(320, 240), max_rotation_deg=20), inputs / "scene")
        names = sorted(p.name for p in (inputs / "scene" / "images").iterdir())
        (inputs / "pairs.txt").write_text("".join(f"{a} {b}\n" for i, a in enumerate(names) for b in names[i + 1:]))


def _model(inputs: Path) -> None:
    """The scene and a COLMAP model of it in inputs/model/sparse/0."""
    from sfmcli.colmap import ColmapOptions, run_colmap
    from sfmcli.pipeline import MatchConfig

    _scene(inputs)
    if not (inputs / "model").exists():
        run_colmap([inputs / "scene" / "images"], inputs / "model", MatchConfig(prune=False, max_keypoints=1000),
                   ColmapOptions(camera_mode="single"))


def _train_data(inputs: Path) -> None:
    from tests.synthetic import write_synthetic_h5

    if not (inputs / "train.h5").exists():
        write_synthetic_h5(inputs / "train.h5", 8, n=64)
        write_synthetic_h5(inputs / "val.h5", 3, n=64, seed=1)


def _colmap_contents(out: Path) -> dict:
    from sfmcli.colmap import database_contents

    db = out / "database.db"
    return {"database": database_contents(db) if db.exists() else None,
            "journal": journal_contents(out / ".sfmcli" / "journal")}


def _match_pairs_contents(out: Path) -> dict:
    return {"matches": h5_contents(out / "m.h5"), "features": h5_contents(out / "m-features.h5"),
            "journal": journal_contents(out / "m.h5.partial")}


# the training run of the soak: a tiny network, a checkpoint after every step, validation every 3 steps
TRAIN_CONFIG = {"variant": "full", "steps": 12, "batch_size": 2, "num_corr": 48, "warmup": 2, "decay_every": 4,
                "geo_start": 3, "val_every": 3, "val_pairs": 2, "workers": 0, "checkpoint_minutes": 0.0,
                "model_overrides": {"dim": 16, "num_clusters": 8, "knn": 4, "fourier_dim": 8, "gate_freqs": 9}}
TRAIN_SCRIPT = """
import json, sys, torch
from sfmcli.training.train import TrainConfig, train
torch.set_num_threads(1)
cfg = TrainConfig(**json.loads(sys.argv[1]))
train(cfg, resume=(__import__("pathlib").Path(cfg.out) / "last.pt").exists(), progress=False)
"""


def _train_command(inputs: Path, out: Path) -> list[str]:
    """The library's `train` in a subprocess (the CLI builds only full-size networks), resuming when last.pt
    exists, as `sfmcli train --resume` does."""
    cfg = {**TRAIN_CONFIG, "train": str(inputs / "train.h5"), "val": str(inputs / "val.h5"), "out": str(out)}
    return [sys.executable, "-c", TRAIN_SCRIPT, json.dumps(cfg)]


def _checkpoint(path: Path) -> dict | None:
    from sfmcli.pruner import read_checkpoint

    if not path.exists():
        return None
    ckpt = plain(read_checkpoint(path))
    for key in ("train_config",):  # holds the output folder, which differs between runs
        ckpt.pop(key, None)
    return ckpt


def _train_contents(out: Path) -> dict:
    history = out / "history.jsonl"
    return {"last": _checkpoint(out / "last.pt"), "best": _checkpoint(out / "best.pt"),
            "history": [json.loads(line) for line in history.read_text().splitlines()] if history.exists() else None}


COMMANDS: dict[str, Resumable] = {entry.name: entry for entry in (
    Resumable("colmap", _scene,
              lambda i, o: [*SFMCLI, "colmap", str(i / "scene" / "images"), "-o", str(o), "--resume",
                            "--prune", "never", "--max-keypoints", "1000", "--camera-mode", "single",
                            "--no-reconstruct", "--workers", "1", "-q"],
              _colmap_contents),
    Resumable("match-pairs", _scene,
              lambda i, o: [*SFMCLI, "match-pairs", "--pairs", str(i / "pairs.txt"), "--images",
                            str(i / "scene" / "images"), "-o", str(o / "m.h5"), "--prune", "never", "--max-keypoints",
                            "800", "--workers", "1", "--cache-dir", str(o / "cache"), "-q"],
              _match_pairs_contents),
    Resumable("synth dataset", lambda i: None,
              lambda i, o: [*SFMCLI, "synth", "dataset", "-o", str(o / "d.h5"), "--pairs", "6", "--workers", "1",
                            "--widths", "128-192", "--max-keypoints", "300", "--min-matches", "5"],
              lambda o: {"file": oanet_contents(o / "d.h5")}),
    Resumable("dataset from-model", _model,
              lambda i, o: [*SFMCLI, "dataset", "from-model", str(i / "model" / "sparse"), "--images",
                            str(i / "scene" / "images"), "--output", str(o / "d.h5"), "--workers", "1",
                            "--max-keypoints", "400", "--min-covisible", "10", "--min-matches", "5"],
              lambda o: {"file": oanet_contents(o / "d.h5")}),
    Resumable("train", _train_data, _train_command, _train_contents),
)}


# --- the soak ------------------------------------------------------------------------------------------

def _start(argv: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def _finish(proc: subprocess.Popen, argv: list[str]) -> None:
    """Wait for a run that completed on its own; AssertionError with its stderr unless it succeeded."""
    _, err = proc.communicate()
    assert proc.returncode == 0, f"{' '.join(argv)} failed ({proc.returncode}):\n{err}"


def _first_write(proc: subprocess.Popen, out: Path) -> tuple[float, float]:
    """Run `proc` to its end, polling `out`; (seconds until something appeared in it, total seconds)."""
    start, first = time.monotonic(), None
    while proc.poll() is None:
        if first is None and out.exists() and any(out.iterdir()):
            first = time.monotonic() - start
        time.sleep(0.02)
    total = time.monotonic() - start
    return (total if first is None else first), total


def soak(entry: Resumable, work: Path, kills: int, seed: int = 0, log: Callable[[str], None] | None = None) -> \
        SoakResult:
    """Soak `entry` in the folder `work` until `kills` runs were SIGKILLed (see the module docstring)."""
    t0 = time.monotonic()
    inputs = work / "inputs"
    inputs.mkdir(parents=True, exist_ok=True)
    entry.prepare(inputs)
    ref_out = work / "reference"
    argv = entry.command(inputs, ref_out)
    proc = _start(argv)
    first, total = _first_write(proc, ref_out)
    _finish(proc, argv)
    reference = entry.contents(ref_out)
    rng = random.Random(seed)
    result = SoakResult(entry.name, 0, 0, 0, 0.0)
    cycle = 0
    out, horizon = work / f"run-{cycle}", total
    while True:
        argv = entry.command(inputs, out)
        proc = _start(argv)
        result.starts += 1
        kill = result.kills < kills
        delay = rng.uniform(first, horizon) if kill else 60 + 10 * total  # the last run: a hang fails the soak
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            assert kill, f"{' '.join(argv)} did not finish in {delay:.0f} s"
            result.kills += 1
            horizon = first + max(horizon - delay, 0.0)  # about what is left, when progress is kept
            entry.contents(out)  # every file the killed run left is accepted by its reader
            if log:
                log(f"{entry.name}: kill {result.kills} at {delay:.2f} s")
            continue
        _finish(proc, argv)
        assert_same(entry.contents(out), reference, f"{entry.name} ({out.name})")
        result.completed += 1
        if result.kills >= kills:
            break
        cycle += 1
        out, horizon = work / f"run-{cycle}", total
    result.seconds = time.monotonic() - t0
    return result


# --- the double Ctrl-C soak ----------------------------------------------------------------------------

@dataclass
class InterruptResult:
    """What one double-interrupt soak did: interrupted runs, the pairs each reported kept, the wall time."""

    interrupts: int
    kept: list[int]
    seconds: float


def _scene8(inputs: Path) -> None:
    """A rendered scene of 8 views (320x240, 28 pairs) in inputs/scene8."""
    from sfmcli.synth.render import render_scene, write_scene

    if not (inputs / "scene8").exists():
        write_scene(render_scene(1, num_views=8, image_size=(320, 240), max_rotation_deg=25), inputs / "scene8")


def _colmap_pruned(inputs: Path, out: Path) -> list[str]:
    """`colmap` with the pruner on, one process, no mapping: a matching stage of a few seconds."""
    return [*SFMCLI, "colmap", str(inputs / "scene8" / "images"), "-o", str(out), "--resume", "--max-keypoints",
            "1000", "--camera-mode", "single", "--no-reconstruct", "--workers", "1"]


def _wait_for(path: Path, proc: subprocess.Popen) -> float:
    """Seconds until `path` exists (polling; the run's end also ends the wait)."""
    start = time.monotonic()
    while not path.exists() and proc.poll() is None:
        time.sleep(0.01)
    return time.monotonic() - start


def interrupt_soak(work: Path, interrupts: int, seed: int = 0, log: Callable[[str], None] | None = None) -> \
        InterruptResult:
    """Run `colmap` once uninterrupted; then, `interrupts` times, in a fresh output folder: start it, send
    SIGINT at a seeded random moment of its matching stage and, 0-0.3 s later, a second SIGINT or a SIGTERM, as
    a user pressing Ctrl-C twice (to the process group, as a terminal does), then finish it with --resume.
    Each interrupted run must exit 130 and say truly how many pairs it kept (the journal holds that many),
    no fewer than its progress bar showed matched; each resumed run must write the same database as the
    uninterrupted one."""
    t0 = time.monotonic()
    inputs = work / "inputs"
    inputs.mkdir(parents=True, exist_ok=True)
    _scene8(inputs)
    marker = Path(".sfmcli") / "journal" / "settings.json"  # written just before matching starts
    ref_out = work / "reference"
    proc = _start(_colmap_pruned(inputs, ref_out))
    _wait_for(ref_out / marker, proc)
    matching = _wait_for(ref_out / "database.db", proc)
    _finish(proc, _colmap_pruned(inputs, ref_out))
    reference = _colmap_contents(ref_out)["database"]
    rng = random.Random(seed)
    result = InterruptResult(0, [], 0.0)
    for cycle in range(interrupts):
        out = work / f"run-{cycle}"
        argv = _colmap_pruned(inputs, out)
        proc = subprocess.Popen(argv, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True)
        _wait_for(out / marker, proc)
        time.sleep(rng.uniform(0.0, matching))
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
            time.sleep(rng.uniform(0.0, 0.3))
            os.killpg(proc.pid, rng.choice([signal.SIGINT, signal.SIGTERM]))
        text, _ = proc.communicate(timeout=300)
        assert proc.returncode in (0, 130), f"{' '.join(argv)}: exit {proc.returncode}\n{text}"
        said = re.search(r"Interrupted: (\d+) matched pairs are kept", text)
        if said is not None:
            kept = int(said.group(1))
            journaled = len(journal_contents(out / ".sfmcli" / "journal") or {})
            shown = [int(m) for m in re.findall(r"Matching pairs\D*?(\d+)/\d+", text)]
            assert kept == journaled, f"the message says {kept} pairs are kept, the journal holds {journaled}"
            assert kept >= max(shown, default=0), f"{kept} pairs kept, but the bar showed {shown} matched"
            result.kept.append(kept)
        elif log:  # the signals came after matching (while the database was written, or at the end)
            log(f"interrupt {cycle + 1} after matching (exit {proc.returncode})")
        result.interrupts += 1
        proc = _start(argv)
        _finish(proc, argv)
        assert_same(_colmap_contents(out)["database"], reference, f"colmap resumed after double interrupt {cycle}")
        if log and said is not None:
            log(f"interrupt {cycle + 1}: {kept} pairs kept; the resumed run equals the uninterrupted one")
    result.seconds = time.monotonic() - t0
    return result
