"""Precision: the fp32 / bf16 resolution, the bf16 forward against fp32, the --precision option, bench's
figures per precision, bf16 training and its exact resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from sfmcli import precision as prec
from sfmcli.errors import InputError
from sfmcli.model import SFMambaNet, variant_config
from sfmcli.model.eight_point import symmetric_epipolar_distance, weighted_eight_point
from sfmcli.pruner import Pruner, save_checkpoint
from sfmcli.training.train import TrainConfig, train
from tests.synthetic import write_synthetic_h5

CPU = torch.device("cpu")
TINY = {"dim": 16, "num_clusters": 8, "knn": 4, "fourier_dim": 8, "gate_freqs": 9}
ENV = {**os.environ, "PYTHONPATH": os.getcwd()}
needs_bf16 = pytest.mark.skipif(not prec.bf16_supported(CPU), reason="this CPU has no native bf16")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    return write_synthetic_h5(root / "train.h5", 8, n=64), write_synthetic_h5(root / "val.h5", 3, n=64, seed=1)


def _cfg(data, out, **kw) -> TrainConfig:
    base = dict(train=str(data[0]), val=str(data[1]), out=str(out), variant="full", steps=4, batch_size=2,
                num_corr=48, warmup=2, decay_every=3, geo_start=2, val_every=2, val_pairs=2, workers=0,
                model_overrides=TINY)
    return TrainConfig(**{**base, **kw})


def test_resolution(monkeypatch):
    monkeypatch.setattr(prec, "bf16_supported", lambda device: True)
    monkeypatch.setitem(prec.AUTO_BF16, "inference", True)
    monkeypatch.setitem(prec.AUTO_BF16, "train", False)
    assert prec.resolve_precision("auto", CPU) == "bf16"
    assert prec.resolve_precision("auto", CPU, "train") == "fp32"
    assert prec.resolve_precision("fp32", CPU) == "fp32" and prec.resolve_precision("bf16", CPU) == "bf16"
    monkeypatch.setattr(prec, "bf16_supported", lambda device: False)
    assert prec.resolve_precision("auto", CPU) == "fp32"  # never bf16 where it would be emulated
    with pytest.raises(InputError, match="AVX512-BF16"):
        prec.resolve_precision("bf16", CPU)
    with pytest.raises(InputError, match="unknown precision"):
        prec.resolve_precision("fp16", CPU)


def test_shipped_auto_matches_the_measurements():
    # docs/history.md, "bf16": bf16 inference missed the 99 % decision-agreement bar, so auto means fp32 there;
    # bf16 training matched fp32 within seed noise over 1000 steps, so auto trains in bf16
    assert prec.AUTO_BF16 == {"inference": False, "train": True}


@needs_bf16
def test_bf16_forward_is_close_to_fp32():
    """bf16 keeps 8 mantissa bits (a relative rounding of 2^-9 per product); through the ~30 layers of a stage
    the errors add up to a few per cent of the logits' spread, and the discrete choices (k-NN, cluster order,
    top-k) flip for a few points. So: stage-1 logits correlated above 0.98 with a median error under 15 % of
    their spread, final probabilities within 0.05 in median; and the fp32 islands come out in fp32."""
    torch.manual_seed(0)
    model = SFMambaNet(variant_config("full")).eval()
    x = (torch.rand(1, 1000, 4) - 0.5) * 0.8
    with torch.no_grad():
        ref = model({"x": x})
        with prec.autocast("bf16", CPU):
            out = model({"x": x})
    a, b = ref["logits"][0].flatten(), out["logits"][0].flatten()
    assert all(t.dtype == torch.float32 for t in (*out["logits"], out["E"], out["residual"], out["prob"]))
    assert torch.corrcoef(torch.stack([a, b]))[0, 1] > 0.98
    assert (a - b).abs().median() < 0.15 * a.std()
    assert (ref["prob"] - out["prob"]).abs().median() < 0.05


@needs_bf16
def test_fp32_islands_ignore_autocast():
    """The eight-point and the epipolar residual give the same result inside bf16 autocast as outside."""
    g = torch.Generator().manual_seed(0)
    x, w = torch.rand(2, 200, 4, generator=g) - 0.5, torch.rand(2, 200, generator=g)
    E = weighted_eight_point(x, w)
    with prec.autocast("bf16", CPU):
        E_bf, r_bf = weighted_eight_point(x, w), symmetric_epipolar_distance(x, E)
    assert E_bf.dtype == r_bf.dtype == torch.float32
    assert torch.equal(E_bf, E) and torch.equal(r_bf, symmetric_epipolar_distance(x, E))


@needs_bf16
def test_pruner_precision(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, SFMambaNet(variant_config("full", **TINY)), "full")
    x = (np.random.default_rng(0).random((200, 4)) - 0.5).astype(np.float32)
    fp32, bf16 = Pruner(path, "cpu", "fp32"), Pruner(path, "cpu", "bf16")
    assert (fp32.precision, bf16.precision, Pruner(path, "cpu").precision) == ("fp32", "bf16", "fp32")
    a, b = fp32.predict(x), bf16.predict(x)
    assert b.prob.dtype == np.float32 and np.median(np.abs(a.prob - b.prob)) < 0.05


def test_cli_precision_option(tmp_path):
    out = tmp_path / "bench.json"
    res = subprocess.run([sys.executable, "-m", "sfmcli", "bench", "--n", "64", "--repeats", "2", "--threads", "1",
                          "--variants", "baseline", "--train-batch", "2", "--precision", "fp32", "--json", str(out)],
                         capture_output=True, text=True, env=ENV, timeout=300)
    assert res.returncode == 0, res.stderr
    data = json.loads(out.read_text())
    v = data["variants"]["baseline"]
    assert data["precision"] == "fp32" and v["train_step_ms"] == v["train_step_ms_by_precision"]["fp32"] > 0
    assert v["forward_ms"] == v["forward_ms_by_precision"]["fp32"] and len(v["forward_ms_all"]) == 2
    if data["machine"]["bf16_native"]:
        assert v["forward_ms_by_precision"]["bf16"] > 0 and len(v["forward_ms_all_by_precision"]["bf16"]) == 2
        assert v["train_step_ms_by_precision"]["bf16"] > 0
    else:
        assert v["forward_ms_by_precision"]["bf16"] is None is v["train_step_ms_by_precision"]["bf16"]
    for cmd in (["match", "a.png", "b.png"], ["pose-eval", "--hdf5", "x.h5"], ["train", "--train", "x", "-o", "y"]):
        bad = subprocess.run([sys.executable, "-m", "sfmcli", *cmd, "--precision", "fp16"], capture_output=True,
                             text=True, env=ENV, timeout=60)
        assert bad.returncode == 2 and "--precision" in bad.stderr and "Traceback" not in bad.stderr


@needs_bf16
def test_bf16_training_resumes_bit_for_bit(data, tmp_path):
    full = train(_cfg(data, tmp_path / "a", precision="bf16"), progress=False)
    train(_cfg(data, tmp_path / "b", precision="bf16"), progress=False, stop_after=2)
    resumed = train(_cfg(data, tmp_path / "b", precision="bf16"), resume=True, progress=False)
    assert full["precision"] == resumed["precision"] == "bf16"
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert all(v.dtype != torch.bfloat16 for v in a.values())  # fp32 master weights
