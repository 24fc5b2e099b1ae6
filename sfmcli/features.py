"""Image loading and SIFT / RootSIFT feature extraction (OpenCV), with an npz cache format.

`load_image` turns a path into a (possibly downscaled) uint8 array, raising InputError for anything that is
not a readable image; `extract_sift` returns the strongest (or largest) keypoints with L2-unit descriptors.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sfmcli.errors import InputError

# Longer image side above which SIFT runs on a downscaled copy: COLMAP's default SiftExtraction.max_image_size.
# A 32-megapixel photo at full size took 7.6 GB and 5.3 s; at 3200 px 1.6 GB and 1.1 s.
SIFT_MAX_SIZE = 3200
SIFT_CONTRAST = 0.04  # OpenCV's contrastThreshold (its DoG threshold is this / 3 layers)
COLMAP_CONTRAST = 0.02  # = COLMAP's peak_threshold 0.02 / 3 on OpenCV's scale
SIFT_KEEP = ("response", "scale")
# what matching keeps by default: the largest scales (pose AUC@5 on the validation collections, ratio 0.8:
# PoseLib 83.7 against 63.7 with the strongest responses, pruner + PoseLib 86.1 against 65.3; 2026-12-16)
SIFT_KEEP_DEFAULT = "scale"


def check_sift_keep(keep: str) -> None:
    """InputError naming --sift-keep unless `keep` is one of SIFT_KEEP."""
    if keep not in SIFT_KEEP:
        raise InputError(f"--sift-keep must be one of {', '.join(SIFT_KEEP)}, got {keep!r}")


@dataclass
class LoadedImage:
    """A decoded image: `image` (H,W) uint8 gray or (H,W,3) uint8 BGR, `scale` = new size / original size,
    `original_size` (w, h) before resizing, and the source `path`."""

    image: np.ndarray
    scale: float
    original_size: tuple[int, int]
    path: Path


def load_image(path: str | os.PathLike, max_size: int | None = None, grayscale: bool = True,
               exif_orientation: bool = True) -> LoadedImage:
    """Read an image file; if `max_size` is given, downscale so that the longer side is at most `max_size`.
    The EXIF orientation is applied unless `exif_orientation` is False (COLMAP reads the stored pixel layout).

    Raises InputError (one line naming the file) for a missing path, a folder, an empty or undecodable file.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"image not found: {path}")
    if path.is_dir():
        raise InputError(f"expected an image file but got a folder: {path}")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"cannot read image {path}: {exc.strerror or exc}") from exc
    if data.size == 0:
        raise InputError(f"image file is empty: {path}")
    try:
        flags = (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR) | \
            (0 if exif_orientation else cv2.IMREAD_IGNORE_ORIENTATION)
        image = cv2.imdecode(data, flags)
    except cv2.error:  # e.g. a header claiming more than OpenCV's limit of 2^30 pixels
        raise InputError(f"cannot decode image (corrupt, or larger than OpenCV's 2^30-pixel limit): {path}") \
            from None
    if image is None or image.size == 0:
        raise InputError(f"cannot decode image (corrupt or unsupported format): {path}")
    h, w = image.shape[:2]
    image, scale = downscale(image, max_size)
    return LoadedImage(image=image, scale=scale, original_size=(w, h), path=path)


def downscale(image: np.ndarray, max_size: int | None) -> tuple[np.ndarray, float]:
    """`image` resized (area interpolation) so that its longer side is at most `max_size` (None: unchanged), and
    the scale new / old (1.0 when unchanged). InputError for a non-positive max_size."""
    if max_size is None:
        return image, 1.0
    if max_size <= 0:
        raise InputError(f"max_size must be positive, got {max_size}")
    h, w = image.shape[:2]
    if max(w, h) <= max_size:
        return image, 1.0
    scale = max_size / max(w, h)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), scale


