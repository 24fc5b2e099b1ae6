"""Nearest-neighbour descriptor matching with Lowe's ratio and a mutual-check flag.

Brute force over all pairs via a float32 matrix product (BLAS; several times faster than cv2.BFMatcher's
knnMatch on CPU), processed in row blocks to bound memory; the two best distances of every query are then
recomputed exactly. Each block is reduced (best and second-best column per row, best row per column) by numpy
argmax passes, or, for large problems, by one fused numba pass that gives the same indices (first maximum on
ties): a whole match_nn at 4096 x 4096 took 78 ms instead of 244 ms, at 2000 x 2000 24 ms instead of 48 ms
(one core, 2026-12-16).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np

BLOCK_BYTES = 64 * 2**20  # memory for one block of the similarity matrix
# n0 * n1 from which the numba reduction is used: importing numba and loading the kernel (~0.7 s once per
# process) costs more than it saves on one pair below this (it saves 53 ms at 3000 x 3000)
FUSED_MIN_PRODUCT = 3000 * 3000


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

    def select(self, idx: np.ndarray) -> Matches:
        """The matches at indices (or mask) `idx`."""
        return Matches(self.idx0[idx], self.idx1[idx], self.ratio[idx], self.mutual[idx])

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
    desc1_t2 = np.ascontiguousarray(2 * desc1.T)
    first = np.empty(n0, np.int64)
    second = np.full(n0, -1, np.int64)
    best_col = np.full(n1, -np.inf, np.float32)
    best_row = np.zeros(n1, np.int64)
    fused = _fused_kernel() if n0 * n1 >= FUSED_MIN_PRODUCT else None
    step = max(1, BLOCK_BYTES // (4 * n1))
    block = np.empty((min(step, n0), n1), np.float32)  # one buffer for every block, not a fresh one each
    for start in range(0, n0, step):
        score = np.matmul(desc0[start:start + step], desc1_t2, out=block[:min(step, n0 - start)])
        if fused is not None:
            fused(score, sq1, start, first, second, best_col, best_row)
        else:
            _reduce_block(score, sq1, start, first, second, best_col, best_row)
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


def _reduce_block(score: np.ndarray, sq1: np.ndarray, start: int, first: np.ndarray, second: np.ndarray,
                  best_col: np.ndarray, best_row: np.ndarray) -> None:
    """Reference reduction of one block `score` (B,N1) = 2 x.y of rows start.. start+B: subtract `sq1`, write
    the best and second-best column of each row into `first` / `second` and update the best score `best_col`
    and its row `best_row` of every column (the first maximum wins ties throughout)."""
    n1 = score.shape[1]
    score -= sq1
    col = np.argmax(score, axis=0)
    col_best = score[col, np.arange(n1)]
    better = col_best > best_col
    best_col[better] = col_best[better]
    best_row[better] = col[better] + start
    nn = np.argmax(score, axis=1)
    first[start:start + len(score)] = nn
    if n1 > 1:
        score[np.arange(len(score)), nn] = -np.inf
        second[start:start + len(score)] = np.argmax(score, axis=1)


def _fused_kernel():
    """The numba version of `_reduce_block` (one pass over the block), compiled on first use and cached on
    disk; None when numba is unavailable or not to be imported (SFMCLI_KERNELS=torch, see sfmcli.model.kernels)."""
    return None if os.environ.get("SFMCLI_KERNELS") == "torch" else _compile_fused()


@functools.cache
def _compile_fused():
    try:
        import numba
    except Exception:  # noqa: BLE001 - any import failure: the numpy reduction is used
        return None

    @numba.njit(cache=True, boundscheck=False)
    def reduce_block(score, sq1, start, first, second, best_col, best_row):
        rows, n1 = score.shape
        for i in range(rows):
            b1 = b2 = -np.inf
            j1 = j2 = -1
            for j in range(n1):
                v = score[i, j] - sq1[j]
                if v > b1:
                    b2, j2 = b1, j1
                    b1, j1 = v, j
                elif v > b2:
                    b2, j2 = v, j
                if v > best_col[j]:
                    best_col[j] = v
                    best_row[j] = start + i
            first[start + i] = j1
            second[start + i] = j2

    return reduce_block
