"""Pruner checkpoint safety and `sfmcli bench`."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from sfmcli.errors import InputError, WeightsError
from sfmcli.model import SFMambaNet, variant_config
from sfmcli.pruner import Pruner, load_model, resolve_device, save_checkpoint

TINY = {"dim": 16, "num_clusters": 8, "knn": 4, "fourier_dim": 8, "gate_freqs": 9}


@pytest.fixture()
def tiny_weights(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, SFMambaNet(variant_config("full", **TINY)), "full")
    return path


def test_weights_errors(tmp_path, tiny_weights):
    with pytest.raises(WeightsError, match="not found"):
        load_model(tmp_path / "missing.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(WeightsError, match="not a valid checkpoint"):
        load_model(corrupt)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(WeightsError, match="not an sfmcli"):
        load_model(foreign)
    # weights of another config: the state dict does not fit the config stored beside it
    ckpt = torch.load(tiny_weights, weights_only=True)
    ckpt["config"] = variant_config("baseline", **TINY).to_dict()
    other = tmp_path / "other.pt"
    torch.save(ckpt, other)
    with pytest.raises(WeightsError, match="do not match"):
        load_model(other)
    with pytest.raises(WeightsError, match="expected 'baseline'"):
        load_model(tiny_weights, expected_variant="baseline")


def test_device_resolution():
    assert resolve_device("cpu").type == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA is not available"):
            resolve_device("cuda")
    with pytest.raises(InputError, match="unknown device"):
        resolve_device("tpu")


def test_predict_outputs(tiny_weights):
    pruner = Pruner(tiny_weights, device="cpu")
    x = (np.random.default_rng(0).random((100, 4)) - 0.5).astype(np.float32)
    out = pruner.predict(x)
    assert out.prob.shape == (100,) and out.verified.shape == (100,) and out.kept.sum() == 25
    assert np.linalg.svd(out.model, compute_uv=False)[2] < 1e-6  # projected onto the essential manifold
    h = pruner.predict(x, geometry="homography")
    assert h.model.shape == (3, 3)
    few = pruner.predict(x[:5])
    assert few.model is None and not few.verified.any()


def test_bench_cli_json(tmp_path):
    out = tmp_path / "bench.json"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    res = subprocess.run([sys.executable, "-m", "sfmcli", "bench", "--n", "64", "--repeats", "1", "--curve", "32",
                          "--threads", "1", "--json", str(out), "--plot", str(tmp_path / "c.png")],
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    data = json.loads(out.read_text())
    assert data["n"] == 64 and data["threads"] == 1
    for name in ("full", "baseline"):
        v = data["variants"][name]
        assert v["params_m"] > 0 and v["gflops"] > 0 and v["forward_ms"] > 0 and "32" in v["curve"]
    assert data["variants"]["full"]["params_m"] > data["variants"]["baseline"]["params_m"]
    full, base = data["variants"]["full"], data["variants"]["baseline"]
    bound = 1 + (full["gflops"] - base["gflops"]) / data["machine"]["matmul_gflops_s"] * 1e3 / base["forward_ms"]
    assert data["machine"]["matmul_gflops_s"] > 0 and data["full_over_baseline_bound"] == pytest.approx(bound)
    assert "at least" in res.stdout
    assert (tmp_path / "c.png").stat().st_size > 1000
    bad = subprocess.run([sys.executable, "-m", "sfmcli", "bench", "--variants", "nope"], capture_output=True,
                         text=True, env=env)
    assert bad.returncode == 2 and "unknown variant" in bad.stderr and "Traceback" not in bad.stderr
