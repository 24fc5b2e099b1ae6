"""sfmcli.pipeline on synthetic ground truth: a textured plane warped by a known homography (real SIFT), and
synthetic features of a 3D scene (exact descriptors) for the essential / fundamental / pruned paths."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfmcli import geometry as g
from sfmcli.errors import InputError
from sfmcli.features import Features
from sfmcli.pipeline import MatchConfig, inlier_spread, match_features, match_images

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
H_GT = np.array([[0.9, 0.08, 30.0], [-0.06, 0.95, 20.0], [2e-4, -1e-4, 1.0]])


def textured_image(w: int = 480, h: int = 360, seed: int = 0) -> np.ndarray:
    """(h, w) uint8 image of random blurred discs and boxes: plenty of distinctive SIFT keypoints."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 120, np.uint8)
    for _ in range(250):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        colour = int(rng.integers(0, 256))
        if rng.random() < 0.5:
            cv2.circle(img, c, int(rng.integers(3, 25)), colour, -1)
        else:
            cv2.rectangle(img, c, (c[0] + int(rng.integers(4, 40)), c[1] + int(rng.integers(4, 40))), colour, -1)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


def write_plane_pair(folder: Path, seed: int = 0) -> tuple[Path, Path]:
    """Write a textured image and its warp by H_GT as PNGs; returns their paths."""
    img0 = textured_image(seed=seed)
    img1 = cv2.warpPerspective(img0, H_GT, (img0.shape[1], img0.shape[0]), borderValue=120)
    p0, p1 = folder / "plane0.png", folder / "plane1.png"
    cv2.imwrite(str(p0), img0)
    cv2.imwrite(str(p1), img1)
    return p0, p1


