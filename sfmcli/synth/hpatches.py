"""Small synthetic HPatches-layout homography sets from texture photos.

Each sequence is a planar texture seen in six images `1.ppm`..`6.ppm` with ground-truth homographies
`H_1_2`..`H_1_6` (3x3 text, mapping pixels of image 1 to image k, as in hpatches-sequences-release).
`i_<name>` sequences change illumination only (near-identity H, strong photometric changes); `v_<name>`
sequences change viewpoint (random homographies of growing strength, mild photometric changes).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from sfmcli.errors import InputError
from sfmcli.io import atomic_write
from sfmcli.synth.render import Texture, load_textures, photometric


def _canvas(tex: Texture, size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """The texture scaled so its shorter side covers 1.3x the image's longer side (float32 BGR)."""
    w, h = size
    img = tex.image
    scale = 1.3 * max(w, h) / min(img.shape[:2])
    canvas = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC if scale > 1 else
                        cv2.INTER_AREA)
    if rng.random() < 0.5:
        canvas = cv2.flip(canvas, 1)
    return canvas.astype(np.float32)


def _view_quad(center: np.ndarray, size: tuple[int, int], strength: float, rng: np.random.Generator) -> np.ndarray:
    """Canvas quad (4,2) seen by a view: the image rectangle around `center`, rotated, scaled, shifted and with
    its corners jittered, all in proportion to `strength` in [0, 1]."""
    w, h = size
    rect = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    a = math.radians(rng.uniform(-35, 35) * strength)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    scale = math.exp(rng.uniform(-0.5, 0.5) * strength)
    quad = rect @ rot.T * scale + rng.uniform(-0.25, 0.25, (4, 2)) * strength * np.array([w, h])
    return quad + center + rng.uniform(-0.1, 0.1, 2) * strength * np.array([w, h])


def _illumination(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A strong lighting change on a float BGR image: a smooth gain field and a colour cast."""
    h, w = image.shape[:2]
    gx, gy = np.meshgrid(np.linspace(-1, 1, w, dtype=np.float32), np.linspace(-1, 1, h, dtype=np.float32))
    field = math.exp(rng.uniform(-0.9, 0.5)) * (1 + rng.uniform(-0.4, 0.4) * gx + rng.uniform(-0.4, 0.4) * gy)
    cast = rng.uniform(0.75, 1.25, 3).astype(np.float32)
    return image * field[..., None] * cast


def make_sequence(tex: Texture, kind: str, size: tuple[int, int], rng: np.random.Generator
                  ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Six uint8 BGR images (H,W,3) of one sequence ("i" or "v") and the five homographies H_1_k (3,3)."""
    if kind not in ("i", "v"):
        raise ValueError(f"sequence kind must be 'i' or 'v', got {kind!r}")
    w, h = size
    canvas = _canvas(tex, size, rng)
    center = np.array([canvas.shape[1] / 2, canvas.shape[0] / 2])
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    ref = _view_quad(center, size, 0.2, rng)
    A1 = cv2.getPerspectiveTransform(ref.astype(np.float32), corners.astype(np.float32))
    images, Hs = [], []
    for k in range(1, 7):
        if k == 1:
            A = A1
        elif kind == "v":
            A = cv2.getPerspectiveTransform(_view_quad(center, size, (k - 1) / 5, rng).astype(np.float32),
                                            corners.astype(np.float32))
        else:  # near-identity, as in HPatches' illumination sequences
            jitter = ref + rng.uniform(-0.003, 0.003, (4, 2)) * np.array([w, h])
            A = cv2.getPerspectiveTransform(jitter.astype(np.float32), corners.astype(np.float32))
        view = cv2.warpPerspective(canvas, A, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        if kind == "i" and k > 1:
            view = _illumination(view, rng)
        images.append(photometric(view, rng, 0.6))
        if k > 1:
            H = A @ np.linalg.inv(A1)
            Hs.append(H / H[2, 2])
    return images, Hs


def write_hpatches(out_dir: str | os.PathLike, num_sequences: int = 4, seed: int = 0,
                   size: tuple[int, int] = (640, 480), textures: str | os.PathLike | None = None) -> list[Path]:
    """Write `num_sequences` illumination (i_*) and as many viewpoint (v_*) sequences under `out_dir`, each
    from a texture photo; returns the sequence folders."""
    if num_sequences < 1:
        raise InputError(f"--sequences must be at least 1, got {num_sequences}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path exists and is not a folder: {out}")
    texs = load_textures(textures)
    rng = np.random.default_rng(seed)
    folders = []
    for kind in ("i", "v"):
        for index in range(num_sequences):
            tex = texs[int(rng.integers(len(texs)))]
            folder = out / f"{kind}_{Path(tex.name).stem}_{index:02d}"
            folder.mkdir(parents=True, exist_ok=True)
            images, Hs = make_sequence(tex, kind, size, rng)
            for k, img in enumerate(images, start=1):
                with atomic_write(folder / f"{k}.ppm") as tmp:
                    if not cv2.imwrite(str(tmp), img):
                        raise InputError(f"cannot write {folder / f'{k}.ppm'}")
            for k, H in enumerate(Hs, start=2):
                with atomic_write(folder / f"H_1_{k}") as tmp:
                    tmp.write_text("\n".join(" ".join(f"{v:.10g}" for v in row) for row in H) + "\n")
            folders.append(folder)
    return folders
