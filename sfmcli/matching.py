"""Nearest-neighbour descriptor matching with Lowe's ratio and a mutual-check flag.

Brute force over all pairs via a float32 matrix product (BLAS; several times faster than cv2.BFMatcher's
knnMatch on CPU), processed in row blocks to bound memory; the two best distances of every query are then
recomputed exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BLOCK_BYTES = 64 * 2**20  # memory for one block of the similarity matrix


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
    n0, n1 = len(desc0), len(desc1)
    if n0 == 0 or n1 == 0:
        empty = np.zeros(0, np.int64)
        return Matches(empty, empty.copy(), np.zeros(0, np.float32), np.zeros(0, bool))
    # argmin_j |x - y_j|^2 = argmax_j (2 x.y_j - |y_j|^2)
    sq1 = np.einsum("ij,ij->i", desc1, desc1)
    first = np.empty(n0, np.int64)
    second = np.full(n0, -1, np.int64)
    best_col = np.full(n1, -np.inf, np.float32)
    best_row = np.zeros(n1, np.int64)
    step = max(1, BLOCK_BYTES // (4 * n1))
    for start in range(0, n0, step):
        score = desc0[start:start + step] @ (2 * desc1.T)
        score -= sq1
        col = np.argmax(score, axis=0)
        col_best = score[col, np.arange(n1)]
        better = col_best > best_col
        best_col[better] = col_best[better]
        best_row[better] = col[better] + start
        rows = np.arange(len(score))
        nn = np.argmax(score, axis=1)
        first[start:start + step] = nn
        if n1 > 1:
            score[rows, nn] = -np.inf
            second[start:start + step] = np.argmax(score, axis=1)
    d1 = np.linalg.norm(desc0 - desc1[first], axis=1)
    if n1 > 1:
        d2 = np.linalg.norm(desc0 - desc1[second], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(d2 > 0, d1 / d2, 1.0)
        r = np.minimum(r, 1.0)  # exact recomputation may swap near-ties
    else:
        r = np.ones(n0)
    idx0 = np.arange(n0, dtype=np.int64)
    is_mutual = best_row[first] == idx0
    keep = r <= ratio + 1e-7
    if mutual:
        keep &= is_mutual
    return Matches(idx0[keep], first[keep], r[keep].astype(np.float32), is_mutual[keep])