def corner_error(H: np.ndarray, H_ref: np.ndarray = H_GT, size=(480, 360)) -> float:
    """Mean distance in pixels between the image corners mapped by H and by H_ref."""
    w, h = size
    corners = np.array([[0.0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    return float(g.transfer_error(H, corners, cv2.perspectiveTransform(corners[None], H_ref)[0]).mean())


@pytest.fixture(scope="module")
def plane_pair(tmp_path_factory):
    return write_plane_pair(tmp_path_factory.mktemp("plane"))


def features_of(kpts: np.ndarray, desc: np.ndarray, size=(640, 480)) -> Features:
    n = len(kpts)
    return Features(kpts.astype(np.float32), desc.astype(np.float32), np.ones(n, np.float32),
                    np.ones(n, np.float32), np.zeros(n, np.float32), size)


@pytest.fixture(scope="module")
def scene():
    """Two views of 300 random 3D points (600 px focal, 640x480): 200 seen in both with identical
    descriptors, 100 per image unmatched; exact ground-truth pose."""
    rng = np.random.default_rng(0)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    R, _ = cv2.Rodrigues(np.array([0.02, 0.25, 0.03]))
    t = np.array([-1.0, 0.05, 0.1])
    t /= np.linalg.norm(t)
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(5, 9, 200)]
    x0 = X @ K.T
    x1 = (X @ R.T + t) @ K.T
    kp0 = np.r_[x0[:, :2] / x0[:, 2:], rng.uniform(0, [640, 480], (100, 2))]
    kp1 = np.r_[x1[:, :2] / x1[:, 2:], rng.uniform(0, [640, 480], (100, 2))]
    desc = rng.normal(size=(400, 128))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    perm = rng.permutation(300)  # image 1 lists its keypoints in another order
    f0 = features_of(kp0, desc[:300])
    f1 = features_of(kp1[perm], np.r_[desc[:200], desc[300:]][perm])
    return {"K": K, "R": R, "t": t, "f0": f0, "f1": f1, "perm": perm}


def test_homography_on_warped_plane(plane_pair):
    res = match_images(*plane_pair, MatchConfig(geometry="homography", prune=False))
    assert res.ok, res.status
    assert res.num_inliers > 100
    assert corner_error(res.H) < 1.0
    assert res.R is None and res.K0_source == "prior"
    assert set(res.timings_ms) == {"load", "features", "matching", "estimation", "total"}
    data = json.loads(json.dumps(res.to_json()))
    assert data["status"] == "ok" and data["num_inliers"] == res.num_inliers
    assert len(data["matches"]) == data["num_matches"] == len(data["inliers"])
    i0, i1, x0, y0, x1, y1 = data["matches"][0]
    np.testing.assert_allclose([x0, y0, x1, y1], np.r_[res.keypoints0[i0], res.keypoints1[i1]])
    for key in ("R", "t", "H", "K0", "K1", "num_keypoints", "num_pruned_kept", "prob", "intrinsics_source",
                "image_sizes", "rotation_deg", "timings_ms", "versions", "config"):
        assert key in data
    assert data["versions"]["opencv"] and data["config"]["geometry"] == "homography"


def test_max_size_scales_keypoints_and_K(plane_pair):
    K = np.array([[500.0, 0, 239.5], [0, 500.0, 179.5], [0, 0, 1]])
    res = match_images(*plane_pair, MatchConfig(geometry="homography", prune=False, max_size=240), K0=K, K1=K)
    assert res.ok and res.scales == (0.5, 0.5) and res.image_sizes == ((240, 180), (240, 180))
    np.testing.assert_allclose(res.K0, [[250, 0, 119.5], [0, 250, 89.5], [0, 0, 1]])
    assert res.keypoints0[:, 0].max() < 240
    S = np.array([[0.5, 0, -0.25], [0, 0.5, -0.25], [0, 0, 1]])  # full-size -> half-size pixels (cv2.resize)
    assert corner_error(res.H, S @ H_GT @ np.linalg.inv(S), (240, 180)) < 1.0


def test_sift_max_size_keeps_full_size_keypoints_and_geometry(plane_pair):
    res = match_images(*plane_pair, MatchConfig(geometry="homography", prune=False, sift_max_size=240))
    assert res.ok and res.scales == (1.0, 1.0) and res.image_sizes == ((480, 360), (480, 360))
    assert res.keypoints0[:, 0].max() > 400  # full-size pixels
    assert corner_error(res.H) < 1.5
    with pytest.raises(InputError, match="--sift-max-size must be positive"):
        MatchConfig(sift_max_size=-5).validate()


@pytest.mark.parametrize("geometry_name", ["essential", "fundamental"])
def test_essential_and_fundamental_without_pruning(scene, geometry_name):
    K = scene["K"]
    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(geometry=geometry_name, prune=False))
    assert res.ok, res.status
    assert len(res.matches) >= 200 and res.num_inliers >= 195
    assert max(g.pose_error(scene["R"], scene["t"], res.R, res.t)) < 1.0
    assert res.prob is None and res.pruned is None and "pruning" not in res.timings_ms
    if geometry_name == "fundamental":
        assert res.F is not None and res.E is not None
    true = res.matches[:, 0] < 200
    np.testing.assert_array_equal(scene["perm"][res.matches[true, 1]], res.matches[true, 0])


@dataclass
class FakeOutput:
    prob: np.ndarray
    model: np.ndarray | None
    verified: np.ndarray
    timings_ms: dict = field(default_factory=dict)


class FakePruner:
    """Stands in for sfmcli.pruner.Pruner: returns given probabilities and model, records its input."""

    def __init__(self, prob_of, model=None, verified_of=None, side_info=""):
        self.prob_of, self.model, self.verified_of = prob_of, model, verified_of
        self.cfg = type("Cfg", (), {"side_info": side_info})()
        self.calls = []

    def predict(self, x, geometry="essential", side=None):
        self.calls.append((x, geometry, side))
        verified = np.zeros(len(x), bool) if self.verified_of is None else self.verified_of(x)
        return FakeOutput(self.prob_of(x), self.model, verified)


def test_pruned_path_feeds_normalised_coords_and_uses_kept_matches(scene):
    K = scene["K"]
    E_gt = g.essential_from_pose(scene["R"], scene["t"])

    def prob_of(x):  # the "network" is right: high probability for the true matches
        return (g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) < 1e-8).astype(np.float32) * 0.9

    pruner = FakePruner(prob_of)
    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False, prune=True, reverify=False),
                         pruner=pruner)
    assert res.ok, res.status
    x, net_geometry, side = pruner.calls[0]
    assert net_geometry == "essential" and side is None and x.shape == (len(res.matches), 4)
    np.testing.assert_allclose(x[:, :2], g.normalize_keypoints(res.keypoints0[res.matches[:, 0]], K), atol=1e-5)
    assert res.num_kept == int((res.prob >= 0.5).sum()) >= 195
    assert not (res.inliers & ~res.pruned).any()  # the estimator only saw the kept matches
    assert max(g.pose_error(scene["R"], scene["t"], res.R, res.t)) < 1.0
    assert "pruning" in res.timings_ms
    assert res.to_json()["num_pruned_kept"] == res.num_kept


