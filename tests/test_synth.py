"""Tests for sfmcli.synth: renderer ground truth (projection + epipolar checks with real SIFT), scene
writing, HPatches-layout sets, training-pair generation (determinism, resume) and the CLI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfmcli.datasets.oanet_h5 import OANetH5
from sfmcli.datasets.pairs import read_pairs
from sfmcli.errors import InputError
from sfmcli.features import extract_sift
from sfmcli.geometry import essential_from_pose, normalize_keypoints, symmetric_epipolar_distance
from sfmcli.matching import match_nn
from sfmcli.synth.dataset import generate_dataset
from sfmcli.synth.hpatches import write_hpatches
from sfmcli.synth.render import render_scene, write_scene

SIZE = (320, 240)


def gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


@pytest.mark.parametrize("layout", ["indoor", "outdoor"])
def test_render_ground_truth(layout):
    scene = render_scene(3, num_views=2, image_size=SIZE, layout=layout, max_rotation_deg=12)
    c0, c1 = scene.cameras
    T = scene.relative_pose(0, 1)
    E = essential_from_pose(T[:3, :3], T[:3, 3])
    f0, f1 = (extract_sift(gray(img), 1000) for img in scene.images)
    m = match_nn(f0.descriptors, f1.descriptors, ratio=0.8)
    k0, k1 = f0.keypoints[m.idx0], f1.keypoints[m.idx1]
    # true correspondences: lift keypoints of view 0 with the rendered depth, project into view 1
    px = np.round(k0).astype(int)
    depth = scene.depths[0][px[:, 1], px[:, 0]]
    assert np.isfinite(depth).mean() > 0.5
    fin = np.isfinite(depth)
    proj, z1 = c1.project(c0.unproject(k0[fin], depth[fin]))
    assert np.all(z1 > 0)
    ys_true = symmetric_epipolar_distance(normalize_keypoints(k0[fin], c0.K), normalize_keypoints(proj, c1.K), E)
    assert ys_true.max() < 1e-12
    # SIFT matches land where the ground truth says, to a fraction of a pixel
    err = np.linalg.norm(proj - k1[fin], axis=1)
    good = err < 2.0
    assert good.sum() >= 40
    assert np.median(err[good]) < 0.6
    ys = symmetric_epipolar_distance(normalize_keypoints(k0, c0.K), normalize_keypoints(k1, c1.K), E)
    assert (ys < 1e-4).sum() >= 40
    assert np.all(ys[fin][good] < 1e-3)


def test_render_deterministic_and_options():
    a = render_scene(7, num_views=2, image_size=(96, 64))
    b = render_scene(7, num_views=2, image_size=(96, 64))
    c = render_scene(8, num_views=2, image_size=(96, 64))
    assert a.images[0].shape == (64, 96, 3) and a.images[0].dtype == np.uint8
    np.testing.assert_array_equal(a.images[1], b.images[1])
    assert not np.array_equal(a.images[0], c.images[0])
    with pytest.raises(InputError, match="layout"):
        render_scene(0, layout="space")
    with pytest.raises(InputError, match="textures folder not found"):
        render_scene(0, textures="/nonexistent/textures")


def test_render_custom_textures(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"t{i}.png"), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    scene = render_scene(1, num_views=1, image_size=(80, 60), textures=tmp_path)
    assert scene.images[0].shape == (60, 80, 3)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no images"):
        render_scene(1, textures=empty)


def test_write_scene_files(tmp_path):
    scene = render_scene(2, num_views=3, image_size=(96, 72))
    out = write_scene(scene, tmp_path / "scene")
    assert sorted(p.name for p in (out / "images").iterdir()) == ["0000.png", "0001.png", "0002.png"]
    rows = [line.split() for line in (out / "cameras.txt").read_text().splitlines() if not line.startswith("#")]
    assert len(rows) == 3 and all(len(r) == 1 + 4 + 9 + 3 + 2 for r in rows)
    cams = {r[0]: r for r in rows}
    pairs = read_pairs(out / "pairs_with_gt.txt")
    assert [(p.name0, p.name1) for p in pairs] == [("0000.png", "0001.png"), ("0000.png", "0002.png"),
                                                   ("0001.png", "0002.png")]
    for p in pairs:
        c0, c1 = (np.array(cams[n][1:], float) for n in (p.name0, p.name1))
        R0, t0, R1, t1 = c0[4:13].reshape(3, 3), c0[13:16], c1[4:13].reshape(3, 3), c1[13:16]
        np.testing.assert_allclose(p.R, R1 @ R0.T, atol=1e-7)
        np.testing.assert_allclose(p.t, t1 - R1 @ R0.T @ t0, atol=1e-6)
        np.testing.assert_allclose(p.K0[[0, 1, 0, 1], [0, 1, 2, 2]], c0[:4], atol=1e-6)
        assert cv2.imread(str(out / "images" / p.name0)).shape == (72, 96, 3)


def test_hpatches_layout_and_homographies(tmp_path):
    folders = write_hpatches(tmp_path / "hp", num_sequences=1, seed=0, size=(160, 120))
    assert sorted(f.name[:2] for f in folders) == ["i_", "v_"]
    for folder in folders:
        files = sorted(p.name for p in folder.iterdir())
        assert files == sorted([f"{k}.ppm" for k in range(1, 7)] + [f"H_1_{k}" for k in range(2, 7)])
        img1 = cv2.imread(str(folder / "1.ppm"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        assert img1.shape == (120, 160)
        for k in range(2, 7):
            H = np.loadtxt(folder / f"H_1_{k}")
            assert H.shape == (3, 3)
            if folder.name.startswith("i_"):
                assert np.abs(H - np.eye(3)).max() < 0.05 * 160
            imgk = cv2.imread(str(folder / f"{k}.ppm"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
            warped = cv2.warpPerspective(img1, H, (160, 120))
            valid = cv2.warpPerspective(np.ones_like(img1), H, (160, 120)) > 0.99
            valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            corr = np.corrcoef(warped[valid], imgk[valid])[0, 1]
            # viewpoint: the warp explains the image; illumination: strong lighting changes on the same view
            assert corr > (0.95 if folder.name.startswith("v_") else 0.5)


def test_generate_dataset_deterministic_and_resumable(tmp_path):
    kwargs = {"seed": 5, "workers": 1, "width_range": (256, 320), "max_keypoints": 500}
    whole = generate_dataset(tmp_path / "a.h5", 3, **kwargs)
    assert whole.total == 3 and whole.written == 3
    generate_dataset(tmp_path / "b.h5", 2, **kwargs)
    resumed = generate_dataset(tmp_path / "b.h5", 3, **kwargs)
    assert resumed.total == 3 and resumed.written == 1
    a, b = OANetH5(tmp_path / "a.h5"), OANetH5(tmp_path / "b.h5")
    assert len(a) == len(b) == 3
    items = [a[i] for i in range(3)]
    for i, item in enumerate(items):
        np.testing.assert_array_equal(item["xs"], b[i]["xs"])
        n = len(item["xs"])
        assert item["ys"].shape == (n,) and item["ratios"].shape == (n,) and item["mutuals"].shape == (n,)
        assert np.all(item["ratios"] <= 1) and set(np.unique(item["mutuals"])) <= {0.0, 1.0}
        assert (item["ys"] < 1e-4).sum() >= 15
        np.testing.assert_allclose(np.linalg.norm(item["t"]), 1.0)
        # the labels are the epipolar distances of the stored coordinates under the stored pose
        ys = symmetric_epipolar_distance(item["xs"][:, :2], item["xs"][:, 2:],
                                         essential_from_pose(item["R"], item["t"]))
        np.testing.assert_allclose(item["ys"], ys, rtol=1e-3, atol=1e-7)
    a.close()
    b.close()
    with pytest.raises(InputError, match="seed"):
        generate_dataset(tmp_path / "a.h5", 4, **{**kwargs, "seed": 6})
    with pytest.raises(InputError, match="--sift-keep scale"):
        generate_dataset(tmp_path / "a.h5", 4, **{**kwargs, "sift_keep": "response"})
    with pytest.raises(InputError, match="--sift-keep must be one of"):
        generate_dataset(tmp_path / "c.h5", 1, **{**kwargs, "sift_keep": "size"})


def test_generate_dataset_survives_failing_attempts(tmp_path, monkeypatch):
    import sfmcli.synth.dataset as dataset

    calls = []

    def flaky(seed, *args):
        calls.append(seed)
        if len(calls) % 2:
            raise RuntimeError("boom")
        return {"xs": np.zeros((20, 4)), "ys": np.zeros(20), "R": np.eye(3), "t": np.ones(3),
                "ratios": np.ones(20), "mutuals": np.ones(20), "K0": np.eye(3), "K1": np.eye(3)}

    monkeypatch.setattr(dataset, "make_pair", flaky)
    stats = dataset.generate_dataset(tmp_path / "d.h5", 3, workers=1)
    assert stats.total == 3 and stats.failed == 3 and stats.skipped == 3 and stats.attempts == 6
    monkeypatch.setattr(dataset, "make_pair", lambda *a: (_ for _ in ()).throw(ValueError("always")))
    with pytest.raises(RuntimeError, match="always"):
        dataset.generate_dataset(tmp_path / "e.h5", 3, workers=1)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", "synth", *args], capture_output=True, text=True,
                          timeout=120)


def test_cli_scene_hpatches(tmp_path):
    res = run_cli("scene", "-o", str(tmp_path / "s"), "--views", "2", "--size", "64x48", "--seed", "1")
    assert res.returncode == 0, res.stderr
    assert len(read_pairs(tmp_path / "s" / "pairs_with_gt.txt")) == 1
    res = run_cli("hpatches", "-o", str(tmp_path / "h"), "--sequences", "1", "--size", "64x48")
    assert res.returncode == 0, res.stderr
    assert len(list((tmp_path / "h").iterdir())) == 2


def test_cli_dataset(tmp_path):
    res = run_cli("dataset", "-o", str(tmp_path / "d.h5"), "--pairs", "2", "--workers", "2", "--max-keypoints", "300",
                  "--widths", "256-320")
    assert res.returncode == 0, res.stderr
    assert "pairs/min" in res.stdout and len(OANetH5(tmp_path / "d.h5")) == 2
    res = run_cli("dataset", "-o", str(tmp_path / "d.h5"), "--widths", "300")
    assert res.returncode == 2 and "Error: --widths" in res.stderr


def test_cli_errors(tmp_path):
    res = run_cli("scene", "-o", str(tmp_path / "s"), "--size", "640by480")
    assert res.returncode == 2 and "Error: --size" in res.stderr and "Traceback" not in res.stderr
    res = run_cli("dataset", "-o", str(tmp_path / "d.h5"), "--pairs", "1", "--textures", str(tmp_path / "none"))
    assert res.returncode == 2 and "textures folder not found" in res.stderr
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    res = run_cli("dataset", "-o", str(tmp_path / "junk.h5"), "--pairs", "1", "--workers", "1")
    assert res.returncode == 2 and "junk.h5" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize("under", ["/dev/null", "a-file"])
def test_cli_scene_under_a_file_is_one_error_line(tmp_path, under):
    """An output folder below a file (/dev/null/x, or a regular file's path) is one `Error:` line, exit 2."""
    (tmp_path / "a-file").write_text("keep me")
    out = Path(under if under.startswith("/") else tmp_path / under) / "x"
    res = run_cli("scene", "-o", str(out), "--views", "2", "--size", "64x48")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.startswith("Error: ") and len(res.stderr.strip().splitlines()) == 1
    assert str(out) in res.stderr and "is a file, not a folder" in res.stderr
    assert (tmp_path / "a-file").read_text() == "keep me"
