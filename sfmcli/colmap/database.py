"""The COLMAP database: our verified two-view geometries (`two_view_geometry`), writing it (`write_database`)
and reading it back (`database_contents`).

Conventions: COLMAP puts pixel centres at +0.5 (the top-left corner is (0, 0)) while OpenCV keypoints and
our intrinsics put them at integers, so keypoints and principal points get +0.5 on the way in. Each camera
gets a rig with it as reference sensor and each image a frame of its camera's rig (as COLMAP's importer).
Descriptors are stored as COLMAP's uint8 SIFT: round(512 x unit-norm value), clipped to 255.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from sfmcli import batch
from sfmcli.batch import ImageEntry, PairResult
from sfmcli.colmap.cameras import CameraSpec, colmap_camera
from sfmcli.colmap.options import MIN_NUM_INLIERS
from sfmcli.errors import InputError
from sfmcli.features import colmap_descriptors, colmap_keypoints
from sfmcli.pipeline import NO_BASELINE


def _pixel_shift() -> np.ndarray:
    """S (3,3) mapping COLMAP pixels to ours: x_ours = S x_colmap (a -0.5 shift)."""
    return np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])


def two_view_geometry(res: PairResult, K0: np.ndarray, K1: np.ndarray):
    """pycolmap.TwoViewGeometry of a verified pair (None when it failed or has < MIN_NUM_INLIERS inliers):
    CALIBRATED with E, F (from E and the intrinsics K0, K1 (3,3) used for matching) and cam2_from_cam1 for
    the essential matrix, UNCALIBRATED with F for the fundamental matrix or an essential matrix without a baseline
    (its inliers still join tracks, as COLMAP keeps its panoramic pairs), PLANAR with H for a homography;
    F and H in COLMAP's pixel convention."""
    import pycolmap

    if (res.status != "ok" and not res.status.startswith(NO_BASELINE)) or res.num_inliers < MIN_NUM_INLIERS:
        return None
    S = _pixel_shift()
    C = pycolmap.TwoViewGeometryConfiguration
    tvg = pycolmap.TwoViewGeometry()
    if res.geometry == "essential" and res.E is not None and res.R is not None and res.t is not None:
        tvg.config = C.CALIBRATED
        tvg.E = np.asarray(res.E, np.float64)
        tvg.cam2_from_cam1 = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(res.R, np.float64)),
                                              np.asarray(res.t, np.float64).reshape(3))
    elif res.geometry == "fundamental" and res.F is not None:
        tvg.config = C.UNCALIBRATED
    elif res.geometry == "essential" and res.E is not None:
        tvg.config = C.UNCALIBRATED
        res = dataclasses.replace(res, F=np.linalg.inv(K1).T @ np.asarray(res.E, np.float64) @ np.linalg.inv(K0))
    elif res.geometry == "homography" and res.H is not None:
        tvg.config = C.PLANAR
        tvg.H = np.linalg.inv(S) @ np.asarray(res.H, np.float64) @ S
    else:
        return None
    F = res.F
    if F is None and tvg.config == C.CALIBRATED:
        F = np.linalg.inv(K1).T @ np.asarray(res.E, np.float64) @ np.linalg.inv(K0)
    if F is not None:
        tvg.F = S.T @ np.asarray(F, np.float64) @ S
    tvg.inlier_matches = np.ascontiguousarray(res.matches[res.inliers], np.uint32)
    return tvg


def write_database(path: Path, images: Sequence[ImageEntry], cameras: Sequence[CameraSpec], camera_model: str,
                   load_features: Callable[[ImageEntry], object], pairs: Sequence[batch.Pair],
                   results: dict[batch.Pair, PairResult], verify: str = "ours",
                   progress: batch.Progress | None = None) -> dict[str, int]:
    """Write a COLMAP database at `path` (a new file): cameras with rigs, images with frames, keypoints,
    uint8 descriptors, raw matches and, with verify="ours", our verified two-view geometries; with
    verify="colmap" the raw matches are the pruner's survivors and COLMAP's geometric verification runs
    instead. Images are written in the given order, pairs in `pairs` order (so equal inputs give equal
    databases). Returns counts {"images", "pairs_with_matches", "verified_pairs"}."""
    import pycolmap

    if path.exists() and path.stat().st_size > 0:
        raise InputError(f"database already exists: {path}")
    ids: dict[str, int] = {}
    counts = {"images": 0, "pairs_with_matches": 0, "verified_pairs": 0}
    with pycolmap.Database.open(path) as db:
        with pycolmap.DatabaseTransaction(db):
            camera_of, K_of = {}, {}
            for spec in cameras:
                cam = colmap_camera(spec, camera_model)
                cam.camera_id = db.write_camera(cam)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(cam.sensor_id)
                rig_id = db.write_rig(rig)
                for name in spec.images:
                    camera_of[name], K_of[name] = (cam.camera_id, rig_id), spec.K
            for done, entry in enumerate(images, start=1):
                camera_id, rig_id = camera_of[entry.name]
                image = pycolmap.Image(name=entry.name, camera_id=camera_id)
                image.image_id = db.write_image(image)
                frame = pycolmap.Frame()
                frame.rig_id = rig_id
                frame.add_data_id(image.data_id)
                db.write_frame(frame)
                feat = load_features(entry)
                db.write_keypoints(image.image_id, colmap_keypoints(feat))
                db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(
                    pycolmap.FeatureExtractorType.SIFT, colmap_descriptors(feat.descriptors)))
                ids[entry.name] = image.image_id
                if progress:
                    progress("database", done, len(images))
            counts["images"] = len(ids)
            for a, b in pairs:
                res = results.get((a, b))
                if res is None or a not in ids or b not in ids:
                    continue
                raw = res.matches[res.kept] if verify == "colmap" else res.matches
                if len(raw):
                    db.write_matches(ids[a], ids[b], np.ascontiguousarray(raw, np.uint32))
                    counts["pairs_with_matches"] += 1
                tvg = two_view_geometry(res, K_of[a], K_of[b]) if verify == "ours" else None
                if tvg is not None:
                    db.write_two_view_geometry(ids[a], ids[b], tvg)
                    counts["verified_pairs"] += 1
    if verify == "colmap":
        pycolmap.geometric_verification(path)
        with pycolmap.Database.open(path) as db:
            counts["verified_pairs"] = db.num_verified_image_pairs()
    return counts


def database_contents(path: str | os.PathLike) -> dict:
    """Everything a database holds, as plain Python / numpy, for comparing two databases: cameras
    (model, params), images (name, camera), keypoints, descriptors, matches and two-view geometries
    (config, inlier matches, E, F, H)."""
    import pycolmap

    with pycolmap.Database.open(path) as db:
        cams = {c.camera_id: (c.model_name, np.round(np.asarray(c.params), 9).tolist())
                for c in db.read_all_cameras()}
        images = {im.image_id: (im.name, im.camera_id) for im in db.read_all_images()}
        keypoints = {i: db.read_keypoints(i) for i in images}
        descriptors = {i: np.asarray(db.read_descriptors(i).data) for i in images}
        pair_ids, matches = db.read_all_matches()
        tvg_ids, tvgs = db.read_two_view_geometries()
        geometries = {pid: (int(g.config), np.asarray(g.inlier_matches),
                            *(None if m is None else np.asarray(m) for m in (g.E, g.F, g.H)))
                      for pid, g in zip(tvg_ids, tvgs, strict=True)}
    return {"cameras": cams, "images": images, "keypoints": keypoints, "descriptors": descriptors,
            "matches": dict(zip(pair_ids, matches, strict=True)), "two_view_geometries": geometries}