def test_weights_with_side_information_get_it_per_match(scene):
    """Weights trained with the ratio, orientation change and log size ratio get exactly those of each match."""
    K = scene["K"]
    pruner = FakePruner(lambda x: np.full(len(x), 0.9, np.float32), side_info="ratio,angle,scale")
    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False, prune=True), pruner=pruner)
    side = pruner.calls[0][2]
    i0, i1 = res.matches[:, 0], res.matches[:, 1]
    change = (scene["f1"].angles[i1] - scene["f0"].angles[i0] + 180) % 360 - 180
    assert side.shape == (len(res.matches), 4) and side.dtype == np.float32
    np.testing.assert_allclose(side[:, 0], res.ratio, atol=1e-6)
    np.testing.assert_allclose(side[:, 1:3], np.stack([np.cos(np.deg2rad(change)), np.sin(np.deg2rad(change))], 1),
                               atol=1e-5)
    np.testing.assert_allclose(side[:, 3], np.log(scene["f1"].sizes[i1] / scene["f0"].sizes[i0]), atol=1e-5)


def test_reverification_recovers_inliers_the_pruner_dropped(scene):
    """The pruner keeps only every other true match: the estimate from the kept ones, verified against all
    matches and re-estimated, counts the dropped true matches as inliers again (and no false ones)."""
    K = scene["K"]
    E_gt = g.essential_from_pose(scene["R"], scene["t"])

    def prob_of(x):
        true = g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) < 1e-8
        keep = true & (np.cumsum(true) % 2 == 0)
        return keep.astype(np.float32) * 0.9

    results = {rev: match_features(scene["f0"], scene["f1"], K, K,
                                   MatchConfig(gate=False, reverify=rev, pruned_only=True),
                                   pruner=FakePruner(prob_of)) for rev in (False, True)}
    true = g.symmetric_epipolar_distance(
        g.normalize_keypoints(results[True].keypoints0[results[True].matches[:, 0]], K),
        g.normalize_keypoints(results[True].keypoints1[results[True].matches[:, 1]], K), E_gt) < 1e-8
    without, with_ = results[False], results[True]
    assert without.num_inliers <= without.num_kept < 0.6 * true.sum()
    assert with_.num_inliers >= 0.95 * true.sum() and not (with_.inliers & ~true).any()
    assert without.model_from == "pruned" and with_.model_from == "re-verified"
    assert max(g.pose_error(scene["R"], scene["t"], with_.R, with_.t)) < 1.0


def test_poselib_minimum_of_iterations_is_lowered_in_the_pruned_pipeline_only(scene, monkeypatch):
    """The pruned and re-verified fits run PoseLib with PRUNED_MIN_ITERS and the competing classical fit with
    RIVAL_MIN_ITERS; the --no-prune path keeps PoseLib's default minimum."""
    from sfmcli import pipeline

    K = scene["K"]
    E_gt = g.essential_from_pose(scene["R"], scene["t"])
    calls: list[tuple[int, int | None]] = []
    fit = g.estimate_relative_pose

    def recording(kp0, *args, **kwargs):
        calls.append((len(kp0), args[-1]))
        return fit(kp0, *args, **kwargs)

    monkeypatch.setattr(g, "estimate_relative_pose", recording)

    def prob_of(x):
        true = g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) < 1e-8
        return (true & (np.cumsum(true) % 2 == 0)).astype(np.float32) * 0.9

    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False), pruner=FakePruner(prob_of))
    assert res.ok and len(calls) >= 3
    m = len(res.matches)
    assert calls[0] == (res.num_kept, pipeline.PRUNED_MIN_ITERS)  # the pruned fit
    assert all(minimum == pipeline.PRUNED_MIN_ITERS for _, minimum in calls[1:-1])  # re-verification rounds
    assert calls[-1] == (m, pipeline.RIVAL_MIN_ITERS)  # the competitor on all matches
    calls.clear()
    match_features(scene["f0"], scene["f1"], K, K, MatchConfig(prune=False))
    assert calls == [(m, None)]


