"""Match visualisation: two images side by side with inlier (green) and outlier (red) lines."""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np

from sfmcli.errors import InputError
from sfmcli.io import atomic_write

GREEN = (0, 200, 0)  # BGR
RED = (0, 0, 230)


def _to_bgr(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()


def _resize_to_height(img: np.ndarray, height: int) -> tuple[np.ndarray, float]:
    h, w = img.shape[:2]
    if h == height:
        return img, 1.0
    s = height / h
    return cv2.resize(img, (max(1, round(w * s)), height), interpolation=cv2.INTER_AREA), s


def render_matches(img0: np.ndarray, img1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                   matches: np.ndarray, inliers: np.ndarray | None = None, max_lines: int = 1000,
                   title_lines: Sequence[str] = (), seed: int = 0) -> np.ndarray:
    """Canvas (H, W0+W1, 3) uint8 BGR with both images at the same height and one line per match.

    `img0`, `img1`: (H,W) gray or (H,W,3) BGR; `kpts0`/`kpts1` (N,2) pixels in those images; `matches` (M,2)
    indices into them; `inliers` (M,) bool (None = all outliers, red). At most `max_lines` lines are drawn
    (a random subset with fixed `seed`, inliers and outliers sampled alike); the counts and the cap are
    written on the picture under `title_lines`.
    """
    a, b = _to_bgr(img0), _to_bgr(img1)
    height = max(a.shape[0], b.shape[0])
    a, s0 = _resize_to_height(a, height)
    b, s1 = _resize_to_height(b, height)
    canvas = np.concatenate([a, b], axis=1)
    matches = np.asarray(matches, dtype=np.int64).reshape(-1, 2)
    m = len(matches)
    inliers = np.zeros(m, bool) if inliers is None else np.asarray(inliers, bool).reshape(m)
    shown = np.arange(m)
    if m > max_lines:
        shown = np.sort(np.random.default_rng(seed).choice(m, size=max_lines, replace=False))
    p0 = np.asarray(kpts0, np.float64)[matches[shown, 0]] * s0
    p1 = np.asarray(kpts1, np.float64)[matches[shown, 1]] * s1 + [a.shape[1], 0]
    thickness = max(1, round(height / 700))
    # outliers first so that inliers stay visible on top
    for k in np.argsort(inliers[shown], kind="stable"):
        colour = GREEN if inliers[shown[k]] else RED
        q0 = tuple(int(round(v)) for v in p0[k])
        q1 = tuple(int(round(v)) for v in p1[k])
        cv2.line(canvas, q0, q1, colour, thickness, cv2.LINE_AA)
        cv2.circle(canvas, q0, thickness + 1, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, q1, thickness + 1, colour, -1, cv2.LINE_AA)
    n_in = int(inliers.sum())
    summary = f"{m} matches: {n_in} inliers (green), {m - n_in} outliers (red)"
    if m > max_lines:
        summary += f"; {max_lines} of {m} lines drawn"
    _put_text(canvas, [*title_lines, summary])
    return canvas


def _put_text(canvas: np.ndarray, lines: Sequence[str]) -> None:
    """Write `lines` at the top-left of `canvas` in white on a darkened box, readable on any background."""
    if not lines:
        return
    scale = max(0.5, canvas.shape[0] / 1200)
    thickness = max(1, round(scale * 1.5))
    sizes = [cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)[0] for text in lines]
    step = int(max(h for _, h in sizes) * 1.8)
    box_w = min(canvas.shape[1], max(w for w, _ in sizes) + 20)
    box_h = min(canvas.shape[0], step * len(lines) + step // 2)
    canvas[:box_h, :box_w] = (canvas[:box_h, :box_w] * 0.35).astype(np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(canvas, text, (10, step * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                    thickness, cv2.LINE_AA)


def draw_matches(img0: np.ndarray, img1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                 matches: np.ndarray, inliers: np.ndarray | None, out_path: str | os.PathLike,
                 max_lines: int = 1000, title_lines: Sequence[str] = (), seed: int = 0) -> None:
    """Render the matches (see `render_matches`) and write the picture to `out_path` atomically.

    The format follows the extension of `out_path` (.png, .jpg, ...); InputError naming the file when it
    cannot be written (unsupported extension, folder not writable).
    """
    canvas = render_matches(img0, img1, kpts0, kpts1, matches, inliers, max_lines, title_lines, seed)
    try:
        with atomic_write(out_path) as tmp:
            if not cv2.imwrite(str(tmp), canvas):
                raise InputError(f"cannot write drawing {out_path}")
    except cv2.error:
        raise InputError(f"cannot write drawing {out_path}: unsupported image extension") from None
    except OSError as exc:
        raise InputError(f"cannot write drawing {out_path}: {exc.strerror or exc}") from None
