"""sfmcli.geometry against synthetic ground truth: random 3D points seen by two cameras, known homographies."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sfmcli import geometry as g

METHODS = ["magsac", "gc-ransac", "ransac"]  # OpenCV's, on normalised points
ALL_METHODS = list(g.METHODS)  # with PoseLib, on pixels
assert ALL_METHODS == [*METHODS, "poselib"]


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, float)
    R, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(degrees))
    return R


@pytest.fixture(scope="module")
def scene():
    """200 true correspondences (normalised coords) of a 15-degree, mostly sideways motion, plus 200 outliers."""
    rng = np.random.default_rng(0)
    R = rotation([0.2, 1.0, 0.1], 15.0)
    t = np.array([1.0, 0.1, 0.2])
    t /= np.linalg.norm(t)
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(4, 8, 200)]
    X1 = X @ R.T + t
    x0, x1 = X[:, :2] / X[:, 2:], X1[:, :2] / X1[:, 2:]
    out0, out1 = rng.uniform(-0.5, 0.5, (200, 2)), rng.uniform(-0.5, 0.5, (200, 2))
    return {"R": R, "t": t, "x0": x0, "x1": x1, "x0o": np.r_[x0, out0], "x1o": np.r_[x1, out1],
            "truth": np.r_[np.ones(200, bool), np.zeros(200, bool)]}


def test_normalize_keypoints_inverts_K():
    K = np.array([[800.0, 0, 320], [0, 810.0, 240], [0, 0, 1]])
    x = np.array([[320.0, 240.0], [1120.0, 1050.0]])
    np.testing.assert_allclose(g.normalize_keypoints(x, K), [[0, 0], [1, 1]], atol=1e-12)


def test_image_size_K_maps_longer_side_to_unit():
    K = g.image_size_K((640, 480))
    corners = g.normalize_keypoints(np.array([[0.0, 0.0], [640.0, 480.0]]), K)
    np.testing.assert_allclose(corners, [[-1, -0.75], [1, 0.75]])


def test_true_matches_have_zero_epipolar_distance(scene):
    E = g.essential_from_pose(scene["R"], scene["t"])
    assert g.symmetric_epipolar_distance(scene["x0"], scene["x1"], E).max() < 1e-20
    assert g.sampson_distance(scene["x0"], scene["x1"], E).max() < 1e-20
    outliers = g.symmetric_epipolar_distance(scene["x0o"][200:], scene["x1o"][200:], E)
    assert np.median(outliers) > 1e-4


def test_symmetric_epipolar_distance_is_sum_of_squared_point_line_distances(scene):
    E = g.essential_from_pose(scene["R"], scene["t"])
    x0 = np.array([[0.1, -0.2]])
    x1 = np.array([[0.05, 0.3]])
    l1 = E @ np.r_[x0[0], 1.0]  # epipolar line of x0 in image 1
    l0 = E.T @ np.r_[x1[0], 1.0]
    d1 = np.dot(l1, np.r_[x1[0], 1.0]) / np.hypot(*l1[:2])
    d0 = np.dot(l0, np.r_[x0[0], 1.0]) / np.hypot(*l0[:2])
    np.testing.assert_allclose(g.symmetric_epipolar_distance(x0, x1, E), [d0**2 + d1**2], rtol=1e-10)
    expected_sampson = np.dot(l1, np.r_[x1[0], 1.0]) ** 2 / (l1[0] ** 2 + l1[1] ** 2 + l0[0] ** 2 + l0[1] ** 2)
    np.testing.assert_allclose(g.sampson_distance(x0, x1, E), [expected_sampson], rtol=1e-10)


def test_angle_errors():
    R = rotation([0, 0, 1], 30.0)
    assert g.angle_error_R(np.eye(3), np.eye(3)) == pytest.approx(0.0, abs=1e-6)
    assert g.angle_error_R(np.eye(3), R) == pytest.approx(30.0)
    assert g.rotation_angle(R) == pytest.approx(30.0)
    t = np.array([1.0, 0.0, 0.0])
    assert g.angle_error_t(t, -3 * t) == pytest.approx(0.0, abs=1e-6)  # sign and scale invariant
    assert g.angle_error_t(t, R @ t) == pytest.approx(30.0)
    assert g.angle_error_t(t, -(R @ t)) == pytest.approx(30.0)
    assert g.angle_error_t(np.zeros(3), t) == 0.0
    assert g.angle_error_t(t, np.zeros(3)) == 90.0
    err_R, err_t = g.pose_error(np.eye(3), t, R, -(R @ t))
    assert (err_R, err_t) == (pytest.approx(30.0), pytest.approx(30.0))


@pytest.mark.parametrize("method", METHODS)
def test_estimate_essential_with_half_outliers(scene, method):
    E, mask = g.estimate_essential(scene["x0o"], scene["x1o"], method, threshold=1e-3, seed=0)
    assert E is not None and E.shape == (3, 3)
    E_gt = g.essential_from_pose(scene["R"], scene["t"])
    E_n, E_gt_n = E / np.linalg.norm(E), E_gt / np.linalg.norm(E_gt)
    assert min(np.abs(E_n - E_gt_n).max(), np.abs(E_n + E_gt_n).max()) < 1e-2
    assert mask[:200].mean() > 0.98 and mask[200:].mean() < 0.03
    R, t, pose_mask = g.recover_pose(E, scene["x0o"], scene["x1o"], mask)
    err_R, err_t = g.pose_error(scene["R"], scene["t"], R, t)
    assert err_R < 0.5 and err_t < 0.5
    assert np.dot(t, scene["t"]) > 0  # chirality picks the right sign
    assert pose_mask[:200].mean() > 0.95 and pose_mask[200:].mean() < 0.03


def test_estimate_essential_is_repeatable(scene):
    a = g.estimate_essential(scene["x0o"], scene["x1o"], "ransac", threshold=1e-3, seed=3)
    b = g.estimate_essential(scene["x0o"], scene["x1o"], "ransac", threshold=1e-3, seed=3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.parametrize("method", ["magsac", "gc-ransac", "ransac"])
def test_the_seed_changes_the_samples_and_is_repeatable(scene, method):
    """With inliers whose noise reaches the threshold, different seeds end at different models; a seed is
    repeatable, and every mask is in the input's order."""
    rng = np.random.default_rng(4)
    x0 = np.r_[scene["x0"][:100] + rng.normal(0, 6e-4, (100, 2)), rng.uniform(-0.5, 0.5, (60, 2))]
    x1 = np.r_[scene["x1"][:100] + rng.normal(0, 6e-4, (100, 2)), rng.uniform(-0.5, 0.5, (60, 2))]
    runs = {seed: g.estimate_essential(x0, x1, method, threshold=1e-3, max_iters=1000, seed=seed)
            for seed in range(6)}
    def key(E, mask):
        E = E / np.linalg.norm(E) * np.sign(E.flat[np.argmax(np.abs(E))])
        return tuple(np.flatnonzero(mask)), np.round(E, 9).tobytes()

    assert len({key(*run) for run in runs.values()}) > 1
    again = g.estimate_essential(x0, x1, method, threshold=1e-3, max_iters=1000, seed=5)
    np.testing.assert_array_equal(again[1], runs[5][1])
    for _, mask in runs.values():  # the masks are mapped back to the input order
        assert mask[:100].mean() > 0.5 > 0.1 > mask[100:].mean()