def test_pruned_path_falls_back_to_top_k(scene):
    K = scene["K"]
    pruner = FakePruner(lambda x: np.linspace(0.4, 0.0, len(x)).astype(np.float32))
    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False, prune=True), pruner=pruner)
    assert res.num_kept == 16 and res.pruned[:16].all()


def test_estimator_none_uses_network_model(scene):
    K = scene["K"]
    E_gt = g.essential_from_pose(scene["R"], scene["t"])

    def verified_of(x):
        return g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) < 1e-8

    pruner = FakePruner(lambda x: np.full(len(x), 0.7, np.float32), model=E_gt, verified_of=verified_of)
    res = match_features(scene["f0"], scene["f1"], K, K,
                         MatchConfig(gate=False, estimator="none", geometry="fundamental"), pruner=pruner)
    assert res.ok and res.num_inliers >= 195 and res.model_from == "network"
    assert max(g.pose_error(scene["R"], scene["t"], res.R, res.t)) < 1e-3
    F = np.linalg.inv(K).T @ E_gt @ np.linalg.inv(K)
    np.testing.assert_allclose(res.F / np.linalg.norm(res.F), F / np.linalg.norm(F), atol=1e-12)


def test_estimator_irls_recovers_the_pose_from_a_wrong_network_model(scene):
    """The network's model is wrong, but its probabilities rank the true matches first: irls (no sampling) starts
    from its top matches too, refines, and recovers the pose; `none` keeps the wrong model."""
    K = scene["K"]
    E_gt = g.essential_from_pose(scene["R"], scene["t"])
    wrong = g.essential_from_pose(cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0], np.array([0.0, 1.0, 0.0]))

    def prob_of(x):
        return np.where(g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) < 1e-8, 0.6, 0.4).astype(np.float32)

    pruner = FakePruner(prob_of, model=wrong, verified_of=lambda x: np.ones(len(x), bool))
    results = {e: match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False, ratio=1.0, estimator=e),
                                 pruner=pruner) for e in ("none", "irls")}
    assert max(g.pose_error(scene["R"], scene["t"], results["none"].R, results["none"].t)) > 5.0
    irls = results["irls"]
    assert irls.ok and irls.model_from == "network" and irls.num_inliers >= 195
    assert max(g.pose_error(scene["R"], scene["t"], irls.R, irls.t)) < 0.5


def test_estimator_none_homography_converts_to_pixels(plane_pair):
    size = (480, 360)
    N = g.image_size_K(size)
    H_norm = np.linalg.inv(N) @ H_GT @ N  # what the network would return in normalised coordinates
    pruner = FakePruner(lambda x: np.ones(len(x), np.float32), model=H_norm,
                        verified_of=lambda x: np.ones(len(x), bool))
    res = match_images(*plane_pair, MatchConfig(gate=False, geometry="homography", estimator="none"), pruner=pruner)
    assert res.ok
    assert corner_error(res.H) < 1e-6
    x = pruner.calls[0][0]
    assert pruner.calls[0][1] == "homography" and np.abs(x).max() <= 1.0 + 1e-6