@dataclass
class Features:
    """Keypoints of one image, strongest (or largest: `extract_sift`'s keep) first: `keypoints` (N,2) float32
    pixels (x, y), `descriptors` (N,128) float32 with unit L2 norm, `scores` (N,) detector responses, `sizes`
    (N,), `angles` (N,) degrees, `image_size` (w, h) of the image they were extracted from."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    sizes: np.ndarray
    angles: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.keypoints)

    def save(self, path: str | os.PathLike) -> None:
        """Write the features to an .npz file (atomically)."""
        from sfmcli.io import atomic_write

        with atomic_write(path, suffix=".npz") as tmp:
            np.savez(tmp, keypoints=self.keypoints, descriptors=self.descriptors, scores=self.scores,
                     sizes=self.sizes, angles=self.angles, image_size=np.asarray(self.image_size, np.int64))

    @classmethod
    def load(cls, path: str | os.PathLike) -> Features:
        """Read features written by `save`; InputError if the file is missing or not such a file."""
        path = Path(path)
        try:
            with np.load(path) as data:
                w, h = (int(v) for v in data["image_size"])
                return cls(keypoints=data["keypoints"].astype(np.float32),
                           descriptors=data["descriptors"].astype(np.float32),
                           scores=data["scores"].astype(np.float32), sizes=data["sizes"].astype(np.float32),
                           angles=data["angles"].astype(np.float32), image_size=(w, h))
        except FileNotFoundError as exc:
            raise InputError(f"feature file not found: {path}") from exc
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"not a valid feature file: {path} ({exc})") from exc


def extract_sift(image: np.ndarray, max_keypoints: int = 2000, rootsift: bool = False,
                 max_size: int | None = SIFT_MAX_SIZE, contrast: float = SIFT_CONTRAST,
                 keep: str = SIFT_KEEP_DEFAULT) -> Features:
    """Detect SIFT keypoints on `image` ((H,W) uint8, or BGR which is converted to gray) and describe them.

    `contrast` is OpenCV's contrastThreshold. Keeps `max_keypoints` (0 or None = all): with keep="response"
    the strongest responses, sorted by response; with keep="scale" the largest scales, sorted by scale
    (COLMAP's rule: large features repeat across viewpoint and scale changes, the strongest small ones
    mostly do not). Descriptors are
    L2-normalised SIFT, or RootSIFT (L1-normalise, square root; also unit L2) when `rootsift` is set. An image
    whose longer side exceeds `max_size` (None: no limit) is detected on a copy downscaled to it; keypoints and
    sizes are mapped back to `image`'s pixels, and `image_size` is always `image`'s (as COLMAP's
    SiftExtraction.max_image_size).
    """
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"extract_sift expects an (H,W) uint8 image, got {image.shape} {image.dtype}")
    limit = int(max_keypoints or 0)
    h, w = image.shape
    small, _ = downscale(image, max_size)
    # per-axis factors: the resized size is rounded, and cv2.resize maps each axis by its own ratio
    scale = np.array([small.shape[1] / w, small.shape[0] / h])
    if keep not in SIFT_KEEP:
        raise ValueError(f"keep must be one of {SIFT_KEEP}, got {keep!r}")
    if keep == "response":
        sift = cv2.SIFT_create(nfeatures=limit, contrastThreshold=contrast)
        kps, desc = sift.detectAndCompute(small, None)
    else:  # detect all, describe only the largest
        sift = cv2.SIFT_create(contrastThreshold=contrast)
        kps = sift.detect(small, None)
        if limit > 0 and len(kps) > limit:
            sizes = np.array([k.size for k in kps], np.float32)
            kps = [kps[i] for i in np.argsort(-sizes, kind="stable")[:limit]]
        kps, desc = sift.compute(small, kps) if kps else ((), None)
    if not kps:
        empty = np.zeros(0, np.float32)
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), empty, empty.copy(),
                        empty.copy(), (w, h))
    scores = np.array([k.response for k in kps], np.float32)
    sizes = np.array([k.size for k in kps], np.float32)
    order = np.argsort(-(scores if keep == "response" else sizes), kind="stable")
    if limit > 0:
        order = order[:limit]
    desc = desc[order].astype(np.float32)
    if rootsift:
        desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12))
    else:
        desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    points = np.array([kps[i].pt for i in order], np.float64).reshape(-1, 2)
    return Features(
        keypoints=((points + 0.5) / scale - 0.5).astype(np.float32),  # pixel centres at integers
        descriptors=np.ascontiguousarray(desc, np.float32),
        scores=scores[order],
        sizes=(sizes[order] / scale.mean()).astype(np.float32),
        angles=np.array([kps[i].angle for i in order], np.float32),
        image_size=(w, h),
    )


_DIGESTS: dict[tuple[str, int, int], str] = {}  # (resolved path, size, mtime) -> content digest


def file_digest(path: Path) -> str:
    """SHA-1 of the file's bytes, remembered per (path, size, mtime) within the process."""
    st = path.stat()
    stamp = (str(path), st.st_size, st.st_mtime_ns)
    if stamp not in _DIGESTS:
        _DIGESTS[stamp] = hashlib.sha1(path.read_bytes()).hexdigest()
    return _DIGESTS[stamp]


def feature_cache_key(image_path: str | os.PathLike, settings: dict) -> str:
    """A hex key identifying the features of `image_path` under `settings` (JSON-serialisable): it changes
    when the file's content or any setting changes, and not when the file is copied, moved or touched."""
    blob = json.dumps({"content": file_digest(Path(image_path).resolve()), "settings": settings},
                      sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()


def colmap_keypoints(feat: Features) -> np.ndarray:
    """(N,4) float32 [x + 0.5, y + 0.5, scale (OpenCV size / 2), orientation (radians)] for COLMAP."""
    kp = np.asarray(feat.keypoints, np.float32).reshape(-1, 2) + 0.5
    return np.ascontiguousarray(np.concatenate(
        [kp, np.asarray(feat.sizes, np.float32).reshape(-1, 1) / 2,
         np.deg2rad(np.asarray(feat.angles, np.float32)).reshape(-1, 1)], axis=1), np.float32)


def colmap_descriptors(desc: np.ndarray) -> np.ndarray:
    """(N,128) unit-norm float descriptors -> COLMAP's uint8 SIFT: min(255, round(512 x value))."""
    return np.ascontiguousarray(np.clip(np.round(512.0 * np.asarray(desc, np.float32)), 0, 255), np.uint8)
