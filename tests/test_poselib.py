"""PoseLib as the robust estimator of every command: the pipeline (essential with the cameras' K, fundamental,
homography, re-verification and the competition with the unpruned model), the benchmarks' methods, and the
CLIs (match, match-pairs, colmap, pose-eval) through subprocess, against synthetic ground truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from sfmcli import geometry as g
from sfmcli.cli.match_pairs import ESTIMATOR_CHOICES
from sfmcli.errors import InputError
from sfmcli.evaluation.methods import parse_method
from sfmcli.pipeline import ESTIMATORS, MatchConfig, match_features, match_images
from sfmcli.synth.render import render_scene, write_scene
from tests.test_pipeline import FakePruner, corner_error, write_plane_pair
from tests.test_pipeline import scene as scene  # noqa: F401 - the shared fixture


def sfmcli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sfmcli", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """A rendered scene (5 views, 320x240): images/, cameras.txt, pairs_with_gt.txt and an hloc pairs.txt."""
    from sfmcli.datasets.pairs import read_pairs

    out = tmp_path_factory.mktemp("scene")
    write_scene(render_scene(1, num_views=5, image_size=(320, 240), max_rotation_deg=20), out)
    lines = [f"{p.name0} {p.name1}" for p in read_pairs(out / "pairs_with_gt.txt")]
    (out / "pairs.txt").write_text("\n".join(lines) + "\n")
    return out


def test_the_cli_offers_every_estimator_of_the_pipeline():
    assert ESTIMATOR_CHOICES == ESTIMATORS and "poselib" in ESTIMATORS


@pytest.mark.parametrize("geometry_name", ["essential", "fundamental"])
def test_pose_without_pruning(scene, geometry_name):  # noqa: F811
    K = scene["K"]
    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(geometry=geometry_name, prune=False,
                                                                     estimator="poselib"))
    assert res.ok, res.status
    assert res.num_inliers >= 195 and res.model_from == "all matches"
    assert max(g.pose_error(scene["R"], scene["t"], res.R, res.t)) < 0.5
    assert res.inliers[res.matches[:, 0] < 200].mean() > 0.97
    if geometry_name == "essential":  # the pose is PoseLib's own: E = [t]_x R
        E = res.E / np.linalg.norm(res.E) * np.sqrt(2)
        E_pose = g.essential_from_pose(res.R, res.t)
        assert min(np.abs(E - E_pose).max(), np.abs(E + E_pose).max()) < 1e-6


def test_homography_on_warped_plane(tmp_path):
    res = match_images(*write_plane_pair(tmp_path), MatchConfig(geometry="homography", prune=False,
                                                                 estimator="poselib", seed=4))
    assert res.ok and res.num_inliers > 100 and res.H[2, 2] == pytest.approx(1.0)
    assert corner_error(res.H) < 1.0


def test_reverification_and_competition_use_poselib(scene):  # noqa: F811
    """A pruner that keeps only 40 true matches: PoseLib on them, then on all matches verified against that
    model (re-verification), then the model from all matches competes; every inlier is found again."""
    K = scene["K"]
    inv = np.argsort(scene["perm"])

    def prob_of(x):
        return np.r_[np.ones(40), np.zeros(len(x) - 40)].astype(np.float32)

    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(estimator="poselib", pruned_only=True),
                         pruner=FakePruner(prob_of))
    assert res.ok and res.num_kept == 40 and res.model_from == "re-verified"
    assert res.num_inliers >= 195 and max(g.pose_error(scene["R"], scene["t"], res.R, res.t)) < 0.5
    assert (inv[res.matches[:, 1]] >= 0).all()
    lost = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False, estimator="poselib"),
                          pruner=FakePruner(lambda x: np.linspace(1, 0, len(x)).astype(np.float32)))
    assert lost.ok and lost.num_inliers >= 195  # whatever the pruner kept, the final model has every inlier


@pytest.mark.parametrize("kwargs, option", [({"seed": -1}, "--seed"), ({"seed": 2**31}, "--seed"),
                                            ({"confidence": 0.0}, "--confidence"),
                                            ({"confidence": 1.5}, "--confidence"), ({"max_iters": 0}, "--max-iters")])
def test_settings_poselib_refuses_are_user_errors(kwargs, option):
    with pytest.raises(InputError, match=option):
        MatchConfig(estimator="poselib", **kwargs).validate()


def test_a_missing_poselib_is_a_user_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "poselib", None)  # import poselib now raises ImportError
    with pytest.raises(InputError, match="pip install poselib"):
        g.estimate_homography(np.zeros((10, 2)), np.ones((10, 2)), "poselib")


def test_benchmark_methods():
    assert (parse_method("poselib").estimator, parse_method("poselib").is_network) == ("poselib", False)
    net = parse_method("sfmamba+poselib")
    assert (net.variant, net.estimator) == ("sfmamba", "poselib")


def test_match_cli(tmp_path):
    p0, p1 = write_plane_pair(tmp_path)
    out = tmp_path / "m.json"
    proc = sfmcli("match", p0, p1, "--prune", "never", "--geometry", "homography", "--estimator", "poselib",
                  "--json", out)
    assert proc.returncode == 0, proc.stderr
    assert "PoseLib" in proc.stdout
    data = json.loads(out.read_text())
    assert data["estimator"] == "poselib" and data["num_inliers"] > 100
    assert corner_error(np.array(data["H"])) < 1.0
    proc = sfmcli("match", p0, p1, "--prune", "never", "--estimator", "poselib", "--seed", "-1")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == ["Error: --seed must be in [0, 2147483647], got -1"]


def test_match_pairs_cli_geometries_agree_with_gt(rendered, tmp_path):
    from sfmcli import batch
    from sfmcli.datasets.pairs import read_pairs

    out = tmp_path / "m.h5"
    proc = sfmcli("match-pairs", "--pairs", rendered / "pairs.txt", "--images", rendered / "images", "-o", out,
                  "--prune", "never", "--estimator", "poselib", "--max-keypoints", "800", "--workers", "1", "-q",
                  "--cache-dir", tmp_path / "cache")
    assert proc.returncode == 0, proc.stderr
    with h5py.File(out, "r") as fm, h5py.File(batch.features_path_for(out), "r") as ff:
        assert json.loads(fm.attrs["sfmcli_settings"])["estimator"] == "poselib"
        for p in read_pairs(rendered / "pairs_with_gt.txt"):
            group = fm[batch.pair_key(p.name0, p.name1)]
            assert group.attrs["status"] == "ok"
            m0 = group["matches0"][()]
            valid = m0 > -1
            assert valid.sum() >= 30
            # its inliers satisfy the ground-truth epipolar geometry (Sampson error in pixels)
            x0 = g.normalize_keypoints(ff[p.name0]["keypoints"][()][valid].astype(np.float64), p.K0)
            x1 = g.normalize_keypoints(ff[p.name1]["keypoints"][()][m0[valid]].astype(np.float64), p.K1)
            err_px = np.sqrt(g.sampson_distance(x0, x1, g.essential_from_pose(p.R, p.t))) * p.K0[0, 0]
            assert np.median(err_px) < 1.0 and np.mean(err_px < 3.0) > 0.8
    proc = sfmcli("match-pairs", "--pairs", rendered / "pairs.txt", "--images", rendered / "images", "-o",
                  tmp_path / "x.h5", "--estimator", "poselib", "--seed", "-3", "--prune", "never")
    assert proc.returncode == 2 and proc.stderr.startswith("Error: --seed") and "Traceback" not in proc.stderr


def test_colmap_cli_registers_every_view(rendered, tmp_path):
    out = tmp_path / "out"
    proc = sfmcli("colmap", rendered / "images", "-o", out, "--prune", "never", "--estimator", "poselib",
                  "--camera-mode", "single", "--max-keypoints", "1000", "--workers", "1", "-q",
                  "--gt-cameras", rendered / "cameras.txt", "--json", out / "s.json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "s.json").read_text())
    assert summary["registered_images"] == 5 and summary["verified_pairs"] >= 8
    # relative rotations of all camera pairs (the absolute ones share an offset from the prior principal point)
    assert summary["gt_alignment"]["relative_rotation_error_deg"]["max"] < 1.0


def test_pose_eval_cli(rendered, tmp_path):
    out = tmp_path / "p.json"
    proc = sfmcli("pose-eval", "--pairs", rendered / "pairs_with_gt.txt", "--methods", "magsac,poselib",
                  "--max-keypoints", "800", "--no-cache", "--json", out)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert list(data["methods"]) == ["magsac", "poselib"] and data["pairs"] == 10
    assert data["methods"]["poselib"]["failures"] == 0 and data["methods"]["poselib"]["auc@20"] > 50
    proc = sfmcli("pose-eval", "--pairs", rendered / "pairs_with_gt.txt", "--methods", "poselib",
                  "--confidence", "2", "--no-cache")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["Error: --confidence must be in (0, 1], got 2.0"]


def test_progressive_sampling_follows_the_order_of_the_matches():
    """PROSAC draws its samples from the first matches first: with 85 % outliers, ordered inliers first, it finds
    the pose in 10 iterations where uniform sampling does not; OpenCV's estimators have no such option here."""
    rng = np.random.default_rng(3)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    R = cv2.Rodrigues(np.array([0.02, 0.2, 0.0]))[0]
    t = np.array([1.0, 0.1, 0.2]) / np.linalg.norm([1.0, 0.1, 0.2])
    X = np.c_[rng.uniform(-2, 2, (60, 2)), rng.uniform(4, 8, 60)]
    kp0 = (X @ K.T)[:, :2] / X[:, 2:]
    x1 = (X @ R.T + t) @ K.T
    kp1 = x1[:, :2] / x1[:, 2:]
    kp0 = np.r_[kp0, rng.uniform(0, [640, 480], (340, 2))]
    kp1 = np.r_[kp1, rng.uniform(0, [640, 480], (340, 2))]
    E, mask = g.estimate_relative_pose(kp0, kp1, K, K, "poselib", 1.0, 0.9999, 10, 0, 10, progressive=True)
    assert E is not None and mask[:60].all() and mask[60:].mean() < 0.05
    # uniform samples are all-inlier with probability 0.15^5 per iteration: 10 iterations find nothing
    _, uniform = g.estimate_relative_pose(kp0, kp1, K, K, "poselib", 1.0, 0.9999, 10, 0, 10)
    assert uniform[:60].sum() < 30
    R_est, t_est, _ = g.recover_pose(E, g.normalize_keypoints(kp0, K), g.normalize_keypoints(kp1, K), mask)
    assert max(g.pose_error(R, t, R_est, t_est)) < 0.5
    with pytest.raises(ValueError, match="PoseLib"):
        g.estimate_relative_pose(kp0, kp1, K, K, "magsac", 1.0, progressive=True)


