"""Training batches from OANet-layout HDF5 files (YFCC100M/SUN3D dumps or `sfmcli synth dataset`)."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from sfmcli.datasets.oanet_h5 import OANetH5
from sfmcli.errors import InputError
from sfmcli.geometry import essential_from_pose, symmetric_epipolar_distance
from sfmcli.side_info import parse_side_info, side_features

MIN_AUGMENTED = 64  # a crop or virtual rotation that leaves fewer correspondences is not applied


def virtual_correspondences(E: np.ndarray, step: float = 0.1) -> np.ndarray:
    """A grid of points in [-1, 1)^2 moved onto E by cv2.correctMatches: (V, 4) float32 exact correspondences."""
    xx, yy = np.meshgrid(np.arange(-1, 1, step), np.arange(-1, 1, step))
    p = np.stack([xx.ravel(), yy.ravel()], 1).reshape(1, -1, 2)
    p0, p1 = cv2.correctMatches(E.reshape(3, 3), p, p.copy())
    return np.concatenate([p0.reshape(-1, 2), p1.reshape(-1, 2)], 1).astype(np.float32)


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation (3,3) about a uniformly random axis by an angle uniform in [-max_deg, max_deg] degrees."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return cv2.Rodrigues(axis * np.deg2rad(rng.uniform(-max_deg, max_deg)))[0]


def rotate_camera(x: np.ndarray, R: np.ndarray, t: np.ndarray, camera: int, Rv: np.ndarray):
    """Turn camera `camera` (0 or 1) about its centre by Rv (3,3): its normalised points of x (N,4) become
    Rv [x, 1] (dehomogenised) and the relative pose (camera 0 -> 1) becomes (R Rv^T, t) for camera 0, (Rv R, Rv t)
    for camera 1, which keeps every correspondence exactly on the new epipolar geometry. Returns (x', R', t',
    keep (N,) bool: in front of the turned camera and inside the bounding box of that image's original points)."""
    cols = slice(2 * camera, 2 * camera + 2)
    pts = x[:, cols].astype(np.float64)
    b = np.concatenate([pts, np.ones((len(x), 1))], axis=1) @ Rv.T
    front = b[:, 2] > 1e-6
    moved = b[:, :2] / np.where(front, b[:, 2], 1.0)[:, None]
    lo, hi = pts.min(0), pts.max(0)
    keep = front & (moved >= lo).all(1) & (moved <= hi).all(1)
    out = x.copy()
    out[:, cols] = moved
    R2, t2 = (R @ Rv.T, t) if camera == 0 else (Rv @ R, Rv @ t)
    return out, R2, t2, keep


def local_turn(pts: np.ndarray, Rv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How turning a camera by Rv (3,3) turns and zooms the image about each of its normalised points pts (N,2):
    the rotation angle (degrees, OpenCV's keypoint-angle sense: x right, y down) and log scale of the Jacobian of
    p -> Rv [p, 1] (dehomogenised) at each point, so that a keypoint's orientation gains the angle and its log
    size the scale. Returns two (N,) arrays."""
    b = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ Rv.T
    m = b[:, :2] / b[:, 2:]
    J = (Rv[None, :2, :2] - m[:, :, None] * Rv[None, 2:, :2]) / b[:, 2, None, None]  # (N, 2, 2)
    angle = np.degrees(np.arctan2(J[:, 1, 0] - J[:, 0, 1], J[:, 0, 0] + J[:, 1, 1]))
    return angle, 0.5 * np.log(np.abs(np.linalg.det(J)))


def random_crop(rng: np.random.Generator, x: np.ndarray, min_side: float) -> np.ndarray:
    """A random sub-window of one image (chosen at random): each side a uniform share in [min_side, 1] of the
    bounding box of that image's points, placed at random in it. Returns keep (N,) bool of the points inside."""
    cols = slice(2 * int(rng.integers(2)), None)
    pts = x[:, cols][:, :2]
    lo, hi = pts.min(0), pts.max(0)
    size = (hi - lo) * rng.uniform(min_side, 1.0, 2)
    start = lo + (hi - lo - size) * rng.uniform(0.0, 1.0, 2)
    return ((pts >= start) & (pts <= start + size)).all(1)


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

    Label-preserving augmentation (training only): with `crop_prob` a random sub-window of one image
    (`random_crop`, sides of at least `crop_min_side` of its points' extent); each camera turned about its centre
    with probability 1/2 by a random rotation of up to `rotate_deg` degrees (`rotate_camera`; its labels recomputed
    under the new pose, points that leave the image dropped); with `augment` the two images swapped with probability
    1/2. A crop or a turn that would leave fewer than MIN_AUGMENTED correspondences is skipped.

    `side` names the side information (`sfmcli.side_info`, e.g. "ratio,angle,scale"); the turns and the swap move
    the orientation changes and log size ratios with the images (`local_turn`; the swap negates them).

    Item: "x" (num_corr, 4), "ys" (num_corr,), "E" (3, 3), "virt" (V, 4), "R" (3, 3), "t" (3,), with `side`
    "side" (num_corr, channels).
    """

    MIN_AFTER_RATIO_TEST = 32

    def __init__(self, path: str | list, num_corr: int = 2000, side: str = "", augment: bool = False,
                 seed: int = 0, ratio_test_prob: float = 0.0, ratio_test: float = 0.8, rotate_deg: float = 0.0,
                 crop_prob: float = 0.0, crop_min_side: float = 0.5):
        self.data = OANetFiles(path)
        self.num_corr = num_corr
        self.side = ",".join(parse_side_info(side))
        if {"angle", "scale"} & set(parse_side_info(side)):
            lacking = [str(f.path) for f in self.data.files if not f.has_keypoint_geometry]
            if lacking:
                raise InputError(f"side information {self.side} needs the keypoints' orientations and sizes, which "
                                 f"{', '.join(lacking)} lacks (rebuild it with `sfmcli dataset from-model` or "
                                 f"`sfmcli synth dataset`)")
        self.augment = augment
        self.seed = seed
        self.ratio_test_prob = ratio_test_prob
        self.ratio_test = ratio_test
        self.rotate_deg = rotate_deg
        self.crop_prob = crop_prob
        self.crop_min_side = crop_min_side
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
        x, ys, R, t = item["xs"][pool], item["ys"][pool], item["R"], item["t"]
        angles, log_scales = item["angles"][pool].astype(np.float64), item["log_scales"][pool].astype(np.float64)
        relabel = False
        if self.crop_prob > 0 and rng.random() < self.crop_prob:
            keep = random_crop(rng, x, self.crop_min_side)
            if keep.sum() >= MIN_AUGMENTED:
                pool, x, ys, angles, log_scales = pool[keep], x[keep], ys[keep], angles[keep], log_scales[keep]
        for camera in (0, 1) if self.rotate_deg > 0 else ():
            if rng.random() < 0.5:
                Rv = random_rotation(rng, self.rotate_deg)
                x2, R2, t2, keep = rotate_camera(x, R, t, camera, Rv)
                if keep.sum() >= MIN_AUGMENTED:
                    turn, zoom = local_turn(x[:, 2 * camera: 2 * camera + 2].astype(np.float64), Rv)
                    sign = 1.0 if camera == 1 else -1.0  # the changes are image 1's less image 0's
                    angles, log_scales = angles + sign * turn, log_scales + sign * zoom
                    pool, x, R, t, relabel = pool[keep], x2[keep], R2, t2, True
                    angles, log_scales = angles[keep], log_scales[keep]
        if relabel:
            ys = symmetric_epipolar_distance(x[:, :2], x[:, 2:], essential_from_pose(R, t)).astype(np.float32)
        n = len(pool)
        order = rng.permutation(n)[: self.num_corr]
        if n < self.num_corr:
            order = np.concatenate([order, rng.integers(0, n, self.num_corr - n)])
        sel, x, ys, angles, log_scales = pool[order], x[order], ys[order], angles[order], log_scales[order]
        if self.augment and rng.random() < 0.5:  # swap the two images: R -> R^T, t -> -R^T t
            x = x[:, [2, 3, 0, 1]]
            R, t = R.T, -R.T @ t
            angles, log_scales = -angles, -log_scales
        E = essential_from_pose(R, t)
        E = E / np.linalg.norm(E)
        out = {"x": torch.from_numpy(np.ascontiguousarray(x, np.float32)),
               "ys": torch.from_numpy(ys.astype(np.float32)), "E": torch.from_numpy(E.astype(np.float32)),
               "virt": torch.from_numpy(virtual_correspondences(E)), "R": torch.from_numpy(R.astype(np.float32)),
               "t": torch.from_numpy(t.astype(np.float32))}
        if self.side:
            out["side"] = torch.from_numpy(side_features(self.side, item["ratios"][sel], angles, log_scales))
        return out
