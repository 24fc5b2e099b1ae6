"""Training: loss terms, the schedule, exact resume, NaN guard, export, the CLI and DDP with gloo."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sfmcli.errors import InputError
from sfmcli.model.sfmambanet import SFMambaNet
from sfmcli.pruner import Pruner, read_checkpoint
from sfmcli.training.data import PairDataset
from sfmcli.training.losses import balanced_bce, geometric_loss, total_loss
from sfmcli.training.train import TrainConfig, export_weights, learning_rate, narrow_mamba, train, widen_side_channels
from tests.synthetic import write_synthetic_h5

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

TINY = {"dim": 16, "num_clusters": 8, "knn": 4, "fourier_dim": 8, "gate_freqs": 9}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    return write_synthetic_h5(root / "train.h5", 8, n=64), write_synthetic_h5(root / "val.h5", 3, n=64, seed=1)


def _cfg(data, out, **kw):
    base = dict(train=str(data[0]), val=str(data[1]), out=str(out), variant="full", steps=4, batch_size=2,
                num_corr=48, warmup=2, decay_every=3, geo_start=2, val_every=2, val_pairs=2, workers=0,
                model_overrides=TINY)
    return TrainConfig(**{**base, **kw})


def test_schedule_warmup_decay_and_gamma_switch():
    cfg = TrainConfig(train="x", out="y")
    assert learning_rate(cfg, 0) == pytest.approx(1e-3 / 10_000)
    assert learning_rate(cfg, 9_999) == pytest.approx(1e-3)
    assert learning_rate(cfg, 19_999) == pytest.approx(1e-3)
    assert learning_rate(cfg, 20_000) == pytest.approx(4e-4)
    assert learning_rate(cfg, 45_000) == pytest.approx(1e-3 * 0.4 ** 2)
    assert (cfg.geo_start, cfg.geo_weight, cfg.batch_size, cfg.num_corr) == (20_000, 0.5, 32, 2000)


def test_losses():
    logits = torch.tensor([[10.0, -10.0, 10.0, -10.0]])
    assert balanced_bce(logits, torch.tensor([[1, 0, 1, 0]])) < 1e-3
    assert balanced_bce(logits, torch.tensor([[0, 1, 0, 1]])) > 5
    E = torch.tensor([[[0.0, 0, 0], [0, 0, -1], [0, 1, 0]]]) / 2 ** 0.5  # [t]x for a pure x-translation
    virt = torch.tensor([[[0.1, 0.2, 0.3, 0.2], [-0.4, 0.5, 0.1, 0.5]]])  # same row: exactly on E
    assert geometric_loss(E, E, virt) < 1e-12
    E_wrong = torch.tensor([[[0.0, -1, 0], [1, 0, 0], [0, 0, 0]]]) / 2 ** 0.5
    assert geometric_loss(E_wrong, E, virt) > 1e-3


@pytest.mark.parametrize("accumulate", [1, 2])
def test_resume_reproduces_an_uninterrupted_run(data, tmp_path, accumulate):
    full = train(_cfg(data, tmp_path / "a", accumulate=accumulate), progress=False)
    train(_cfg(data, tmp_path / "b", accumulate=accumulate), progress=False, stop_after=2)
    with open(tmp_path / "b" / "history.jsonl", "a") as f:  # appended by a run killed before its next save
        f.write('{"map@5": 1.0, "step": 3}\n')
    resumed = train(_cfg(data, tmp_path / "b", accumulate=accumulate), resume=True, progress=False)
    history = [(tmp_path / d / "history.jsonl").read_text() for d in ("a", "b")]
    assert history[0] == history[1] and len(history[0].splitlines()) == 2
    assert full["step"] == resumed["step"] == 4
    a, b = read_checkpoint(tmp_path / "a" / "last.pt"), read_checkpoint(tmp_path / "b" / "last.pt")
    for k, v in a["model"].items():
        assert torch.allclose(v.float(), b["model"][k].float(), atol=1e-6), k
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])  # resumed mid-epoch: one more loader was made
    assert len(a["history"]) == 2 and (tmp_path / "a" / "best.pt").exists()
    with pytest.raises(InputError, match="already holds a run"):
        train(_cfg(data, tmp_path / "a"), progress=False)


def test_accumulation_steps_on_the_mean_gradient_of_its_batches(data, tmp_path, monkeypatch):
    import random

    import sfmcli.training.train as training
    from sfmcli.training.data import PairDataset

    cfg = _cfg(data, tmp_path / "acc", steps=1, accumulate=3, val=None, precision="fp32")
    seen = {}

    def record(self, *args, **kwargs):
        seen.update({name: p.grad.clone() for name, p in model_of_run.named_parameters() if p.grad is not None})

    model_of_run = None
    original = training.SFMambaNet

    def capture(*args, **kwargs):
        nonlocal model_of_run
        model_of_run = original(*args, **kwargs)
        return model_of_run

    monkeypatch.setattr(training, "SFMambaNet", capture)
    monkeypatch.setattr(torch.optim.Adam, "step", record)
    train(cfg, progress=False)
    # the same model, the same three batches of the stream, the gradient of their mean loss by hand
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    model = original(cfg.model_config())
    model.train()
    batches = training._batches(PairDataset(cfg.train, cfg.num_corr, augment=True, seed=cfg.seed), cfg, 0, 0, 1)
    for _ in range(3):
        batch = next(batches)
        loss, _ = total_loss(model({"x": batch["x"]}), batch, 0.0)
        (loss / 3).backward()
    expected = {name: p.grad for name, p in model.named_parameters() if p.grad is not None}
    assert seen.keys() == expected.keys() and len(seen) > 10
    for name, grad in expected.items():
        assert torch.allclose(seen[name], grad, rtol=1e-4, atol=1e-7), name
    # one batch alone gives another gradient, so the comparison can fail
    model.zero_grad()
    batch = next(training._batches(PairDataset(cfg.train, cfg.num_corr, augment=True, seed=cfg.seed), cfg, 0, 0, 1))
    total_loss(model({"x": batch["x"]}), batch, 0.0)[0].backward()
    assert not all(torch.allclose(seen[n], p.grad, rtol=1e-4, atol=1e-7) for n, p in model.named_parameters()
                   if p.grad is not None)


def test_nan_guard_stops_with_a_clear_message(data, tmp_path):
    with pytest.raises(Exception, match="training diverged"):
        train(_cfg(data, tmp_path / "nan", lr=1e30, warmup=0, steps=40, val_every=100), progress=False)


def test_a_non_finite_gradient_skips_the_step_and_saves_finite_weights(data, tmp_path, monkeypatch):
    import sfmcli.training.train as training

    calls = []

    def poisoned(out, batch, gamma):
        loss, parts = total_loss(out, batch, gamma)
        calls.append(1)
        if len(calls) == 2:  # finite loss, non-finite gradient (as the eigh backward can give)
            loss = loss + torch.sqrt(0.0 * out["logits"][0].sum())  # value 0, gradient inf * 0 = nan
        return loss, parts

    monkeypatch.setattr(training, "total_loss", poisoned)
    summary = train(_cfg(data, tmp_path / "skip"), progress=False)
    assert summary["step"] == 4 and summary["skipped_steps"] == 1 and np.isfinite(summary["final_loss"])
    ckpt = read_checkpoint(tmp_path / "skip" / "last.pt")
    assert all(bool(torch.isfinite(v).all()) for v in ckpt["model"].values() if v.is_floating_point())


def test_export_loads_in_the_pruner(data, tmp_path):
    train(_cfg(data, tmp_path / "r", steps=2), progress=False)
    export_weights(tmp_path / "r" / "best.pt", tmp_path / "w.pt")
    ckpt = read_checkpoint(tmp_path / "w.pt")
    assert "optimizer" not in ckpt and ckpt["variant"] == "full"
    out = Pruner(tmp_path / "w.pt", device="cpu").predict(torch.rand(40, 4).numpy() - 0.5)
    assert out.prob.shape == (40,) and out.model.shape == (3, 3)


def test_cli_train_and_bad_input(data, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    missing = subprocess.run([sys.executable, "-m", "sfmcli", "train", "--train", str(tmp_path / "nope.h5"), "-o",
                              str(tmp_path / "o")], capture_output=True, text=True, env=env)
    assert missing.returncode == 2 and "not found" in missing.stderr and "Traceback" not in missing.stderr


def test_a_stop_signal_is_acted_on_between_steps_and_a_second_one_at_once():
    import signal

    from sfmcli.training.train import _StopRequest

    stop = _StopRequest()
    stop.handler(signal.SIGTERM, None)  # must not raise: it may run inside a garbage-collector callback
    assert stop.received == "SIGTERM"
    with pytest.raises(KeyboardInterrupt, match="SIGINT"):
        stop.handler(signal.SIGINT, None)


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_stop_signal_checkpoints_and_the_run_resumes(data, tmp_path, sig):
    """`kill` (SIGTERM) or SIGINT, also in a run started in the background with SIGINT ignored (nohup ... &),
    writes last.pt at the step reached; --resume continues from it."""
    import signal
    import time

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "sfmcli", "train", "--train", str(data[0]), "-o", str(out), "--variant",
           "baseline", "--steps", "100000", "--batch-size", "2", "--num-corr", "48", "--warmup", "2",
           "--workers", "0", "--checkpoint-minutes", "1000", "--quiet"]
    # one thread: a busy machine makes two-thread OpenMP barriers (and so this test) very slow
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    for line in proc.stdout:  # wait until training is under way
        if line.startswith("step 25 "):
            break
    proc.send_signal(getattr(signal, sig))
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    if proc.poll() is None:  # ignored the signal: fail rather than wait on its pipes forever
        proc.kill()
        proc.wait()
    assert proc.returncode == 130, proc.stderr.read()
    step = read_checkpoint(out / "last.pt")["step"]
    assert step >= 25
    cont = subprocess.run([*cmd[:cmd.index("100000")], str(step + 2), *cmd[cmd.index("100000") + 1:], "--resume"],
                          capture_output=True, text=True, env=env)
    assert cont.returncode == 0, cont.stderr
    assert read_checkpoint(out / "last.pt")["step"] == step + 2


@pytest.mark.slow
def test_ddp_two_processes_gloo(data, tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(
        "import sys\nfrom sfmcli.training.train import TrainConfig, train\n"
        f"cfg = TrainConfig(train={str(data[0])!r}, out={str(tmp_path / 'ddp')!r}, steps=2, batch_size=2,"
        f" accumulate=2, num_corr=48, warmup=1, workers=0, model_overrides={TINY!r})\n"
        "s = train(cfg, progress=False)\nprint('STEP', s['step'])\n")
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                          "29517", str(script)], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.count("STEP 2") == 2
    assert (tmp_path / "ddp" / "last.pt").exists()


def test_init_from_weights_and_variant_check(data, tmp_path):
    train(_cfg(data, tmp_path / "r", steps=1, val=None), progress=False)
    export_weights(tmp_path / "r" / "last.pt", tmp_path / "w.pt")
    start = read_checkpoint(tmp_path / "w.pt")["model"]
    res = train(_cfg(data, tmp_path / "i", steps=1, val=None, init=str(tmp_path / "w.pt"), lr=0.0), progress=False)
    assert res["step"] == 1
    after = read_checkpoint(tmp_path / "i" / "last.pt")["model"]
    assert torch.allclose(after["stages.0.logit.weight"], start["stages.0.logit.weight"])  # lr 0: unchanged
    with pytest.raises(InputError, match="another config"):
        train(_cfg(data, tmp_path / "j", steps=1, val=None, variant="baseline", init=str(tmp_path / "w.pt")),
              progress=False)


def test_init_widens_coordinate_only_weights_for_the_ratio_input(data, tmp_path):
    """--use-ratio from coordinate-only weights: the ratio column starts at zero, so the widened network
    predicts exactly what the original did whatever the ratios are."""
    train(_cfg(data, tmp_path / "r", steps=1, val=None), progress=False)
    export_weights(tmp_path / "r" / "last.pt", tmp_path / "w.pt")
    plain = Pruner(tmp_path / "w.pt")
    wide_net = SFMambaNet(dataclasses.replace(plain.cfg, side_channels=1)).eval()
    wide_net.load_state_dict(widen_side_channels(plain.model.state_dict(), 0, 1))
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(-1, 1, (1, 40, 4)).astype(np.float32))
    with torch.no_grad():
        ref = plain.model({"x": x})["prob"]
        for side in (torch.zeros(1, 40, 1), torch.rand(1, 40, 1)):
            assert torch.equal(wide_net({"x": x, "side": side})["prob"], ref)
    # through `train --init --use-ratio` (lr 0: the weights stay as initialised)
    train(_cfg(data, tmp_path / "i", steps=1, val=None, init=str(tmp_path / "w.pt"), lr=0.0, use_ratio=True),
          progress=False)
    before = read_checkpoint(tmp_path / "w.pt")["model"]["stages.1.lgc.embed.weight"]
    w = read_checkpoint(tmp_path / "i" / "last.pt")["model"]["stages.1.lgc.embed.weight"]
    assert w.shape == (before.shape[0], 6)  # [x (4), ratio, stage 1's weights]
    assert bool((w[:, 4] == 0).all()) and torch.equal(w[:, [0, 1, 2, 3, 5]], before)



def test_init_narrows_the_mamba_layers_to_their_strongest_channels(data, tmp_path):
    """expand 2 -> 1: a wide network whose dropped inner channels have zero out- and x-projection columns (a
    random half per direction) computes what the narrowed one does; through `train --init` the narrowed weights are
    those channels, and resuming with another --expand is refused."""
    from sfmcli.model.config import variant_config
    from sfmcli.model.ssm import MambaLayer

    torch.manual_seed(0)
    wide = SFMambaNet(variant_config("full", **TINY)).eval()
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for layer in (m for m in wide.modules() if isinstance(m, MambaLayer)):
            for out_proj, x_proj in zip(layer.out_proj, layer.x_proj, strict=True):
                dropped = rng.permutation(layer.d_inner)[: layer.d_inner // 2]
                out_proj.weight[:, dropped] = 0
                x_proj.weight[:, dropped] = 0  # nor do they feed the others' step sizes, B and C
    narrow = SFMambaNet(variant_config("full", **TINY, expand=1)).eval()
    narrow.load_state_dict(narrow_mamba(wide.state_dict(), narrow))
    assert sum(p.numel() for p in narrow.parameters()) < sum(p.numel() for p in wide.parameters())
    x = torch.from_numpy(rng.uniform(-1, 1, (1, 48, 4)).astype(np.float32))
    with torch.no_grad():
        ref, got = wide({"x": x}), narrow({"x": x})
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(got["logits"], ref["logits"], strict=True))
    assert torch.allclose(got["prob"], ref["prob"], atol=1e-6)
    train(_cfg(data, tmp_path / "r", steps=1, val=None), progress=False)
    export_weights(tmp_path / "r" / "last.pt", tmp_path / "w.pt")
    res = train(_cfg(data, tmp_path / "n", steps=1, val=None, init=str(tmp_path / "w.pt"), lr=0.0,
                     model_overrides={**TINY, "expand": 1}), progress=False)
    assert res["step"] == 1
    model = read_checkpoint(tmp_path / "n" / "last.pt")["model"]
    assert model["stages.0.sigm.mamba_fwd.D"].shape[0] == TINY["dim"]  # d_inner = 1 x D
    with pytest.raises(InputError, match="another architecture"):
        train(_cfg(data, tmp_path / "n", steps=2, val=None), resume=True, progress=False)

def test_ratio_test_augmentation_keeps_only_matches_that_pass(data):
    """With ratio_test_prob 1 every item is drawn from the pair's matches with ratio < ratio_test (and with
    repeats when fewer than num_corr pass); with 0 the items are as before, reproducibly."""
    from sfmcli.datasets.oanet_h5 import OANetH5
    from sfmcli.training.data import PairDataset

    with OANetH5(data[0]) as raw:
        ratios = raw[0]["ratios"].reshape(-1)
    threshold = float(np.quantile(ratios, 0.6))
    assert (ratios < threshold).sum() >= PairDataset.MIN_AFTER_RATIO_TEST
    plain = PairDataset(str(data[0]), num_corr=48, side="ratio")
    tested = PairDataset(str(data[0]), num_corr=48, side="ratio", ratio_test_prob=1.0, ratio_test=threshold)
    side = tested[0]["side"].reshape(-1).numpy()
    assert (side < threshold).all() and tested[0]["x"].shape == (48, 4)
    assert not (plain[0]["side"].reshape(-1).numpy() < threshold).all()
    assert torch.equal(plain[0]["x"], PairDataset(str(data[0]), num_corr=48, side="ratio")[0]["x"])


def test_virtual_rotation_keeps_every_correspondence_on_the_new_geometry():
    """rotate_camera on exact correspondences of a known pose: the turned points lie on the epipolar geometry of
    the returned pose (to float precision), for either camera, and the points it drops are those behind the turned
    camera or outside the original image's extent."""
    import cv2

    from sfmcli.geometry import essential_from_pose, symmetric_epipolar_distance
    from sfmcli.training.data import random_rotation, rotate_camera

    rng = np.random.default_rng(3)
    R, _ = cv2.Rodrigues(np.array([0.05, -0.2, 0.02]))
    t = np.array([0.8, 0.1, -0.2])
    X = np.c_[rng.uniform(-2, 2, (300, 2)), rng.uniform(4, 8, 300)]
    x1 = X @ R.T + t
    x = np.c_[X[:, :2] / X[:, 2:], x1[:, :2] / x1[:, 2:]]
    for camera in (0, 1):
        Rv = random_rotation(rng, 20.0)
        assert abs(np.degrees(np.arccos((np.trace(Rv) - 1) / 2))) <= 20.0 + 1e-9
        x2, R2, t2, keep = rotate_camera(x, R, t, camera, Rv)
        d = symmetric_epipolar_distance(x2[keep, :2], x2[keep, 2:], essential_from_pose(R2, t2))
        assert keep.sum() > 100 and d.max() < 1e-12
        cols = slice(2 * camera, 2 * camera + 2)
        lo, hi = x[:, cols].min(0), x[:, cols].max(0)
        assert ((x2[keep, cols] >= lo) & (x2[keep, cols] <= hi)).all()
        np.testing.assert_array_equal(x2[:, 2 - 2 * camera: 4 - 2 * camera], x[:, 2 - 2 * camera: 4 - 2 * camera])


