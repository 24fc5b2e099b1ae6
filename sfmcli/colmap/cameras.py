"""Which images share a COLMAP camera (`assign_cameras`), the cameras as pycolmap objects, and the geometry
verified per pair."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from sfmcli.batch import ImageEntry
from sfmcli.errors import InputError


@dataclass
class CameraSpec:
    """One COLMAP camera: K (3,3) in our pixel convention (centres at integers), size, where K came from
    ("exif" / "prior") and the names of the images that share it."""

    K: np.ndarray
    width: int
    height: int
    source: str
    images: list[str] = field(default_factory=list)


def assign_cameras(images: Sequence[ImageEntry], sizes: dict[str, tuple[int, int]], mode: str) -> list[CameraSpec]:
    """Group images into cameras by `mode`: "exif" (images whose EXIF make, model and focal length agree and
    which have one size share a camera; an image without an EXIF focal length gets its own), "single",
    "per-folder" or "per-image"; a shared camera takes the intrinsics (EXIF focal or prior,
    `sfmcli.intrinsics.resolve_intrinsics`) of its first image. InputError when images sharing a camera
    differ in size."""
    from sfmcli.intrinsics import exif_camera_key, resolve_intrinsics

    groups: dict[object, list[ImageEntry]] = {}
    for e in images:
        if mode == "exif":
            key = exif_camera_key(e.path, *sizes[e.name]) or ("image", e.name)
        else:
            key = {"single": "", "per-folder": str(e.path.parent.resolve()), "per-image": e.name}[mode]
        groups.setdefault(key, []).append(e)
    cameras = []
    for key, members in groups.items():
        first = members[0]
        w, h = sizes[first.name]
        odd = [e.name for e in members if tuple(sizes[e.name]) != (w, h)]
        if odd:
            where = "all images" if mode == "single" else f"folder {key}"
            raise InputError(f"--camera-mode {mode}: {where} must have one size, but {odd[0]} is "
                             f"{sizes[odd[0]][0]}x{sizes[odd[0]][1]} and {first.name} is {w}x{h}")
        K, source = resolve_intrinsics(first.path, (w, h))
        cameras.append(CameraSpec(K, w, h, source, [e.name for e in members]))
    return cameras


def colmap_camera(spec: CameraSpec, model: str):
    """A pycolmap.Camera of `model` initialised from `spec` (focal(s), principal point +0.5, no distortion);
    the focal length counts as a prior (kept fixed in COLMAP's initialisation) when it came from EXIF."""
    import pycolmap

    K = spec.K
    cam = pycolmap.Camera.create_from_model_name(pycolmap.INVALID_CAMERA_ID, model, float(K[0, 0]), spec.width,
                                                 spec.height)
    params = np.asarray(cam.params, np.float64).copy()
    focal_idx = list(cam.focal_length_idxs())
    params[focal_idx] = [K[0, 0], K[1, 1]] if len(focal_idx) == 2 else [(K[0, 0] + K[1, 1]) / 2]
    params[list(cam.principal_point_idxs())] = [K[0, 2] + 0.5, K[1, 2] + 0.5]
    cam.params = params
    cam.has_prior_focal_length = spec.source in ("exif", "user")
    return cam


def pair_geometry(choice: str, calibrated: bool) -> str:
    """The model to verify a pair with: `choice`, or for "auto" (COLMAP's rule) the essential matrix when
    both cameras have known focal lengths (EXIF), else the fundamental matrix."""
    if choice != "auto":
        return choice
    return "essential" if calibrated else "fundamental"


def camera_rule(camera_mode: str, geometry: str) -> tuple[str, Callable]:
    """`sfmcli colmap`'s intrinsics and per-pair geometry as a `batch.CameraRule`: (its name, rule(images, sizes)
    -> (K (3,3) per image name from `assign_cameras`, geometry(name0, name1) by `pair_geometry`)), so that
    `match-pairs --colmap` matches each pair exactly as `colmap` does."""

    def rule(images: Sequence[ImageEntry], sizes: dict[str, tuple[int, int]]):
        cameras = assign_cameras(images, sizes, camera_mode)
        K_of = {name: cam.K for cam in cameras for name in cam.images}
        calibrated = {name for cam in cameras if cam.source in ("exif", "user") for name in cam.images}
        return K_of, lambda a, b: pair_geometry(geometry, a in calibrated and b in calibrated)

    return f"colmap:{camera_mode}:{geometry}", rule
