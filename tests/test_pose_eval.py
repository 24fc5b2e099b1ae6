"""Pose benchmark: exact correspondences give near-zero error; OANet dumps; CLI outputs and error messages."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfmcli.datasets.oanet_h5 import OANetH5Writer
from sfmcli.datasets.pairs import PairGT, write_pairs
from sfmcli.errors import InputError
from sfmcli.evaluation.methods import MethodRunner, parse_method, parse_methods, parse_weights
from sfmcli.evaluation.pose import evaluate_h5, evaluate_pairs
from sfmcli.features import Features
from sfmcli.pipeline import MatchConfig
from tests.synthetic import random_pair

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
CLASSICAL = "ransac,magsac,gc-ransac"


def exact_views(seed: int, n: int = 300, outliers: float = 0.3):
    """Two Features of the same random 3D points (identical descriptors, image 1 in shuffled order, a fraction
    of image-1 positions replaced by random ones) and the pose (R, t) mapping camera 0 to camera 1."""
    rng = np.random.default_rng(seed)
    R = cv2.Rodrigues(np.array([0.05, 0.25, -0.03]) + rng.normal(0, 0.02, 3))[0]
    t = np.array([-1.0, 0.1, 0.2]) + rng.normal(0, 0.05, 3)
    X = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(5, 10, n)]

    def project(P: np.ndarray) -> np.ndarray:
        x = P @ K.T
        return x[:, :2] / x[:, 2:]

    kp0, kp1 = project(X), project(X @ R.T + t)
    bad = rng.random(n) < outliers
    kp1[bad] = rng.uniform((0, 0), (640, 480), (int(bad.sum()), 2))
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    perm = rng.permutation(n)

    def feats(kp, d):
        m = len(kp)
        return Features(kp.astype(np.float32), d, np.ones(m, np.float32), np.full(m, 4.0, np.float32),
                        np.zeros(m, np.float32), (640, 480))

    return feats(kp0, desc), feats(kp1[perm], desc[perm]), R, t


class FakeCache:
    """Stands in for FeatureCache: features by image file name."""

    def __init__(self, features: dict[str, Features]):
        self.features = features
        self.hits = self.misses = 0

    def get(self, path) -> Features:
        return self.features[Path(path).name]


@pytest.fixture(scope="module")
def exact_pairs(tmp_path_factory) -> tuple[Path, Path, FakeCache]:
    root = tmp_path_factory.mktemp("pairs")
    (root / "images").mkdir()
    feats, pairs = {}, []
    for i in range(3):
        f0, f1, R, t = exact_views(i)
        names = (f"{i}a.png", f"{i}b.png")
        feats.update(zip(names, (f0, f1), strict=True))
        for name in names:
            (root / "images" / name).write_bytes(b"")  # the fake cache never reads them
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        pairs.append(PairGT(*names, 0, 0, K, K, T))
    write_pairs(root / "pairs.txt", pairs)
    return root / "pairs.txt", root / "images", FakeCache(feats)


def write_h5(path: Path, pairs: int = 4, n: int = 300, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    with OANetH5Writer(path) as w:
        for _ in range(pairs):
            x, ys, R, t = random_pair(rng, n, inlier_ratio=0.5)
            w.append(x, ys, R, t, rng.random(n), np.zeros(n), K, K)
    return path


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", "pose-eval", *args], capture_output=True, text=True,
                          timeout=180)


def test_exact_pairs_near_zero_error(exact_pairs):
    pairs_file, images, cache = exact_pairs
    runner = MethodRunner(MatchConfig(ratio=0.8, confidence=0.99999))
    report = evaluate_pairs(pairs_file, images, parse_methods(CLASSICAL), runner, cache)
    assert report.num_pairs == 3
    for name in CLASSICAL.split(","):
        s = report.summary(name)
        assert s["median_err_deg"] < 0.2 and s["failures"] == 0, (name, s)
        assert s["auc@5"] > 95 and s["map@5"] == 100.0
        assert s["precision"] > 97 and s["recall"] > 90 and s["f1"] > 93, (name, s)


def test_h5_exact_correspondences(tmp_path):
    runner = MethodRunner(MatchConfig(confidence=0.99999))
    report = evaluate_h5(write_h5(tmp_path / "d.h5"), parse_methods(CLASSICAL), runner)
    data = report.to_json()
    assert data["pairs"] == 4 and list(data["methods"]) == CLASSICAL.split(",")
    for s in data["methods"].values():
        # random outliers that happen to lie near their epipolar line pull OpenCV's estimates a little
        assert s["median_err_deg"] < 0.5 and s["map@20"] == 100.0
        assert s["precision"] > 97 and s["recall"] > 97


def test_network_methods_with_a_checkpoint(tmp_path):
    from sfmcli.model import SFMambaNet, variant_config
    from sfmcli.pruner import save_checkpoint

    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, SFMambaNet(variant_config("baseline", dim=16, fourier_dim=8, num_clusters=8, knn=6,
                                                    resnet_blocks=1)), "baseline")
    weights = parse_weights([f"baseline={ckpt}"])
    methods = parse_methods("baseline,baseline+magsac", weights)
    assert [(m.variant, m.estimator) for m in methods] == [("baseline", "none"), ("baseline", "magsac")]
    runner = MethodRunner(MatchConfig(device="cpu"))
    report = evaluate_h5(write_h5(tmp_path / "d.h5", pairs=2), methods, runner)
    assert len(runner._pruners) == 1  # one Pruner shared by both methods
    for name in ("baseline", "baseline+magsac"):
        s = report.summary(name)
        assert len(report.outcomes[name]) == 2 and s["time_ms"] > 0
        assert 0 <= s["median_err_deg"] <= 180


def test_method_parsing_errors(tmp_path):
    with pytest.raises(InputError, match="unknown method 'nope'"):
        parse_method("nope")
    with pytest.raises(InputError, match="needs weights"):
        parse_method("lsga+magsac")
    with pytest.raises(InputError, match="NAME=PATH"):
        parse_weights(["sfmamba"])
    with pytest.raises(InputError, match="file not found"):
        parse_weights([f"sfmamba={tmp_path / 'missing.pt'}"])
    assert parse_method("mamba+lsga+gc-ransac", {"mamba+lsga": tmp_path}).variant == "mamba+lsga"
    assert parse_method("gms+magsac").gms


def test_cli_h5_outputs(tmp_path):
    h5 = write_h5(tmp_path / "d.h5", pairs=3)
    out = tmp_path / "out"
    res = run_cli("--hdf5", str(h5), "--methods", "magsac,gc-ransac", "--json", str(out / "p.json"), "--csv",
                  str(out / "p.csv"), "--plot", str(out / "p.png"))
    assert res.returncode == 0, res.stderr
    assert "gc-ransac" in res.stdout and "AUC@5" in res.stdout
    data = json.loads((out / "p.json").read_text())
    keys = {"auc@5", "auc@10", "auc@20", "map@5", "map@10", "map@20", "median_err_deg", "precision", "recall",
            "f1", "time_ms"}
    assert data["pairs"] == 3 and keys <= set(data["methods"]["magsac"])
    assert data["settings"] == {"geometry": "essential", "max_keypoints": 2000, "sift_max_size": 3200,
                                "sift_contrast": 0.04, "sift_keep": "scale", "ratio": 0.8, "threshold_px": 1.0,
                                "confidence": 0.99999, "max_iters": 10000, "seed": 0,
                                "reverify": True, "pruned_only": False, "prosac": True, "precision": "auto"}
    assert data["methods"]["gc-ransac"]["auc@5"] > 90
    assert len((out / "p.csv").read_text().splitlines()) == 1 + 2 * 3
    assert (out / "p.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("case", ["bad line", "no pairs file", "missing image", "two inputs", "gms on h5",
                                  "unknown method"])
def test_cli_errors(tmp_path, exact_pairs, case):
    pairs_file, images, _ = exact_pairs
    lines = pairs_file.read_text().splitlines()
    bad = tmp_path / "pairs.txt"
    bad.write_text(lines[0] + "\n" + " ".join(lines[1].split()[:10]) + "\n")
    args, message = {
        "bad line": (["--pairs", str(bad), "--images", str(images)], f"{bad}:2: expected"),
        "no pairs file": (["--pairs", str(tmp_path / "none.txt")], "pairs file not found"),
        "missing image": (["--pairs", str(pairs_file), "--images", str(tmp_path)], "image not found"),
        "two inputs": (["--pairs", str(pairs_file), "--hdf5", str(bad)], "exactly one of --pairs"),
        "gms on h5": (["--hdf5", str(write_h5(tmp_path / "d.h5", pairs=1)), "--methods", "gms+magsac"],
                      "cannot run on --hdf5"),
        "unknown method": (["--pairs", str(pairs_file), "--methods", "magsac,foo"], "unknown method 'foo'"),
    }[case]
    res = run_cli(*args)
    assert res.returncode == 2, res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("Error: ") and message in line, line


@pytest.mark.skipif(not (DATA / "fountain-P11" / "pairs_with_gt.txt").is_file(),
                    reason="development data ../shared/data/fountain-P11 not present")
def test_fountain_classical_smoke(tmp_path):
    root = DATA / "fountain-P11"
    res = run_cli("--pairs", str(root / "pairs_with_gt.txt"), "--limit", "3", "--methods", "magsac",
                  "--cache-dir", str(tmp_path), "--json", str(tmp_path / "f.json"))
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "f.json").read_text())["methods"]["magsac"]
    assert s["median_err_deg"] < 1.0 and s["map@10"] == 100.0 and not math.isnan(s["precision"])


def test_pairs_from_cameras_match_the_scene_pairs_file():
    """The example scene's cameras.txt gives back its pairs_with_gt.txt, and the gap window filters pairs."""
    from sfmcli.datasets.cameras import pairs_from_cameras, read_cameras
    from sfmcli.datasets.pairs import read_pairs

    scene = Path(__file__).resolve().parents[1] / "examples" / "scene"
    cams = read_cameras(scene / "cameras.txt")
    ref = read_pairs(scene / "pairs_with_gt.txt")
    pairs = pairs_from_cameras(cams)
    assert [(p.name0, p.name1) for p in pairs] == [(p.name0, p.name1) for p in ref]
    for p, r in zip(pairs, ref, strict=True):
        assert np.allclose(p.T_0to1, r.T_0to1, atol=1e-6) and np.allclose(p.K0, r.K0, atol=1e-6)
    wide = pairs_from_cameras(cams, min_gap=3)
    assert [(p.name0, p.name1) for p in wide] == [("0000.png", "0003.png"), ("0000.png", "0004.png"),
                                                   ("0001.png", "0004.png")]
    assert len(pairs_from_cameras(cams, 1, 1)) == 4
    with pytest.raises(InputError, match="no image pairs"):
        pairs_from_cameras(cams, min_gap=5)
    with pytest.raises(InputError, match="min gap"):
        pairs_from_cameras(cams, min_gap=3, max_gap=2)


