"""Pair lists in the SuperGlue/LoFTR `pairs_with_gt.txt` format.

One pair per line: `name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)`, all matrices row-major; T_0to1 (4,4) maps
camera-0 coordinates to camera-1 coordinates. Blank lines and lines starting with '#' are ignored. Without
`require_gt`, lines with only `name0 name1` (or `name0 name1 rot0 rot1`) are accepted too.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sfmcli.errors import InputError
from sfmcli.io import atomic_write

NUM_FIELDS = 2 + 2 + 9 + 9 + 16


@dataclass
class PairGT:
    """One image pair: names, EXIF-style rotations (0-3 quarter turns), and, when known, intrinsics K0, K1
    (3,3) and the relative pose T_0to1 (4,4)."""

    name0: str
    name1: str
    rot0: int = 0
    rot1: int = 0
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    T_0to1: np.ndarray | None = None

    @property
    def R(self) -> np.ndarray | None:
        """Rotation (3,3) from camera 0 to camera 1, or None without ground truth."""
        return None if self.T_0to1 is None else self.T_0to1[:3, :3]

    @property
    def t(self) -> np.ndarray | None:
        """Translation (3,) from camera 0 to camera 1 (X1 = R X0 + t), or None without ground truth."""
        return None if self.T_0to1 is None else self.T_0to1[:3, 3]

    def to_line(self) -> str:
        """The pair as one line of the format (ground truth required)."""
        if self.K0 is None or self.K1 is None or self.T_0to1 is None:
            raise ValueError(f"pair {self.name0} {self.name1} has no ground truth to write")
        nums = np.concatenate([np.ravel(self.K0), np.ravel(self.K1), np.ravel(self.T_0to1)])
        return " ".join([self.name0, self.name1, str(self.rot0), str(self.rot1)] + [f"{v:.10g}" for v in nums])


def _parse_line(tokens: list[str], where: str, require_gt: bool) -> PairGT:
    """Parse the whitespace-separated tokens of one line; InputError naming `where` (file:line) if malformed."""
    allowed = (NUM_FIELDS,) if require_gt else (2, 4, NUM_FIELDS)
    if len(tokens) not in allowed:
        expect = " or ".join(str(n) for n in allowed)
        raise InputError(f"{where}: expected {expect} fields (name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)), "
                         f"got {len(tokens)}")
    pair = PairGT(tokens[0], tokens[1])
    if len(tokens) == 2:
        return pair
    try:
        pair.rot0, pair.rot1 = int(tokens[2]), int(tokens[3])
    except ValueError:
        raise InputError(f"{where}: rot0/rot1 must be integers 0-3, got {tokens[2]!r} {tokens[3]!r}") from None
    if pair.rot0 not in range(4) or pair.rot1 not in range(4):
        raise InputError(f"{where}: rot0/rot1 must be 0-3 quarter turns, got {pair.rot0} {pair.rot1}")
    if len(tokens) == 4:
        return pair
    try:
        nums = np.array([float(v) for v in tokens[4:]], np.float64)
    except ValueError as exc:
        raise InputError(f"{where}: non-numeric matrix entry ({exc})") from None
    if not np.all(np.isfinite(nums)):
        raise InputError(f"{where}: matrix entries must be finite numbers")
    pair.K0, pair.K1, pair.T_0to1 = nums[:9].reshape(3, 3), nums[9:18].reshape(3, 3), nums[18:].reshape(4, 4)
    for label, K in (("K0", pair.K0), ("K1", pair.K1)):
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
            raise InputError(f"{where}: {label} is not an intrinsics matrix (positive fx, fy; last row 0 0 1)")
    if not np.allclose(pair.T_0to1[3], [0, 0, 0, 1]):
        raise InputError(f"{where}: last row of T_0to1 must be 0 0 0 1")
    R = pair.T_0to1[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise InputError(f"{where}: the rotation part of T_0to1 is not a rotation matrix")
    return pair


def read_pairs(path: str | os.PathLike, require_gt: bool = True) -> list[PairGT]:
    """Read a pairs file; InputError (naming file and line) for a missing file, malformed lines or no pairs."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"pairs file not found: {path}" if not path.exists() else f"not a file: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read pairs file {path}: {exc}") from None
    pairs = []
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        pairs.append(_parse_line(tokens, f"{path}:{number}", require_gt))
    if not pairs:
        raise InputError(f"no pairs in {path}")
    return pairs


def write_pairs(path: str | os.PathLike, pairs: list[PairGT]) -> None:
    """Write pairs with ground truth to `path` (atomically), one line each."""
    lines = [pair.to_line() for pair in pairs]
    with atomic_write(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def relative_pose(R0: np.ndarray, t0: np.ndarray, R1: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """T_0to1 (4,4) from two world-to-camera poses (R (3,3), t (3,)): X1 = R1 R0^T X0 + (t1 - R1 R0^T t0)."""
    R = np.asarray(R1, np.float64) @ np.asarray(R0, np.float64).T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t1) - R @ np.ravel(t0)
    return T
