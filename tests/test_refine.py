"""The deterministic IRLS refinement of the network's model and the one-to-one match filter, against synthetic
ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from sfmcli.geometry import angle_error_R, essential_from_pose, recover_pose
from sfmcli.model.eight_point import irls_refine, project_to_essential, weighted_eight_point
from sfmcli.pipeline import one_to_one_matches
from tests.synthetic import random_pair


def _noisy_pair(seed: int, inlier_ratio: float):
    """(x (400,4) with 1e-4 noise, inlier mask, R) of `random_pair`."""
    rng = np.random.default_rng(seed)
    x, _, R, t = random_pair(rng, 400, inlier_ratio=inlier_ratio)
    inlier = np.abs(np.sum(np.c_[x[:, 2:], np.ones(400)] * (np.c_[x[:, :2], np.ones(400)] @ essential_from_pose(
        R, t).T), 1)) < 1e-9
    return x + rng.normal(scale=1e-4, size=x.shape), inlier, R


def test_irls_improves_on_the_weighted_eight_point_of_a_weak_pruner():
    errors = {"eight-point": [], "irls": []}
    for seed in range(10):
        x, inlier, R = _noisy_pair(seed, 0.8)
        xt, w = torch.from_numpy(x), torch.from_numpy(np.where(inlier, 0.8, 0.2))  # weights of a weak pruner
        start = project_to_essential(weighted_eight_point(xt[None], w[None]))[0]
        for name, E in (("eight-point", start), ("irls", irls_refine(xt, w, start, 2e-3))):
            errors[name].append(angle_error_R(R, recover_pose(E.numpy(), x[:, :2], x[:, 2:], inlier)[0]))
    assert np.median(errors["irls"]) < np.median(errors["eight-point"]) - 1.0
    assert min(errors["irls"]) < 0.5 < min(errors["eight-point"])


def test_irls_is_deterministic_and_keeps_a_good_model():
    rng = np.random.default_rng(3)
    x, _, R, t = random_pair(rng, 300, inlier_ratio=1.0)
    E_true = essential_from_pose(R, t)
    E_true /= np.linalg.norm(E_true)
    args = (torch.from_numpy(x), torch.ones(300, dtype=torch.float64), torch.from_numpy(E_true), 1e-3)
    a, b = irls_refine(*args).numpy(), irls_refine(*args).numpy()
    assert np.array_equal(a, b)
    assert min(np.abs(a - E_true).max(), np.abs(a + E_true).max()) < 1e-6


def test_irls_refines_a_homography():
    rng = np.random.default_rng(4)
    H = np.array([[1.1, 0.05, 20.0], [-0.03, 0.95, -10.0], [1e-4, 2e-5, 1.0]])
    p0 = rng.uniform(0, 640, (300, 2))
    q = np.c_[p0, np.ones(300)] @ H.T
    p1 = q[:, :2] / q[:, 2:] + rng.normal(scale=0.3, size=(300, 2))
    out = rng.random(300) < 0.5
    p1[out] = rng.uniform(0, 640, (int(out.sum()), 2))
    start = H @ np.array([[1.0, 0.0, 8.0], [0.0, 1.0, -6.0], [0.0, 0.0, 1.0]])
    w = np.where(out, 0.3, 0.7)
    Hr = irls_refine(torch.from_numpy(np.c_[p0, p1]), torch.from_numpy(w), torch.from_numpy(start), 1.0,
                     homography=True).numpy()
    Hr /= Hr[2, 2]
    err = np.linalg.norm(cv2.perspectiveTransform(p0[~out, None], Hr)[:, 0] - cv2.perspectiveTransform(
        p0[~out, None], H)[:, 0], axis=1)
    err_start = np.linalg.norm(cv2.perspectiveTransform(p0[~out, None], start / start[2, 2])[:, 0]
                               - cv2.perspectiveTransform(p0[~out, None], H)[:, 0], axis=1)
    assert np.median(err) < 0.2 and np.median(err_start) > 5


def test_one_to_one_keeps_the_lowest_ratio_match_of_each_location():
    kp0 = np.array([[0, 0], [0, 0], [5, 5], [7, 7], [9, 9]], float)  # keypoints 0 and 1 share a location
    kp1 = np.array([[1, 1], [2, 2], [3, 3], [3, 3]], float)  # keypoints 2 and 3 share a location
    idx0, idx1 = np.array([0, 1, 2, 3, 4]), np.array([0, 1, 2, 3, 1])
    ratio = np.array([0.9, 0.5, 0.7, 0.6, 0.8], np.float32)
    # by ratio: match 1 (0.5) takes location (0,0) and kp1 1; match 3 (0.6) takes (3,3); match 2 (0.7) repeats
    # (3,3); match 4 (0.8) repeats kp1 1; match 0 (0.9) repeats (0,0)
    assert one_to_one_matches(kp0[idx0], kp1[idx1], ratio).tolist() == [1, 3]


def test_refine_essential_pulls_a_rough_model_to_the_truth_despite_outliers():
    """PoseLib's robust Levenberg-Marquardt (no sampling), from the true pose turned by 3 deg, on matches of which
    40 % are outliers, recovers the rotation within 0.3 deg, deterministically."""
    from sfmcli.geometry import refine_essential

    for seed in range(5):
        rng = np.random.default_rng(10 + seed)
        x, _, R, t = random_pair(rng, 400, inlier_ratio=0.6)
        x = x + rng.normal(scale=1e-4, size=x.shape)
        turn = cv2.Rodrigues(np.array([0.0, np.radians(3.0), 0.0]))[0]
        rough = essential_from_pose(turn @ R, t)
        refined = refine_essential(rough, x[:, :2], x[:, 2:], 1e-3)
        assert angle_error_R(R, recover_pose(refined, x[:, :2], x[:, 2:])[0]) < 0.3
        assert angle_error_R(R, recover_pose(rough, x[:, :2], x[:, 2:])[0]) > 2.5
        assert np.array_equal(refined, refine_essential(rough, x[:, :2], x[:, 2:], 1e-3))


def test_normalised_fit_is_invariant_to_a_similarity_of_the_points():
    """Hartley normalisation: the DLT of points scaled and shifted (pixels) gives the same homography."""
    from sfmcli.model.eight_point import normalised_fit

    rng = np.random.default_rng(7)
    H = np.array([[1.1, 0.05, 0.2], [-0.03, 0.95, -0.1], [0.1, 0.02, 1.0]])
    p0 = rng.uniform(-1, 1, (50, 2))
    q = np.c_[p0, np.ones(50)] @ H.T
    p1 = q[:, :2] / q[:, 2:] + rng.normal(scale=1e-3, size=(50, 2))
    S = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    fit = normalised_fit(torch.from_numpy(np.c_[p0, p1]), torch.ones(50, dtype=torch.float64), True).numpy()
    px = np.c_[p0 * 500 + [320, 240], p1 * 500 + [320, 240]]
    fit_px = normalised_fit(torch.from_numpy(px), torch.ones(50, dtype=torch.float64), True).numpy()
    back = np.linalg.inv(S) @ fit_px @ S
    np.testing.assert_allclose(back / back[2, 2], fit / fit[2, 2], atol=1e-9)