def test_failure_statuses(scene):
    K = scene["K"]
    cfg = MatchConfig(prune=False)
    few = features_of(scene["f0"].keypoints[:5], scene["f0"].descriptors[:5])
    res = match_features(few, scene["f1"], K, K, cfg)
    assert res.status == "too few keypoints in image 0 (5 < 8)" and not res.ok
    assert res.to_json()["num_matches"] == 0
    res = match_features(scene["f0"], few, K, K, cfg)
    assert res.status == "too few keypoints in image 1 (5 < 8)"
    unrelated = features_of(scene["f1"].keypoints[:50], np.random.default_rng(9).normal(size=(50, 128)))
    res = match_features(scene["f0"], unrelated, K, K, MatchConfig(prune=False, ratio=0.5))
    assert res.status.startswith("too few matches (") and res.status.endswith(" < 8)")
    same_spot = features_of(np.full((50, 2), 100.0), scene["f0"].descriptors[:50])
    res = match_features(same_spot, same_spot, K, K, cfg)
    assert res.status == "too few matches (1 < 8)"  # the one-to-one filter leaves one match per location
    res = match_features(same_spot, same_spot, K, K, dataclasses.replace(cfg, one_to_one=False))
    assert res.status == "estimation failed" and res.R is None and not res.inliers.any()


@pytest.mark.parametrize("kwargs, option", [({"estimator": "none", "prune": False}, "--estimator"),
                                            ({"ratio": 0.0}, "--ratio"), ({"threshold_px": -1}, "--threshold"),
                                            ({"geometry": "affine"}, "--geometry"),
                                            ({"max_keypoints": 2}, "--max-keypoints")])
def test_config_validation(kwargs, option):
    with pytest.raises(InputError, match=option):
        MatchConfig(**kwargs).validate()


def test_fountain_pose_against_ground_truth():
    pairs = DATA / "fountain-P11" / "pairs_with_gt.txt"
    if not pairs.is_file():
        pytest.skip(f"development data not found at {DATA}")
    p = pairs.read_text().split("\n")[0].split()
    K0, K1 = np.array(p[4:13], float).reshape(3, 3), np.array(p[13:22], float).reshape(3, 3)
    T = np.array(p[22:38], float).reshape(4, 4)
    images = DATA / "fountain-P11" / "images"
    res = match_images(images / p[0], images / p[1], MatchConfig(prune=False, max_size=512), K0=K0, K1=K1)
    assert res.ok and res.K0_source == "user" and res.K0[0, 0] == pytest.approx(K0[0, 0] / 2)
    assert max(g.pose_error(T[:3, :3], T[:3, 3], res.R, res.t)) < 5.0


def test_render_matches_colours_and_cap():
    from sfmcli.draw import GREEN, RED, render_matches

    rng = np.random.default_rng(0)
    img0, img1 = np.zeros((100, 150), np.uint8), np.zeros((200, 120, 3), np.uint8)  # different heights
    kp0, kp1 = rng.uniform(10, 90, (50, 2)), rng.uniform(10, 190, (50, 2))
    matches = np.c_[np.arange(50), rng.permutation(50)]
    inliers = np.arange(50) < 20
    canvas = render_matches(img0, img1, kp0, kp1, matches, inliers, max_lines=10, title_lines=["t"])
    assert canvas.shape == (200, 300 + 120, 3)  # image 0 scaled to the common height

    def count(colour):
        return int(np.all(canvas == colour, axis=2).sum())

    assert count(GREEN) > 0 and count(RED) > 0
    all_red = render_matches(img0, img1, kp0, kp1, matches, None)
    assert int(np.all(all_red == GREEN, axis=2).sum()) == 0
    none = render_matches(img0, img1, kp0, kp1, np.zeros((0, 2), int), np.zeros(0, bool))
    assert none.shape == canvas.shape


def test_a_model_from_all_matches_wins_when_the_pruner_lost_the_structure(scene):
    """A pruner that keeps only false matches: with --pruned-only the estimate is wrong; by default the model
    from all matches competes on MSAC score and the true pose is recovered."""
    K = scene["K"]
    E_gt = g.essential_from_pose(scene["R"], scene["t"])

    def prob_of(x):  # confidently wrong: high probability for every false match only
        return (g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) > 1e-6).astype(np.float32) * 0.9

    results = {only: match_features(scene["f0"], scene["f1"], K, K,
                                    MatchConfig(gate=False, ratio=1.0, pruned_only=only),
                                    pruner=FakePruner(prob_of)) for only in (True, False)}
    wrong, right = results[True], results[False]
    assert not wrong.ok or max(g.pose_error(scene["R"], scene["t"], wrong.R, wrong.t)) > 5.0
    assert right.ok and max(g.pose_error(scene["R"], scene["t"], right.R, right.t)) < 1.0
    assert right.num_inliers >= 195 and right.model_from == "classical"
    assert right.to_json()["model_from"] == "classical"