def test_crops_and_rotations_in_the_dataset_keep_labels_exact(tmp_path):
    """PairDataset with crops and virtual rotations: items keep num_corr correspondences, their labels are the
    symmetric epipolar distances under the item's own pose, and the unaugmented stream is unchanged."""
    from sfmcli.geometry import essential_from_pose, symmetric_epipolar_distance
    from sfmcli.training.data import PairDataset

    path = write_synthetic_h5(tmp_path / "d.h5", 4, n=400)
    plain = PairDataset(str(path), num_corr=128)
    augmented = PairDataset(str(path), num_corr=128, rotate_deg=15.0, crop_prob=1.0)
    changed = 0
    for i in range(4):
        item = augmented[i]
        x, R, t = item["x"].numpy().astype(np.float64), item["R"].numpy(), item["t"].numpy()
        d = symmetric_epipolar_distance(x[:, :2], x[:, 2:], essential_from_pose(R.astype(np.float64), t))
        np.testing.assert_allclose(item["ys"].numpy(), d, rtol=1e-3, atol=1e-7)
        assert item["x"].shape == (128, 4)
        changed += not torch.equal(item["x"], plain[i]["x"])
    assert changed == 4
    assert torch.equal(plain[0]["x"], PairDataset(str(path), num_corr=128)[0]["x"])


