"""Numba kernels of the bf16 nearest-neighbour route (`sfmcli.matching._nearest_bf16`): candidates from the bit
patterns of non-negative bf16 scores (whose integer order is their value order), then exact float32 scores of
the candidates. Importing this module imports numba."""

from __future__ import annotations

import numba
import numpy as np

LANES = 64  # int16 lanes per step of a row's top-two search
SUB = 64  # rows per strip of the column maxima


@numba.njit(inline="always")
def bf16_floor(x):
    """The largest bf16 bit pattern (int16) whose value is <= x >= 0."""
    return np.int16(np.array([np.float32(x)], np.float32).view(np.uint32)[0] >> 16)


@numba.njit(inline="always")
def bf16_value(u):
    """The float32 value of the bf16 bit pattern u."""
    return np.array([np.uint32(u) << 16], np.uint32).view(np.float32)[0]


@numba.njit(inline="always", boundscheck=False)
def take(cand, count, i, j):
    """Candidate j of row (or column) i, counted beyond the slots too."""
    if count[i] < cand.shape[1]:
        cand[i, count[i]] = j
    count[i] += 1


@numba.njit(cache=True, boundscheck=False)
def row_pass(s, start, shrink, cand, count, sub_max):
    """Rows start.. of the bf16 bits s (B, N1): per row the top two in each of LANES interleaved lanes
    (vectorised), from them the row's two best, then the columns within the bound of the second best into
    cand / count; per strip of SUB rows the maximum of every column into sub_max."""
    rows, n1 = s.shape
    top1 = np.zeros(LANES, np.int16)
    top2 = np.zeros(LANES, np.int16)
    where1 = np.zeros(LANES, np.int32)
    whole = n1 - n1 % LANES
    for r in range(rows):
        i, row = start + r, s[r]
        strip = sub_max[i // SUB]
        top1[:] = 0
        top2[:] = 0
        for k in range(0, whole, LANES):
            for q in range(LANES):
                u, t = row[k + q], top1[q]
                top2[q] = max(top2[q], min(t, u))
                where1[q] = k + q if u > t else where1[q]
                top1[q] = max(t, u)
                strip[k + q] = max(strip[k + q], u)
        m1 = m2 = np.int16(0)
        for j in range(whole, n1):
            strip[j] = max(strip[j], row[j])
        for q in range(LANES + n1 - whole):
            for u in ((top1[q], top2[q]) if q < LANES else (row[whole + q - LANES], np.int16(0))):
                if u > m1:
                    m1, m2 = u, m1
                elif u > m2:
                    m2 = u
        thr = bf16_floor(bf16_value(m2) * shrink)
        for q in range(LANES):
            if top2[q] >= thr:  # two or more of this lane may qualify: scan it
                for j in range(q, whole, LANES):
                    if row[j] >= thr:
                        take(cand, count, i, j)
            elif top1[q] >= thr:
                take(cand, count, i, where1[q])
        for j in range(whole, n1):
            if row[j] >= thr:
                take(cand, count, i, j)


@numba.njit(cache=True, boundscheck=False)
def column_pass(s, sub_max, shrink, cand, count):
    """Per column, the rows within the bound of its best bf16 score, found in the strips that reach it."""
    n0, n1 = s.shape
    best = np.zeros(n1, np.int16)
    for b in range(len(sub_max)):
        for j in range(n1):
            best[j] = max(best[j], sub_max[b, j])
    thr = np.empty(n1, np.int16)
    for j in range(n1):
        thr[j] = bf16_floor(bf16_value(best[j]) * shrink)
    for b in range(len(sub_max)):
        for j in range(n1):
            if sub_max[b, j] >= thr[j]:
                for i in range(b * SUB, min(n0, (b + 1) * SUB)):
                    if s[i, j] >= thr[j]:
                        take(cand, count, j, i)


@numba.njit(inline="always", boundscheck=False, fastmath=True)
def score(x, y, sq):
    """2 x.y - sq in float32."""
    acc = np.float32(0.0)
    for k in range(len(x)):
        acc += x[k] * y[k]
    return 2 * acc - sq


@numba.njit(cache=True, boundscheck=False)
def rescore(d0, d1, row_cand, row_count, col_cand, col_count):
    """Exact float32 scores 2 x.y - |y|^2 of the candidates: nearest and second nearest per row, nearest per
    column, the first maximum winning ties (-1 where the slots overflowed)."""
    n0, n1 = len(d0), len(d1)
    slots = row_cand.shape[1]
    sq1 = np.empty(n1, np.float32)
    for j in range(n1):
        sq1[j] = score(d1[j], d1[j], np.float32(0.0)) / 2
    first = np.empty(n0, np.int64)
    second = np.full(n0, -1, np.int64)
    best_row = np.empty(n1, np.int64)
    for i in range(n0):
        b1 = b2 = -np.inf
        j1 = j2 = -1
        for q in range(row_count[i] if row_count[i] <= slots else 0):
            j = row_cand[i, q]
            v = score(d0[i], d1[j], sq1[j])
            if v > b1 or (v == b1 and j < j1):
                b2, j2, b1, j1 = b1, j1, v, j
            elif v > b2 or (v == b2 and j < j2):
                b2, j2 = v, j
        first[i], second[i] = j1, j2
    for j in range(n1):
        b, bi = -np.inf, -1
        for q in range(col_count[j] if col_count[j] <= slots else 0):
            i = col_cand[j, q]
            v = score(d0[i], d1[j], sq1[j])
            if v > b or (v == b and i < bi):
                b, bi = v, i
        best_row[j] = bi
    return first, second, best_row
