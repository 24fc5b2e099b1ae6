"""End to end on the bundled example scene: `sfmcli match` with the example's intrinsics and the shipped weights
recovers the ground-truth pose (rotation within 2 degrees, translation direction within 5), pruned and not."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sfmcli.datasets.pairs import read_pairs
from sfmcli.geometry import pose_error

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "examples" / "scene"
PAIRS = {(p.name0, p.name1): p for p in read_pairs(SCENE / "pairs_with_gt.txt")}


def _k(K: np.ndarray) -> str:
    return f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"


@pytest.mark.parametrize("prune", ["always", "never", "auto"])
@pytest.mark.parametrize("pair", [("0000.png", "0001.png"), ("0001.png", "0002.png")])
def test_match_recovers_ground_truth_pose(tmp_path, pair, prune):
    gt = PAIRS[pair]
    out = tmp_path / "r.json"
    cmd = [sys.executable, "-m", "sfmcli", "match", str(SCENE / "images" / pair[0]), str(SCENE / "images" / pair[1]),
           "--intrinsics0", _k(gt.K0), "--intrinsics1", _k(gt.K1), "--json", str(out),
           "--draw", str(tmp_path / "m.png")]
    cmd += ["--prune", prune]
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                         timeout=300, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    data = json.loads(out.read_text())
    assert data["status"] == "ok" and data["intrinsics_source"] == ["user", "user"]
    assert (data["num_pruned_kept"] is not None) == (prune == "always") == data["pruner_ran"]
    assert (data["gate"] or "").startswith("settled" if prune == "auto" else "")
    err_R, err_t = pose_error(gt.R, gt.t, np.array(data["R"]), np.array(data["t"]))
    assert err_R < 2.0 and err_t < 5.0, (err_R, err_t)
    assert (tmp_path / "m.png").stat().st_size > 10_000


def test_readme_command_uses_the_example_intrinsics():
    """The README's quick start passes the example's true K (it once drifted from cameras.txt)."""
    import re

    readme = (ROOT / "README.md").read_text()
    command = next(b for b in re.findall(r"```bash\n(.*?)```", readme, re.S) if "sfmcli match examples/scene" in b)
    gt = PAIRS[("0000.png", "0001.png")]
    for flag, K in (("--intrinsics0", gt.K0), ("--intrinsics1", gt.K1)):
        values = [float(v) for v in re.search(rf"{flag} (\S+)", command).group(1).split(",")]
        assert np.allclose(values, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], atol=1e-3), flag