def test_prosac_samples_the_pruned_matches_in_the_order_of_the_pruner(scene, monkeypatch):  # noqa: F811
    """The pruned and re-verified fits get their matches best probability first and sample them by PROSAC; the
    competing classical fit and --no-prosac sample uniformly; the pose is right either way."""
    K = scene["K"]
    E_gt = g.essential_from_pose(scene["R"], scene["t"])
    calls = []
    fit = g.estimate_relative_pose

    def recording(kp0, kp1, *args, **kwargs):
        calls.append((kp0.copy(), kwargs.get("progressive", False)))
        return fit(kp0, kp1, *args, **kwargs)

    monkeypatch.setattr(g, "estimate_relative_pose", recording)
    rng = np.random.default_rng(0)

    def prob_of(x):  # every other true match kept, with varied confidence; the rest dropped
        true = g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) < 1e-8
        return np.where(true & (np.cumsum(true) % 2 == 0), rng.uniform(0.5, 1.0, len(x)), 0.1).astype(np.float32)

    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False), pruner=FakePruner(prob_of))
    assert res.ok and res.model_from == "re-verified" and len(calls) >= 3
    kept = np.flatnonzero(res.pruned)
    first = kept[np.argsort(-res.prob[kept], kind="stable")]
    assert np.array_equal(calls[0][0], res.keypoints0[res.matches[first, 0]]) and calls[0][1]
    assert all(progressive for _, progressive in calls[:-1]) and not calls[-1][1]  # the competitor: uniform
    assert max(g.pose_error(scene["R"], scene["t"], res.R, res.t)) < 1.0
    calls.clear()
    uniform = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False, prosac=False),
                             pruner=FakePruner(prob_of))
    assert not any(progressive for _, progressive in calls)
    assert np.array_equal(calls[0][0], res.keypoints0[res.matches[kept, 0]])  # in match order
    assert max(g.pose_error(scene["R"], scene["t"], uniform.R, uniform.t)) < 1.0
    fundamental = g.estimate_fundamental

    def recording_f(kp0, kp1, *args, **kwargs):
        calls.append((kp0.copy(), kwargs.get("progressive", False)))
        return fundamental(kp0, kp1, *args, **kwargs)

    monkeypatch.setattr(g, "estimate_fundamental", recording_f)
    calls.clear()
    match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False, geometry="fundamental"),
                   pruner=FakePruner(prob_of))
    assert calls and not any(progressive for _, progressive in calls)  # PROSAC was measured for E only


def test_a_ctrl_c_during_poselibs_import_stays_an_interrupt(monkeypatch):
    """A stop signal that lands while PoseLib's extension initialises reaches the import wrapped in PoseLib's own
    RuntimeError (ImportError inside): it must surface as KeyboardInterrupt, so that the command saves its work and
    exits 130, not with a traceback."""
    import builtins
    import sys

    from sfmcli import geometry

    real = builtins.__import__

    def interrupted_import(name, *args, **kwargs):
        if name != "poselib":
            return real(name, *args, **kwargs)
        try:
            raise KeyboardInterrupt("SIGINT")
        except KeyboardInterrupt as stop:
            try:
                raise ImportError("initialization failed") from stop
            except ImportError:
                raise RuntimeError("Cannot import the C++ backend poselib._core.")  # noqa: B904 - as PoseLib does

    monkeypatch.delitem(sys.modules, "poselib", raising=False)
    monkeypatch.setattr(builtins, "__import__", interrupted_import)
    with pytest.raises(KeyboardInterrupt):
        geometry._poselib()
