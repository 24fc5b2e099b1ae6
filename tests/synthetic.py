"""Synthetic two-view correspondences with exact ground truth, for tests that need an OANet-layout file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sfmcli.datasets.oanet_h5 import OANetH5Writer
from sfmcli.geometry import essential_from_pose, symmetric_epipolar_distance


def random_pair(rng: np.random.Generator, n: int, inlier_ratio: float):
    """(x (n,4) normalised, ys (n,), R, t): a random relative pose, points at depth 3-6, outliers uniform."""
    R = cv2.Rodrigues(rng.normal(size=3) * 0.2)[0]
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    X = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(3, 6, n)]
    X1 = X @ R.T + t
    x0, x1 = X[:, :2] / X[:, 2:], X1[:, :2] / X1[:, 2:]
    outliers = rng.random(n) > inlier_ratio
    x1[outliers] = rng.uniform(-0.5, 0.5, (int(outliers.sum()), 2))
    ys = symmetric_epipolar_distance(x0, x1, essential_from_pose(R, t))
    return np.c_[x0, x1], ys, R, t


def write_synthetic_h5(path: Path, pairs: int, n: int = 200, inlier_ratio: float = 0.5, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    with OANetH5Writer(path) as w:
        for _ in range(pairs):
            x, ys, R, t = random_pair(rng, n, inlier_ratio)
            w.append(x, ys, R, t, rng.random(n), np.zeros(n), np.eye(3), np.eye(3))
    return path
