"""Reader for the `hpatches-sequences-release` layout.

ROOT holds one folder per sequence, `i_*` (illumination changes) or `v_*` (viewpoint changes), each with
images `1.ppm` .. `6.ppm` and ground-truth homographies `H_1_2` .. `H_1_6` (3x3, whitespace-separated text)
mapping pixels of image 1 to image k. Missing images and malformed H files raise InputError naming the file.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sfmcli.errors import InputError

IMAGE_EXTENSIONS = (".ppm", ".png", ".jpg")


@dataclass
class HPatchesPair:
    """One evaluation pair (1, k) of a sequence: `image0` / `image1` paths, `H` (3,3) float64 ground truth
    mapping image0 pixels to image1, `sequence` name and `split` ("i" or "v")."""

    sequence: str
    split: str
    index: int
    image0: Path
    image1: Path
    H: np.ndarray

    @property
    def name(self) -> str:
        return f"{self.sequence}/1-{self.index}"


def read_homography(path: str | os.PathLike) -> np.ndarray:
    """Read a 3x3 homography from a text file (three rows of three numbers); InputError if malformed."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"homography file not found: {path}")
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read homography file {path}: {exc}") from exc
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        raise InputError(f"malformed homography file {path}: expected 3 rows of 3 numbers")
    try:
        H = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"malformed homography file {path}: {exc}") from exc
    if not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise InputError(f"malformed homography file {path}: not a finite invertible 3x3 matrix")
    return H


def _image(folder: Path, stem: str) -> Path:
    for ext in IMAGE_EXTENSIONS:
        if (folder / f"{stem}{ext}").is_file():
            return folder / f"{stem}{ext}"
    raise InputError(f"image not found: {folder / (stem + '.ppm')}")


def _selected(name: str, patterns: Sequence[str] | None) -> bool:
    return not patterns or any(name == p or name.startswith(p) for p in patterns)


def load_hpatches(root: str | os.PathLike, sequences: Sequence[str] | None = None) -> list[HPatchesPair]:
    """All pairs (1, k), k = 2..6, of the sequences under `root`, sorted by sequence name.

    `sequences` keeps sequences whose name equals or starts with one of the given strings (e.g. "i_",
    "v_bird"). Raises InputError when `root` is not a folder, holds no `i_*`/`v_*` sequence, the filter
    matches nothing, or an image / H file is missing or malformed.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"HPatches root is not a folder: {root}")
    folders = sorted(p for p in root.iterdir() if p.is_dir() and p.name[:2] in ("i_", "v_"))
    if not folders:
        raise InputError(f"no HPatches sequences (i_* / v_* folders) in {root}")
    folders = [f for f in folders if _selected(f.name, sequences)]
    if not folders:
        raise InputError(f"--sequences {','.join(sequences or [])} matches no sequence in {root}")
    pairs = []
    for folder in folders:
        image0 = _image(folder, "1")
        for k in range(2, 7):
            H = read_homography(folder / f"H_1_{k}")
            pairs.append(HPatchesPair(folder.name, folder.name[0], k, image0, _image(folder, str(k)), H))
    return pairs