def test_cli_cameras_with_gaps():
    scene = Path(__file__).resolve().parents[1] / "examples" / "scene"
    res = run_cli("--cameras", str(scene / "cameras.txt"), "--min-gap", "2", "--max-gap", "2", "--methods",
                  "magsac", "--no-cache")
    assert res.returncode == 0, res.stderr
    assert "3 pairs" in res.stdout and "gaps 2-2" in res.stdout
    both = run_cli("--cameras", str(scene / "cameras.txt"), "--pairs", str(scene / "pairs_with_gt.txt"))
    assert both.returncode == 2 and "exactly one of" in both.stderr and "Traceback" not in both.stderr


def test_cli_pruned_only_and_no_reverify_reach_the_runs(tmp_path):
    h5 = write_h5(tmp_path / "d.h5", pairs=2)
    res = run_cli("--hdf5", str(h5), "--methods", "magsac", "--pruned-only", "--no-reverify", "--seed", "3",
                  "--json", str(tmp_path / "p.json"))
    assert res.returncode == 0, res.stderr
    settings = json.loads((tmp_path / "p.json").read_text())["settings"]
    assert settings["pruned_only"] is True and settings["reverify"] is False and settings["seed"] == 3


def test_the_oracle_uses_exactly_the_ground_truths_inliers(exact_pairs, tmp_path):
    """oracle: PoseLib on the matches within 2 px of the ground-truth epipolar geometry; its final inliers are among
    them (precision 100 %), it solves every exact pair, and it runs on OANet dumps too."""
    from sfmcli.evaluation.methods import oracle_inliers

    pairs_file, images, cache = exact_pairs
    runner = MethodRunner(MatchConfig(ratio=1.0, confidence=0.99999))
    report = evaluate_pairs(pairs_file, images, parse_methods("poselib,oracle"), runner, cache)
    s = report.summary("oracle")
    assert s["map@5"] == 100.0 and s["precision"] == 100.0 and s["median_err_deg"] < 0.2
    f0, f1, R, t = exact_views(0)
    kp = np.array([[100.0, 100.0], [200.0, 150.0]])
    E = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # pure x translation: epipolar lines y = y'
    moved = kp + np.array([[40.0, 2.5], [-30.0, 3.5]])  # Sampson distances 2.5 / sqrt(2) and 3.5 / sqrt(2) px
    np.testing.assert_array_equal(oracle_inliers(kp, moved, K, K, E), [True, False])
    h5 = evaluate_h5(write_h5(tmp_path / "d.h5"), parse_methods("oracle"), runner)
    assert h5.summary("oracle")["map@20"] == 100.0
    with pytest.raises(InputError, match="ground-truth"):
        runner.match(parse_method("oracle"), f0, f1, K, K)