def test_the_competition_keeps_the_true_model_when_the_pruner_is_right(scene):
    """When the pruner is right, the competition on all matches still ends with the true model and inliers."""
    K = scene["K"]
    E_gt = g.essential_from_pose(scene["R"], scene["t"])

    def prob_of(x):
        return (g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) < 1e-8).astype(np.float32) * 0.9

    res = match_features(scene["f0"], scene["f1"], K, K, MatchConfig(gate=False, ratio=1.0, one_to_one=False),
                         pruner=FakePruner(prob_of))
    assert res.ok and max(g.pose_error(scene["R"], scene["t"], res.R, res.t)) < 1.0
    assert len(res.matches) >= 290 and res.num_kept == 200
    assert np.count_nonzero(res.inliers & res.pruned) == 200 and np.count_nonzero(res.inliers & ~res.pruned) <= 2


def test_the_choice_is_by_unweighted_support():
    """All matches hold two motions, 200 true and 240 of another rigid motion (a repeated structure). The choice
    between the pruned and the classical model scores both by unweighted MSAC over all matches (measured better on
    the validation split than weighting by the pruner's probabilities): with the pruner trusting the true motion,
    the rival that fits the larger motion wins while the two compete, and the pruned model is kept with
    --pruned-only."""
    rng = np.random.default_rng(1)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    poses = [(cv2.Rodrigues(np.array(r))[0], np.array(t) / np.linalg.norm(t))
             for r, t in (([0.02, 0.25, 0.03], [-1.0, 0.05, 0.1]), ([-0.1, -0.2, 0.05], [0.3, 1.0, -0.2]))]
    kp0, kp1 = [], []
    for (R, t), n in zip(poses, (200, 240), strict=True):
        X = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(5, 9, n)]
        x0, x1 = X @ K.T, (X @ R.T + t) @ K.T
        kp0.append(x0[:, :2] / x0[:, 2:])
        kp1.append(x1[:, :2] / x1[:, 2:])
    desc = rng.normal(size=(440, 128))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    f0, f1 = features_of(np.concatenate(kp0), desc), features_of(np.concatenate(kp1), desc)
    (R, t), E_gt = poses[0], g.essential_from_pose(*poses[0])

    def prob_of(x):
        return np.where(g.symmetric_epipolar_distance(x[:, :2], x[:, 2:], E_gt) < 1e-8, 0.9, 0.1).astype(np.float32)

    classical = match_features(f0, f1, K, K, MatchConfig(gate=False, ratio=1.0, prune=False))
    assert max(g.pose_error(R, t, classical.R, classical.t)) > 5.0  # the larger, wrong motion
    res = match_features(f0, f1, K, K, MatchConfig(ratio=1.0, gate=False), pruner=FakePruner(prob_of))
    assert res.model_from == "classical" and max(g.pose_error(R, t, res.R, res.t)) > 5.0
    res = match_features(f0, f1, K, K, MatchConfig(ratio=1.0, pruned_only=True), pruner=FakePruner(prob_of))
    assert res.ok and max(g.pose_error(R, t, res.R, res.t)) < 1.0 and res.num_inliers >= 195
    assert res.model_from in ("pruned", "re-verified") and classical.model_from == "all matches"


def test_the_background_pruner_load_overlaps_extraction_and_still_reports_bad_weights(tmp_path):
    from sfmcli.errors import WeightsError
    from sfmcli.pipeline import load_pruner_async

    pending = load_pruner_async(MatchConfig(weights=str(tmp_path / "missing.pt")))
    with pytest.raises(WeightsError, match="weights file not found"):
        pending.result(timeout=120)
    assert pending.load_ms >= 0
    p0, p1 = write_plane_pair(tmp_path)
    with pytest.raises(WeightsError, match="weights file not found"):
        match_images(p0, p1, MatchConfig(weights=str(tmp_path / "missing.pt")))


