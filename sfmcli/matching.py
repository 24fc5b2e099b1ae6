"""Nearest-neighbour descriptor matching with Lowe's ratio and a mutual-check flag (cv2.BFMatcher)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Matches:
    """Putative matches: `idx0` (M,) int64 into image 0, `idx1` (M,) int64 into image 1, `ratio` (M,) float32
    nearest / second-nearest L2 distance (1.0 when there is no second neighbour), `mutual` (M,) bool (idx0 is
    also the nearest neighbour of idx1)."""

    idx0: np.ndarray
    idx1: np.ndarray
    ratio: np.ndarray
    mutual: np.ndarray

    def __len__(self) -> int:
        return len(self.idx0)

    @property
    def pairs(self) -> np.ndarray:
        """(M,2) int64 array of [idx0, idx1]."""
        return np.stack([self.idx0, self.idx1], axis=1)


def match_nn(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 0.8, mutual: bool = False) -> Matches:
    """Match each descriptor of `desc0` (N0,D) to its nearest neighbour in `desc1` (N1,D) by L2 distance.

    Keeps matches whose ratio d1/d2 is <= `ratio` (ratio=1.0 keeps every nearest neighbour) and, if `mutual`,
    only mutual nearest neighbours. Every match carries its ratio and mutual flag as side information.
    """
    desc0 = np.ascontiguousarray(desc0, np.float32)
    desc1 = np.ascontiguousarray(desc1, np.float32)
    if len(desc0) == 0 or len(desc1) == 0:
        empty = np.zeros(0, np.int64)
        return Matches(empty, empty.copy(), np.zeros(0, np.float32), np.zeros(0, bool))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    knn = matcher.knnMatch(desc0, desc1, k=2)
    idx1 = np.array([m[0].trainIdx for m in knn], np.int64)
    d1 = np.array([m[0].distance for m in knn], np.float64)
    d2 = np.array([m[1].distance if len(m) > 1 else np.inf for m in knn], np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(np.isfinite(d2) & (d2 > 0), d1 / d2, 1.0)
    back = matcher.match(desc1, desc0)
    nn10 = np.empty(len(desc1), np.int64)
    nn10[[m.queryIdx for m in back]] = [m.trainIdx for m in back]
    idx0 = np.arange(len(desc0), dtype=np.int64)
    is_mutual = nn10[idx1] == idx0
    keep = r <= ratio + 1e-7
    if mutual:
        keep &= is_mutual
    return Matches(idx0[keep], idx1[keep], r[keep].astype(np.float32), is_mutual[keep])
