"""Training batches from OANet-layout HDF5 files (YFCC100M/SUN3D dumps or `sfmcli synth dataset`)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from sfmcli.datasets.oanet_h5 import OANetH5
from sfmcli.geometry import essential_from_pose


def virtual_correspondences(E: np.ndarray, step: float = 0.1) -> np.ndarray:
    """A grid of points in [-1, 1)^2 moved onto E by cv2.correctMatches: (V, 4) float32 exact correspondences."""
    xx, yy = np.meshgrid(np.arange(-1, 1, step), np.arange(-1, 1, step))
    p = np.stack([xx.ravel(), yy.ravel()], 1).reshape(1, -1, 2)
    p0, p1 = cv2.correctMatches(E.reshape(3, 3), p, p.copy())
    return np.concatenate([p0.reshape(-1, 2), p1.reshape(-1, 2)], 1).astype(np.float32)


class OANetFiles:
    """Several OANet-layout files read as one sequence of pairs (e.g. YFCC100M + SUN3D, or rendered shards)."""

    def __init__(self, paths: str | list):
        paths = [p for p in paths.split(",") if p] if isinstance(paths, str) else list(paths)
        self.files = [OANetH5(p) for p in paths]
        self.offsets = np.cumsum([0] + [len(f) for f in self.files])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, index: int) -> dict:
        k = int(np.searchsorted(self.offsets, index, side="right")) - 1
        return self.files[k][index - int(self.offsets[k])]


class PairDataset(torch.utils.data.Dataset):
    """Pairs of one or more OANet-layout files (comma-separated paths) with `num_corr` correspondences each (a
    random subset when more, every one plus random repeats when fewer), the unit-norm E_gt and its virtual
    correspondences.

    With probability `ratio_test_prob` a pair is first reduced to its correspondences whose stored ratio-test
    value is below `ratio_test` (when at least MIN_AFTER_RATIO_TEST are), so that the network also sees the
    cleaner distribution of ratio-tested matches that users feed it.

    Item: "x" (num_corr, 4), "ys" (num_corr,), "E" (3, 3), "virt" (V, 4), "R" (3, 3), "t" (3,), optional
    "side" (num_corr, 1) ratio-test values.
    """

    MIN_AFTER_RATIO_TEST = 32

    def __init__(self, path: str | list, num_corr: int = 2000, use_ratio: bool = False, augment: bool = False,
                 seed: int = 0, ratio_test_prob: float = 0.0, ratio_test: float = 0.8):
        self.data = OANetFiles(path)
        self.num_corr = num_corr
        self.use_ratio = use_ratio
        self.augment = augment
        self.seed = seed
        self.ratio_test_prob = ratio_test_prob
        self.ratio_test = ratio_test
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, index: int) -> dict:
        item = self.data[index]
        rng = np.random.default_rng((self.seed, self.epoch, index))
        pool = np.arange(len(item["xs"]))
        if self.ratio_test_prob > 0 and rng.random() < self.ratio_test_prob:
            passed = np.flatnonzero(np.asarray(item["ratios"]).reshape(-1) < self.ratio_test)
            if len(passed) >= self.MIN_AFTER_RATIO_TEST:
                pool = passed
        n = len(pool)
        sel = pool[rng.permutation(n)[: self.num_corr]]
        if n < self.num_corr:
            sel = np.concatenate([sel, pool[rng.integers(0, n, self.num_corr - n)]])
        x, ys = item["xs"][sel], item["ys"][sel]
        R, t = item["R"], item["t"]
        if self.augment and rng.random() < 0.5:  # swap the two images: R -> R^T, t -> -R^T t
            x = x[:, [2, 3, 0, 1]]
            R, t = R.T, -R.T @ t
        E = essential_from_pose(R, t)
        E = E / np.linalg.norm(E)
        out = {"x": torch.from_numpy(np.ascontiguousarray(x, np.float32)),
               "ys": torch.from_numpy(ys.astype(np.float32)), "E": torch.from_numpy(E.astype(np.float32)),
               "virt": torch.from_numpy(virtual_correspondences(E)), "R": torch.from_numpy(R.astype(np.float32)),
               "t": torch.from_numpy(t.astype(np.float32))}
        if self.use_ratio:
            out["side"] = torch.from_numpy(item["ratios"][sel].astype(np.float32)[:, None])
        return out
