"""The SIGM frequency diagnostic: spectra are normalised, band ratios add up, the CLI writes JSON and a plot."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import torch

from sfmcli.evaluation.sigm_diagnostic import band_ratios, class_spectrum
from sfmcli.model import SFMambaNet, variant_config
from sfmcli.pruner import save_checkpoint
from tests.synthetic import write_synthetic_h5


def test_spectrum_of_smooth_and_noisy_sequences():
    t = np.linspace(0, 1, 200)[:, None]
    smooth = np.sin(2 * np.pi * t) + 0 * np.arange(8)
    noisy = np.random.default_rng(0).normal(size=(200, 8))
    s_smooth, s_noisy = class_spectrum(smooth, 32), class_spectrum(noisy, 32)
    assert np.isclose(s_smooth.sum(), 1) and np.isclose(s_noisy.sum(), 1)
    assert band_ratios(s_smooth)["low"] > 0.9 > band_ratios(s_noisy)["low"]
    assert abs(sum(band_ratios(s_noisy).values()) - 1) < 1e-9
    assert class_spectrum(noisy[:3], 32) is None


def test_cli(tmp_path):
    torch.manual_seed(0)
    w = tmp_path / "w.pt"
    save_checkpoint(w, SFMambaNet(variant_config("full", dim=16, num_clusters=8, knn=4, fourier_dim=8, gate_freqs=9)),
                    "full")
    data = write_synthetic_h5(tmp_path / "d.h5", 3, n=80)
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    cmd = [sys.executable, "-m", "sfmcli", "diagnose-sigm", str(data), "--weights", str(w), "--pairs", "3",
           "--device", "cpu", "--json", str(tmp_path / "d.json"), "--plot", str(tmp_path / "d.png")]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    out = json.loads((tmp_path / "d.json").read_text())
    assert out["pairs"] == 3
    for when in ("before", "after"):
        for cls in ("inlier", "outlier"):
            assert abs(sum(out["spectra"][when][cls]) - 1) < 1e-6
    assert (tmp_path / "d.png").stat().st_size > 1000
    base = tmp_path / "b.pt"
    save_checkpoint(base, SFMambaNet(variant_config("baseline", dim=16, knn=4)), "baseline")
    bad = subprocess.run([sys.executable, "-m", "sfmcli", "diagnose-sigm", str(data), "--weights", str(base)],
                         capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 2 and "no SIGM block" in bad.stderr and "Traceback" not in bad.stderr