def test_duplicates_and_many_to_one_matches(scene):
    """Duplicated rows share one label; many-to-one matches (which crash OpenCV 5's RANSAC 5-point solver)
    still give a model."""
    x0, x1 = scene["x0o"], scene["x1o"]
    rng = np.random.default_rng(1)
    dup = rng.choice(200, 30, replace=False)
    many = rng.choice(400, 60)
    x0d = np.r_[x0, x0[dup], rng.uniform(-0.5, 0.5, (60, 2))]
    x1d = np.r_[x1, x1[dup], x1[many]]
    for method in METHODS:
        E, mask = g.estimate_essential(x0d, x1d, method, threshold=1e-3, seed=0)
        assert E is not None, method
        np.testing.assert_array_equal(mask[400:430], mask[dup])
        R, t, _ = g.recover_pose(E, x0d, x1d, mask)
        assert max(g.pose_error(scene["R"], scene["t"], R, t)) < 1.0, method


def test_estimate_essential_too_few_points():
    E, mask = g.estimate_essential(np.zeros((4, 2)), np.ones((4, 2)))
    assert E is None and mask.shape == (4,) and not mask.any()
    with pytest.raises(ValueError, match="unknown robust estimator"):
        g.estimate_essential(np.zeros((10, 2)), np.ones((10, 2)), method="lmeds")


@pytest.mark.parametrize("method", ALL_METHODS)
def test_estimate_fundamental(scene, method):
    K = np.array([[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]])
    kp0 = scene["x0o"] * 700 + [320, 240]
    kp1 = scene["x1o"] * 700 + [320, 240]
    F, mask = g.estimate_fundamental(kp0, kp1, method, threshold_px=1.0, seed=0)
    assert F is not None
    assert mask[:200].mean() > 0.95 and mask[200:].mean() < 0.05
    E = K.T @ F @ K
    R, t, _ = g.recover_pose(E, scene["x0o"], scene["x1o"], mask)
    assert max(g.pose_error(scene["R"], scene["t"], R, t)) < 2.0


@pytest.mark.parametrize("method", ALL_METHODS)
def test_estimate_homography(method):
    rng = np.random.default_rng(2)
    H_gt = np.array([[1.1, 0.05, 20.0], [-0.03, 0.95, 10.0], [1e-4, 2e-5, 1.0]])
    kp0 = rng.uniform(0, 640, (200, 2))
    kp1 = cv2.perspectiveTransform(kp0[None], H_gt)[0]
    kp1[100:] = rng.uniform(0, 640, (100, 2))
    H, mask = g.estimate_homography(kp0, kp1, method, threshold_px=1.0, seed=0)
    assert H is not None and H[2, 2] == pytest.approx(1.0)
    assert mask[:100].all() and mask[100:].mean() < 0.05
    assert g.transfer_error(H, kp0[:100], kp1[:100]).max() < 0.05
    assert g.estimate_homography(kp0[:3], kp1[:3])[0] is None


