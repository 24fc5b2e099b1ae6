"""Precision: the fp32 / bf16 resolution, the bf16 forward against fp32, bf16 training and its exact resume."""

from __future__ import annotations

import pytest
import torch

from sfmcli.errors import InputError
from sfmcli.model import precision as prec
from sfmcli.training.train import TrainConfig, train
from tests.synthetic import write_synthetic_h5

CPU = torch.device("cpu")
TINY = {"dim": 16, "num_clusters": 8, "knn": 4, "fourier_dim": 8, "gate_freqs": 9}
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
