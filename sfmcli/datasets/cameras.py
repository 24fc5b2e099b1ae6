"""Camera lists in the `cameras.txt` format of fountain-P11 and `sfmcli synth` scenes: one line per image,
`name fx fy cx cy R(9, world-to-camera, row-major) t(3) width height` (X_cam = R X_world + t), '#' comments."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sfmcli.datasets.pairs import PairGT, relative_pose
from sfmcli.errors import InputError
from sfmcli.io import atomic_write


@dataclass
class Camera:
    """Pinhole camera: `K` (3,3), world-to-camera `R` (3,3) and `t` (3,), image `width` x `height`."""

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        """Camera centre (3,) in world coordinates."""
        return -self.R.T @ self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N,3) -> pixel coordinates (N,2) and depths (N,) (camera z)."""
        Xc = np.asarray(X, np.float64) @ self.R.T + self.t
        x = Xc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return x[:, :2] / x[:, 2:], Xc[:, 2]

    def unproject(self, pts: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (N,2) with depths (N,) (camera z) -> world points (N,3)."""
        rays = np.concatenate([np.asarray(pts, np.float64), np.ones((len(pts), 1))], 1) @ np.linalg.inv(self.K).T
        return (rays * np.asarray(depth, np.float64)[:, None] - self.t) @ self.R


def read_cameras(path: str | os.PathLike) -> dict[str, Camera]:
    """Read a cameras.txt (`name fx fy cx cy R(9, world-to-camera, row-major) t(3) width height` per line,
    '#' comments), as in fountain-P11 and `sfmcli synth` scenes. InputError naming file:line if malformed."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"cameras file not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read cameras file {path}: {exc}") from None
    cams = {}
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        try:
            if len(tokens) != 19:
                raise ValueError(f"expected 19 fields, got {len(tokens)}")
            v = [float(x) for x in tokens[1:17]]
            w, h = int(tokens[17]), int(tokens[18])
            if not all(np.isfinite(v)) or min(v[0], v[1], w, h) <= 0:
                raise ValueError("values must be finite, focal lengths and size positive")
        except ValueError as exc:
            raise InputError(f"{path}:{number}: expected 'name fx fy cx cy R(9) t(3) width height' ({exc})") \
                from None
        K = np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1]], np.float64)
        cams[tokens[0]] = Camera(tokens[0], K, np.array(v[4:13]).reshape(3, 3), np.array(v[13:16]), w, h)
    if not cams:
        raise InputError(f"no cameras in {path}")
    return cams


def write_cameras(path: str | os.PathLike, cameras: list[Camera]) -> None:
    """Write `cameras` to `path` (atomically) in the format `read_cameras` reads."""
    lines = ["# name fx fy cx cy  R(9, world-to-camera, row-major)  t(3)  width height"]
    for cam in cameras:
        nums = [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], *cam.R.ravel(), *cam.t]
        lines.append(" ".join([cam.name] + [f"{v:.10g}" for v in nums] + [str(cam.width), str(cam.height)]))
    with atomic_write(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def pairs_from_cameras(cameras: dict[str, Camera], min_gap: int = 1, max_gap: int | None = None) -> list[PairGT]:
    """Every pair of images, in name order, whose index gap j - i lies in [min_gap, max_gap], with its
    intrinsics and ground-truth relative pose (e.g. fountain-P11's wide-baseline pairs: min_gap 4)."""
    if min_gap < 1 or (max_gap is not None and max_gap < min_gap):
        raise InputError(f"need 1 <= min gap <= max gap, got {min_gap} and {max_gap}")
    names = sorted(cameras)
    pairs = []
    for i, a in enumerate(names):
        for j in range(i + min_gap, len(names) if max_gap is None else min(len(names), i + max_gap + 1)):
            ca, cb = cameras[a], cameras[names[j]]
            pairs.append(PairGT(a, cb.name, 0, 0, ca.K, cb.K, relative_pose(ca.R, ca.t, cb.R, cb.t)))
    if not pairs:
        raise InputError(f"no image pairs with a gap of {min_gap} to {max_gap} among {len(names)} cameras")
    return pairs