def pixel_views(seed: int = 0, noise_px: float = 0.3):
    """200 true correspondences with pixel noise plus 200 outliers, in pixels of two different cameras."""
    rng = np.random.default_rng(seed)
    K0 = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    K1 = np.array([[650.0, 0, 300], [0, 645.0, 250], [0, 0, 1]])
    R = rotation([0.1, 1.0, 0.1], 14.0)
    t = np.array([-1.0, 0.05, 0.1])
    t /= np.linalg.norm(t)
    X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(5, 9, 200)]
    x0, x1 = X @ K0.T, (X @ R.T + t) @ K1.T
    kp0 = np.r_[x0[:, :2] / x0[:, 2:] + rng.normal(0, noise_px, (200, 2)), rng.uniform(0, [640, 480], (200, 2))]
    kp1 = np.r_[x1[:, :2] / x1[:, 2:] + rng.normal(0, noise_px, (200, 2)), rng.uniform(0, [640, 480], (200, 2))]
    return kp0, kp1, K0, K1, R, t


@pytest.mark.parametrize("method", ALL_METHODS)
def test_estimate_relative_pose_from_pixels(method):
    """Every estimator, from pixels and the two cameras' K: E in normalised coordinates (x1^T E x0 = 0) whose
    pose is the ground truth (X1 = R X0 + t), the true matches its inliers."""
    kp0, kp1, K0, K1, R_gt, t_gt = pixel_views()
    E, mask = g.estimate_relative_pose(kp0, kp1, K0, K1, method, threshold_px=1.0, seed=0)
    assert E is not None and mask.shape == (400,)
    assert mask[:200].mean() > 0.95 and mask[200:].mean() < 0.05
    x0n, x1n = g.normalize_keypoints(kp0, K0), g.normalize_keypoints(kp1, K1)
    assert np.median(np.sqrt(g.sampson_distance(x0n[:200], x1n[:200], E))) * 620 < 0.5
    R, t, _ = g.recover_pose(E, x0n, x1n, mask)
    assert max(g.pose_error(R_gt, t_gt, R, t)) < 2.0
    assert np.dot(t, t_gt) > 0


def test_poselib_relative_pose_is_its_own_pose_and_repeatable():
    """PoseLib's E is [t]_x R of the pose it returns (the project's convention, recovered by recover_pose), and a
    seed repeats the run."""
    import poselib

    kp0, kp1, K0, K1, R_gt, t_gt = pixel_views(1)
    E, mask = g.estimate_relative_pose(kp0, kp1, K0, K1, "poselib", threshold_px=1.0, seed=7)
    again = g.estimate_relative_pose(kp0, kp1, K0, K1, "poselib", threshold_px=1.0, seed=7)
    np.testing.assert_array_equal(E, again[0])
    np.testing.assert_array_equal(mask, again[1])
    cams = [{"model": "PINHOLE", "width": 0, "height": 0, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
            for K in (K0, K1)]
    pose, info = poselib.estimate_relative_pose(kp0, kp1, *cams, {"max_epipolar_error": 1.0, "seed": 7})
    assert max(g.pose_error(R_gt, t_gt, pose.R, pose.t)) < 1.0
    R, t, _ = g.recover_pose(E, g.normalize_keypoints(kp0, K0), g.normalize_keypoints(kp1, K1), mask)
    np.testing.assert_allclose(g.essential_from_pose(R, t), E / np.linalg.norm(E) * np.sqrt(2), atol=1e-6)
    assert g.angle_error_R(pose.R, R) < 0.5 and g.angle_error_t(pose.t, t) < 0.5


def test_poselib_options_follow_the_opencv_settings():
    options = g._poselib_options("max_reproj_error", 3.0, 0.999, 200, 5)
    assert (options["max_reproj_error"], options["success_prob"], options["max_iterations"], options["seed"]) == (
        3.0, 0.999, 200, 5)
    assert options["min_iterations"] == 200  # PoseLib's minimum (1000) never exceeds the limit
    assert g._poselib_options("max_epipolar_error", 1.0, 0.99, 10000, 0)["min_iterations"] == 1000
    with pytest.raises(ValueError, match="estimate_relative_pose"):
        g.estimate_essential(np.zeros((10, 2)), np.ones((10, 2)), method="poselib")


def test_transfer_error():
    H = np.array([[1.0, 0, 5], [0, 1.0, -2], [0, 0, 1]])
    np.testing.assert_allclose(g.transfer_error(H, np.array([[0.0, 0.0]]), np.array([[8.0, 2.0]])), [5.0])