def _views_of(X: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, seed: int = 0):
    """Features of camera 0 (identity) and camera (R, t) seeing the points X (N,3), identical descriptors."""
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(len(X), 128))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    x0, x1 = X @ K.T, (X @ R.T + t) @ K.T
    return features_of(x0[:, :2] / x0[:, 2:], desc), features_of(x1[:, :2] / x1[:, 2:], desc)


def test_the_verdict_gives_rotation_only_without_a_baseline():
    """A pure rotation (and two copies of one view) has no translation direction: status "no baseline", R the
    rotation, t None; with a baseline the same points give an ok pose."""
    rng = np.random.default_rng(1)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(5, 9, 200)]
    R, _ = cv2.Rodrigues(np.array([0.01, 0.12, -0.02]))
    cfg = MatchConfig(prune=False)
    for rotation in (R, np.eye(3)):
        res = match_features(*_views_of(X, K, rotation, np.zeros(3)), K, K, cfg)
        assert res.status.startswith("no baseline (") and not res.ok and not res.baseline, res.status
        assert res.t is None and g.rotation_angle(res.R @ rotation.T) < 0.05
        assert res.to_json()["t"] is None
    res = match_features(*_views_of(X, K, R, np.array([-0.5, 0.0, 0.05])), K, K, cfg)
    assert res.ok and res.t is not None, res.status


def test_the_verdict_turns_away_bunched_inliers():
    """Inliers on a spot of the image (points of a small ball, all consistent with the true pose) do not determine
    a model: status "bunched inliers"; the same camera pair on points spread over the view is ok. The spread is the
    smaller standard deviation over the shorter image side, and without image sizes the keypoints' extent."""
    rng = np.random.default_rng(2)
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    R, _ = cv2.Rodrigues(np.array([0.01, 0.1, -0.02]))
    t = np.array([-0.5, 0.0, 0.05])
    spot = np.array([0.0, 0.0, 7.0]) + rng.normal(scale=0.02, size=(200, 3))
    res = match_features(*_views_of(spot, K, R, t), K, K, MatchConfig(prune=False))
    assert res.num_inliers >= 15 and res.status.startswith("bunched inliers (spread "), res.status
    assert not res.ok and inlier_spread(res) < 0.03
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(5, 9, 200)]
    res = match_features(*_views_of(X, K, R, t), K, K, MatchConfig(prune=False))
    assert res.ok and inlier_spread(res) > 0.1, res.status
    # a line: no spread across it, whatever its length; the smaller eigenvalue is exactly what is measured
    line = np.c_[np.linspace(0, 600, 50), np.full(50, 200.0)]
    res.keypoints0 = res.keypoints1 = np.r_[line, line + [0, 40]]
    res.matches, res.inliers = np.c_[np.arange(100), np.arange(100)], np.r_[np.ones(50, bool), np.zeros(50, bool)]
    assert inlier_spread(res) < 1e-9
    res.inliers[:] = True
    assert inlier_spread(res) == pytest.approx(20.0 * np.sqrt(100 / 99) / 480)
    res.image_sizes = ((0, 0), (0, 0))  # no sizes: the matched keypoints' extent (600 x 40 px) stands for the sides
    assert inlier_spread(res) == pytest.approx(20.0 * np.sqrt(100 / 99) / 40)


def test_the_verdict_needs_min_inliers(scene):
    """Fewer final inliers than config.min_inliers (COLMAP's 15 by default): rejected, the model kept for
    inspection; the same pair passes with a lower minimum."""
    K = scene["K"]
    f0 = features_of(scene["f0"].keypoints[:12], scene["f0"].descriptors[:12])
    res = match_features(f0, scene["f1"], K, K, MatchConfig(prune=False))
    assert res.status == f"too few inliers ({res.num_inliers} < 15, --min-inliers)" and res.E is not None
    res = match_features(f0, scene["f1"], K, K, MatchConfig(prune=False, min_inliers=8))
    assert res.ok, res.status
    with pytest.raises(InputError, match="--min-inliers"):
        MatchConfig(min_inliers=0).validate()