@pytest.mark.slow
def test_the_accelerator_script_trains_for_its_minutes_and_exits_cleanly(tmp_path):
    """benchmarks/training/accelerator.sh as a dry run on the CPU: the device check, then training from the shipped
    weights until its time is up, ending with last.pt in OUT and exit 0 (the trainer checkpoints on SIGTERM)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    data = tmp_path / "data"
    (data / "real").mkdir(parents=True)
    (data / "val_parts").mkdir()
    write_synthetic_h5(data / "real" / "a.h5", 8, n=64)
    write_synthetic_h5(data / "val_parts" / "v.h5", 2, n=64, seed=1)
    out = tmp_path / "out"
    env = {**os.environ, "MINUTES": "0.75", "OUT": str(out), "DATA": str(data), "DEVICE": "cpu",
           "PYTHON": sys.executable, "BATCH": "2", "NUM_CORR": "48", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(["bash", str(root / "benchmarks" / "training" / "accelerator.sh"), "--val-pairs", "2",
                           "--checkpoint-minutes", "0.1"], cwd=root, env=env, capture_output=True, text=True,
                          timeout=600)
    log = (out / "accelerator.log").read_text()
    assert proc.returncode == 0, log[-3000:]
    assert (out / "run" / "last.pt").is_file() and "done:" in log
    check = __import__("json").loads((out / "device_check.json").read_text())
    assert check["agreement"] and all(a["decisions_differ"] == 0 for a in check["agreement"])
    assert check["forward_ms"]["default"] > 0


def test_side_information_follows_the_swap_and_is_refused_without_keypoint_geometry(tmp_path):
    from sfmcli.datasets.oanet_h5 import OANetH5Writer
    from tests.synthetic import random_pair

    rng = np.random.default_rng(3)
    path = tmp_path / "side.h5"
    with OANetH5Writer(path) as w:
        for _ in range(4):
            x, ys, R, t = random_pair(rng, 80, 0.5)
            w.append(x, ys, R, t, rng.random(80), np.zeros(80), np.eye(3), np.eye(3),
                     angles=rng.uniform(-180, 180, 80), log_scales=rng.normal(0, 0.5, 80))
    plain = PairDataset(str(path), num_corr=80, side="scale,ratio,angle")  # any order: channels in SIDE_INFO's
    item, raw = plain[0], plain.data[0]
    assert item["side"].shape == (80, 4)
    order = [int(np.flatnonzero(np.all(np.isclose(raw["xs"], row), 1))[0]) for row in item["x"].numpy()]
    assert np.allclose(item["side"][:, 0], raw["ratios"][order])
    angle = np.deg2rad(raw["angles"][order])
    assert np.allclose(item["side"][:, 1:3], np.stack([np.cos(angle), np.sin(angle)], 1), atol=1e-5)
    assert np.allclose(item["side"][:, 3], raw["log_scales"][order])
    swapped = PairDataset(str(path), num_corr=80, side="angle,scale", augment=True)
    for i in range(4):
        got, x = swapped[i], swapped[i]["x"].numpy()
        raw = swapped.data[i]
        if np.allclose(np.sort(x[:, 0]), np.sort(raw["xs"][:, 0])):
            continue  # this pair was not swapped
        order = [int(np.flatnonzero(np.all(np.isclose(raw["xs"][:, [2, 3, 0, 1]], row), 1))[0]) for row in x]
        assert np.allclose(got["side"][:, 1], -np.sin(np.deg2rad(raw["angles"][order])), atol=1e-5)
        assert np.allclose(got["side"][:, 2], -raw["log_scales"][order])
        break
    else:
        pytest.fail("no pair was swapped")
    with pytest.raises(InputError, match="orientations and sizes"):
        PairDataset(str(write_synthetic_h5(tmp_path / "bare.h5", 2, n=40)), side="ratio,angle")
    with pytest.raises(InputError, match="unknown side information"):
        PairDataset(str(path), side="ratio,colour")


def test_a_turned_camera_turns_sift_orientations_as_local_turn_predicts():
    """Photograph the same scene with the camera turned about its centre (a homography K Rv K^-1 of the image):
    the SIFT orientation change and log size ratio of the true matches are what local_turn says at each point."""
    import cv2

    from sfmcli.features import extract_sift
    from sfmcli.matching import match_nn
    from sfmcli.side_info import keypoint_changes
    from sfmcli.training.data import local_turn

    img = cv2.imread(str(EXAMPLES / "scene" / "images" / "0000.png"), cv2.IMREAD_GRAYSCALE)
    h, w = img.shape
    K = np.array([[0.8 * w, 0, w / 2], [0, 0.8 * w, h / 2], [0, 0, 1]])
    Rv = cv2.Rodrigues(np.array([0.15, -0.1, 0.5]))[0]  # 30 degrees about a tilted axis
    H = K @ Rv @ np.linalg.inv(K)
    turned = cv2.warpPerspective(img, H, (w, h))
    f0, f1 = extract_sift(img, 2000), extract_sift(turned, 2000)
    m = match_nn(f0.descriptors, f1.descriptors, ratio=0.8)
    moved = cv2.perspectiveTransform(f0.keypoints[m.idx0].reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    true = np.linalg.norm(moved - f1.keypoints[m.idx1], axis=1) < 1.5
    assert true.sum() > 50
    angles, log_scales = keypoint_changes(f0.angles, f0.sizes, f1.angles, f1.sizes, m.idx0[true], m.idx1[true])
    pts = (f0.keypoints[m.idx0[true]] - K[:2, 2]) / K[0, 0]
    turn, zoom = local_turn(pts, Rv)
    assert np.median(np.abs((angles - turn + 180) % 360 - 180)) < 3.0  # degrees
    assert np.median(np.abs(log_scales - zoom)) < 0.1
    assert np.ptp(turn) > 5  # the turn differs over the image: a test of the Jacobian, not of one angle


def test_weights_with_side_information_train_export_and_evaluate(tmp_path):
    """A side-information run from coordinate-only weights: widened input, exported weights that record their
    side information, and pose-eval on a dump that has the keypoints' geometry (an error on one that has not)."""
    from sfmcli.datasets.oanet_h5 import OANetH5Writer
    from tests.synthetic import random_pair

    rng = np.random.default_rng(4)
    path = tmp_path / "side.h5"
    with OANetH5Writer(path) as w:
        for _ in range(6):
            x, ys, R, t = random_pair(rng, 64, 0.5)
            K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
            w.append(x, ys, R, t, rng.random(64), np.zeros(64), K, K,
                     angles=rng.uniform(-180, 180, 64), log_scales=rng.normal(0, 0.5, 64))
    base = dict(train=str(path), val=str(path), variant="full", steps=2, batch_size=2, num_corr=48, warmup=1,
                decay_every=3, geo_start=5, val_every=2, val_pairs=2, workers=0, model_overrides=TINY)
    train(TrainConfig(out=str(tmp_path / "plain"), **base), progress=False)
    export_weights(tmp_path / "plain" / "last.pt", tmp_path / "plain.pt")
    train(TrainConfig(out=str(tmp_path / "side"), side="ratio,angle,scale", init=str(tmp_path / "plain.pt"), **base),
          progress=False)
    export_weights(tmp_path / "side" / "last.pt", tmp_path / "side.pt")
    pruner = Pruner(tmp_path / "side.pt")
    assert pruner.cfg.side_info == "ratio,angle,scale" and pruner.cfg.side_channels == 4
    res = subprocess.run([sys.executable, "-m", "sfmcli", "pose-eval", "--hdf5", str(path), "--methods",
                          "sfmamba+poselib", "--weights", f"sfmamba={tmp_path / 'side.pt'}", "--limit", "3"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    bare = write_synthetic_h5(tmp_path / "bare.h5", 2, n=40)
    res = subprocess.run([sys.executable, "-m", "sfmcli", "pose-eval", "--hdf5", str(bare), "--methods",
                          "sfmamba", "--weights", f"sfmamba={tmp_path / 'side.pt'}"], capture_output=True, text=True)
    assert res.returncode == 2 and "orientations and sizes" in res.stderr and "Traceback" not in res.stderr
    with pytest.raises(InputError, match="side information"):  # a run is resumed with its own side information
        train(TrainConfig(out=str(tmp_path / "side"), **base), resume=True, progress=False)


def test_average_checkpoints_is_the_mean_of_the_snapshots(tmp_path):
    """benchmarks/training/average_checkpoints.py: every float tensor the mean of the snapshots', integer buffers
    and the rest from the last; snapshots of another configuration are refused with one line."""
    from benchmarks.training.average_checkpoints import average

    root = Path(__file__).resolve().parents[1]
    base = read_checkpoint(root / "weights" / "full.pt")
    paths = []
    for i, shift in enumerate((0.0, 1.0, 5.0)):
        ckpt = {**base, "step": 100 * i, "model": {k: v + shift if v.is_floating_point() else v + i
                                                     for k, v in base["model"].items()}}
        paths.append(tmp_path / f"snap{i}.pt")
        torch.save(ckpt, paths[-1])
    out = average([str(p) for p in paths])
    assert out["averaged_steps"] == [0, 100, 200] and out["step"] == 200
    for k, v in base["model"].items():
        expected = v + 2.0 if v.is_floating_point() else v + 2
        assert torch.allclose(out["model"][k], expected.to(v.dtype), atol=1e-5), k
    torch.save({**read_checkpoint(root / "weights" / "full_side.pt"), "step": 300}, tmp_path / "other.pt")
    with pytest.raises(SystemExit, match="not of one model"):
        average([str(paths[0]), str(tmp_path / "other.pt")])
