"""Tests for sfmcli.matching.match_nn: recovery of a known permutation, ratio and mutual side info."""

from __future__ import annotations

import numpy as np
import pytest

from sfmcli.matching import match_nn


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_match_nn_recovers_permutation():
    rng = np.random.default_rng(0)
    d0 = unit(rng.normal(size=(300, 128)))
    perm = rng.permutation(300)
    d1 = unit(d0[perm] + 0.01 * rng.normal(size=(300, 128)))
    m = match_nn(d0, d1, ratio=1.0)
    assert len(m) == 300 and m.idx0.dtype == np.int64 and m.idx1.dtype == np.int64
    np.testing.assert_array_equal(perm[m.idx1], m.idx0)
    assert np.all(m.mutual) and np.all(m.ratio < 0.5)
    assert m.pairs.shape == (300, 2)


def test_match_nn_ratio_and_mutual():
    rng = np.random.default_rng(1)
    d0 = unit(rng.normal(size=(200, 128)))
    d1 = unit(rng.normal(size=(150, 128)))
    plain = match_nn(d0, d1, ratio=1.0)
    assert len(plain) == 200
    assert np.all((plain.ratio >= 0) & (plain.ratio <= 1))
    strict = match_nn(d0, d1, ratio=0.9)
    assert np.all(strict.ratio <= 0.9) and len(strict) == int(np.sum(plain.ratio <= 0.9))
    mut = match_nn(d0, d1, ratio=1.0, mutual=True)
    assert len(mut) == int(plain.mutual.sum()) and np.all(mut.mutual)
    # brute-force check of the mutual flags
    dist = np.linalg.norm(d0[:, None] - d1[None], axis=2)
    expect = np.argmin(dist, axis=0)[plain.idx1] == plain.idx0
    np.testing.assert_array_equal(plain.mutual, expect)
    np.testing.assert_array_equal(plain.idx1, np.argmin(dist, axis=1))


def test_match_nn_empty_and_single():
    d = unit(np.random.default_rng(2).normal(size=(5, 128)))
    assert len(match_nn(d, np.zeros((0, 128), np.float32))) == 0
    assert len(match_nn(np.zeros((0, 128), np.float32), d)) == 0
    single = match_nn(d, d[:1], ratio=1.0)
    assert len(single) == 5 and np.all(single.ratio == 1.0) and np.all(single.idx1 == 0)
    assert len(match_nn(d, d[:1], ratio=0.8)) == 0


def test_match_nn_blocks_agree(monkeypatch):
    rng = np.random.default_rng(3)
    d0 = unit(rng.normal(size=(257, 128)))
    d1 = unit(rng.normal(size=(190, 128)))
    whole = match_nn(d0, d1, ratio=1.0)
    monkeypatch.setattr("sfmcli.matching.BLOCK_BYTES", 4 * 190 * 10)  # 10 rows per block
    blocks = match_nn(d0, d1, ratio=1.0)
    np.testing.assert_array_equal(whole.idx1, blocks.idx1)
    np.testing.assert_array_equal(whole.mutual, blocks.mutual)
    np.testing.assert_allclose(whole.ratio, blocks.ratio)


def test_fused_reduction_equals_the_numpy_one(monkeypatch):
    """The numba block reduction gives exactly the numpy one's matches, ratios and mutual flags, ties included
    (duplicated descriptors on both sides), across several blocks."""
    from sfmcli import matching

    if matching._fused_kernel() is None:
        pytest.skip("numba is not importable")
    rng = np.random.default_rng(4)
    d0 = unit(rng.normal(size=(403, 128)))
    d1 = unit(rng.normal(size=(311, 128)))
    d0[10:20] = d0[0]  # rows tied to each other
    d1[5] = d1[7]  # two identical columns: the first wins
    d0[30] = d1[5]
    monkeypatch.setattr(matching, "BLOCK_BYTES", 4 * 311 * 37)  # 37 rows per block
    out = {}
    for name, threshold in (("numpy", 10**12), ("fused", 0)):
        monkeypatch.setattr(matching, "FUSED_MIN_PRODUCT", threshold)
        out[name] = match_nn(d0, d1, ratio=1.0)
    for key in ("idx0", "idx1", "ratio", "mutual"):
        np.testing.assert_array_equal(getattr(out["numpy"], key), getattr(out["fused"], key))
    assert out["fused"].idx1[30] == 5 and out["fused"].mutual.sum() > 100
    single = match_nn(d0, d1[:1], ratio=1.0)
    assert np.all(single.idx1 == 0) and np.all(single.ratio == 1.0)


def sift_like(rng: np.random.Generator, n: int) -> np.ndarray:
    """Non-negative unit descriptors, as SIFT and RootSIFT are."""
    return unit(np.abs(rng.normal(size=(n, 128))) ** 2)


def test_bf16_route_equals_the_exact_search(monkeypatch):
    """The bf16 candidate search gives the exact search's nearest, second-nearest and mutual neighbours, ties
    and overflowing candidate slots included (more tied columns, and more tied rows, than BF16_SLOTS)."""
    from sfmcli import matching

    kernels = matching._bf16_kernels()
    if kernels is None:
        pytest.skip("no native bf16 products on this CPU (or numba not importable)")
    rng = np.random.default_rng(5)
    d1 = sift_like(rng, 3050)
    d0 = unit(np.abs(d1[rng.integers(0, 3050, 3100)] + 0.02 * rng.normal(size=(3100, 128))))
    d0[:1000] = sift_like(rng, 1000)  # rows without a true match: ratios near 1, many near-ties
    d1[5] = d1[7]  # two identical columns: the first wins
    d0[30] = d1[5]
    d1[100:240] = d1[99]  # 141 identical columns: row 31's candidates overflow
    d0[31] = d1[99]
    d0[2000:2140] = d0[1999]  # 141 identical rows: column 200's candidates overflow
    d1[200] = d0[1999]
    assert matching._bf16_exact(d0, d1)
    exact = matching._nearest_fp32(d0, d1)
    bf16 = matching._nearest_bf16(d0, d1, kernels)
    for name, a, b in zip(("first", "second", "best row"), exact, bf16, strict=True):
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert matching.BF16_SLOTS < 141
    assert bf16[0][30] == 5 and bf16[0][31] == 99 and bf16[1][31] == 100 and bf16[2][200] == 1999
    spy = []
    monkeypatch.setattr(matching, "_nearest_bf16", lambda *args: spy.append(1) or bf16)
    matching.match_nn(d0, d1, ratio=1.0)
    assert spy == [1]
    matching.match_nn(-d0, d1, ratio=1.0)  # negative entries: the bound does not hold, the exact search runs
    matching.match_nn(2 * d0, d1, ratio=1.0)  # not unit
    assert spy == [1]


def test_bf16_route_only_within_its_bound():
    from sfmcli import matching

    d = sift_like(np.random.default_rng(6), 10)
    assert matching._bf16_exact(d, d)
    assert not matching._bf16_exact(d - 0.01, d) and not matching._bf16_exact(d, 1.01 * d)
