"""Training pairs from a reconstruction: a COLMAP model's cameras as pseudo ground truth for SIFT matches.

This is how YFCC100M / SUN3D pairs were made (cameras from SfM, labels from epipolar geometry), applied to any
photo collection: pairs are chosen by covisibility (shared 3D points, as hloc's pairs_from_covisibility), SIFT
and plain nearest-neighbour matches are computed exactly as `synth dataset` does, and each match is labelled
with its squared symmetric epipolar distance under the model's relative pose, on keypoints undistorted with the
model's camera parameters. Registered images whose camera fails COLMAP's own plausibility test are left out.
Output is an OANet-layout HDF5 file; the pair list is deterministic in the options, and a rerun continues after
the pairs already written.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sfmcli.datasets.builders import INLIER_THRESHOLD, init_worker
from sfmcli.datasets.pairs import relative_pose
from sfmcli.errors import InputError
from sfmcli.features import SIFT_KEEP_DEFAULT, check_sift_keep

MODEL_FILES = ("cameras", "images", "points3D")
# COLMAP's own test for implausible cameras (Camera.has_bogus_params) with its mapper's defaults: focal length
# within 0.1-10x the image size, extra parameters (radial distortion) at most 1. A camera that bundle adjustment
# ran away with (f = 8.6e5 px, k = -6e5 in one collection) labels every match wrongly, some with NaN.
BOGUS_CAMERA = (0.1, 10.0, 1.0)


@dataclass(frozen=True)
class PairOptions:
    """How pairs are chosen and matched: at least `min_covisible` shared 3D points, a relative rotation in
    [`min_rotation_deg`, `max_rotation_deg`], a median triangulation angle of the shared points of at least
    `min_triangulation_deg` (pure rotations have no epipolar geometry), at most `max_pairs_per_image` pairs
    per image (a seeded random choice among the valid pairs, so that wide pairs are kept as well as easy ones),
    `max_keypoints` SIFT per image (`sift_keep`: the strongest responses or the largest scales, as
    extract_sift), on the images downscaled by `image_scale` (keypoints mapped back to full size, so the labels
    are the same cameras'), and at least `min_matches` labelled inliers per pair."""

    min_covisible: int = 50
    min_rotation_deg: float = 0.0
    max_rotation_deg: float = 90.0
    min_triangulation_deg: float = 1.0
    max_pairs_per_image: int = 20
    max_keypoints: int = 2000
    min_matches: int = 15
    seed: int = 0
    sift_keep: str = SIFT_KEEP_DEFAULT
    image_scale: float = 1.0


@dataclass(frozen=True)
class ModelPair:
    """A selected pair: image names, shared 3D points, relative rotation and median triangulation angle (deg)."""

    name0: str
    name1: str
    covisible: int
    rotation_deg: float
    triangulation_deg: float


@dataclass
class FromModelStats:
    """Outcome of `build_pairs_from_model`: selected pairs, pairs in the file, pairs written by this run,
    pairs skipped by this run (fewer than `min_matches` inliers), mean inlier ratio of the written pairs, and
    registered images left out for an implausible camera (BOGUS_CAMERA)."""

    selected: int
    total: int
    written: int
    skipped: int
    mean_inlier_ratio: float
    implausible_images: int = 0


def _has_model(folder: Path) -> bool:
    return all((folder / f"{n}.bin").is_file() or (folder / f"{n}.txt").is_file() for n in MODEL_FILES)


def load_model(path: str | os.PathLike):
    """A pycolmap.Reconstruction from a model folder (binary or text), or from a folder of numbered models
    (COLMAP's sparse/), whose largest model (most registered images) is taken."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise InputError(f"COLMAP model folder not found: {path}")
    folders = [path] if _has_model(path) else sorted(
        (d for d in path.iterdir() if d.is_dir() and d.name.isdigit() and _has_model(d)), key=lambda d: int(d.name))
    if not folders:
        raise InputError(f"no COLMAP model in {path} (expected cameras, images and points3D as .bin or .txt, "
                         f"or numbered sub-folders holding them)")
    models = []
    for folder in folders:
        try:
            models.append(pycolmap.Reconstruction(folder))
        except Exception as exc:  # pycolmap raises plain RuntimeError / ValueError for unreadable files
            raise InputError(f"cannot read the COLMAP model in {folder}: {exc}") from None
    return max(models, key=lambda r: r.num_reg_images())


def _pose(image) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (3,3), t (3,)) of a pycolmap.Image (cam_from_world is a method in pycolmap >= 3.12)."""
    pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    return np.asarray(pose.rotation.matrix(), np.float64), np.asarray(pose.translation, np.float64)


def model_relative_pose(rec, image_id0: int, image_id1: int) -> np.ndarray:
    """T_0to1 (4,4) mapping camera-0 to camera-1 coordinates (X1 = R X0 + t) of two registered images."""
    return relative_pose(*_pose(rec.images[image_id0]), *_pose(rec.images[image_id1]))


def plausible_images(rec) -> set[int]:
    """Ids of the registered images whose camera passes COLMAP's bogus-parameter test (BOGUS_CAMERA)."""
    return {i for i in rec.reg_image_ids() if not rec.cameras[rec.images[i].camera_id].has_bogus_params(*BOGUS_CAMERA)}


def select_pairs(rec, options: PairOptions = PairOptions()) -> list[ModelPair]:
    """Covisible pairs of registered images with plausible cameras under `options`, sorted by name."""
    from sfmcli.geometry import rotation_angle

    registered = plausible_images(rec)
    shared: dict[tuple[int, int], list[np.ndarray]] = {}
    for point in rec.points3D.values():
        ids = sorted({el.image_id for el in point.track.elements} & registered)
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                shared.setdefault((ids[a], ids[b]), []).append(point.xyz)
    centres = {i: rec.images[i].projection_center() for i in registered}
    valid = []
    for (i, j), xyz in shared.items():
        if len(xyz) < options.min_covisible:
            continue
        rot = rotation_angle(model_relative_pose(rec, i, j)[:3, :3])
        if not options.min_rotation_deg <= rot <= options.max_rotation_deg:
            continue
        X = np.asarray(xyz)
        r0, r1 = X - centres[i], X - centres[j]
        cos = np.sum(r0 * r1, axis=1) / np.maximum(np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1), 1e-12)
        tri = float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))))
        if tri < options.min_triangulation_deg:
            continue
        n0, n1 = sorted((rec.images[i].name, rec.images[j].name))
        valid.append(ModelPair(n0, n1, len(xyz), rot, tri))
    valid.sort(key=lambda p: (p.name0, p.name1))
    order = np.random.default_rng(options.seed).permutation(len(valid))
    per_image: dict[str, int] = {}
    chosen = []
    for k in order:
        p = valid[k]
        if per_image.get(p.name0, 0) < options.max_pairs_per_image and \
                per_image.get(p.name1, 0) < options.max_pairs_per_image:
            per_image[p.name0] = per_image.get(p.name0, 0) + 1
            per_image[p.name1] = per_image.get(p.name1, 0) + 1
            chosen.append(p)
    return sorted(chosen, key=lambda p: (p.name0, p.name1))


def _check_images(rec, images_dir: Path, names: set[str]) -> None:
    """InputError unless every named image exists in `images_dir` at its camera's size."""
    from sfmcli.features import load_image

    by_name = {im.name: im for im in rec.images.values()}
    missing = sorted(n for n in names if not (images_dir / n).is_file())
    if missing:
        raise InputError(f"image {missing[0]} of the model is not in {images_dir} ({len(missing)} missing; pass "
                         f"the folder the model was made from with --images)")
    for name in sorted(names):
        path = images_dir / name
        camera = rec.cameras[by_name[name].camera_id]
        size = load_image(path, exif_orientation=False).original_size
        if size != (camera.width, camera.height):
            raise InputError(f"{path} is {size[0]}x{size[1]} but the model's camera for it is "
                             f"{camera.width}x{camera.height}: the images do not match the model")


def _features(args: tuple[str, int, str, float]):
    """SIFT of one image (worker job): (path, max_keypoints, keep, scale) -> Features, extracted from the image
    resized by `scale`, with keypoints in the full-size image's pixels."""
    import cv2

    from sfmcli.features import extract_sift, load_image

    path, max_keypoints, keep, scale = args
    image = load_image(path, exif_orientation=False).image
    if scale == 1.0:
        return extract_sift(image, max_keypoints, keep=keep)
    h, w = image.shape[:2]
    small = cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    feats = extract_sift(small, max_keypoints, keep=keep)
    sx, sy = w / small.shape[1], h / small.shape[0]  # pixel centres at integers: x = (x_small + 0.5) * s - 0.5
    feats.keypoints = ((feats.keypoints + 0.5) * np.array([sx, sy], np.float32) - 0.5).astype(np.float32)
    feats.image_size = (w, h)
    return feats


def label_pair(rec, pair: ModelPair, feat0, feat1) -> dict:
    """The OANet record of one pair from its two images' features: plain NN matches (ratio and mutual as
    side information, with the keypoints' orientation difference and log size ratio; images in their stored pixel
    layout, as COLMAP reads them, whatever their EXIF
    orientation), keypoints undistorted into normalised coordinates with the model's cameras, labels =
    squared symmetric epipolar distance under the model's relative pose; K0/K1 in this project's pixel
    convention (pixel centres at integers; COLMAP's are at +0.5)."""
    from sfmcli.geometry import essential_from_pose, symmetric_epipolar_distance
    from sfmcli.matching import match_nn
    from sfmcli.side_info import keypoint_changes

    im0, im1 = rec.find_image_with_name(pair.name0), rec.find_image_with_name(pair.name1)
    cam0, cam1 = rec.cameras[im0.camera_id], rec.cameras[im1.camera_id]
    matches = match_nn(feat0.descriptors, feat1.descriptors, ratio=1.0)
    x0 = np.asarray(cam0.cam_from_img(feat0.keypoints[matches.idx0].astype(np.float64) + 0.5), np.float64)
    x1 = np.asarray(cam1.cam_from_img(feat1.keypoints[matches.idx1].astype(np.float64) + 0.5), np.float64)
    # matches whose keypoints the camera cannot undistort (non-finite) are left out
    ok = np.isfinite(x0).all(1) & np.isfinite(x1).all(1)
    x0, x1, ratio, mutual = x0[ok], x1[ok], matches.ratio[ok], matches.mutual[ok]
    i0, i1 = matches.idx0[ok], matches.idx1[ok]
    angles, log_scales = keypoint_changes(feat0.angles, feat0.sizes, feat1.angles, feat1.sizes, i0, i1)
    T = model_relative_pose(rec, im0.image_id, im1.image_id)
    R, t = T[:3, :3], T[:3, 3] / max(np.linalg.norm(T[:3, 3]), 1e-12)
    ys = symmetric_epipolar_distance(x0, x1, essential_from_pose(R, t))
    shift = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    return {"xs": np.concatenate([x0, x1], axis=1).astype(np.float32), "ys": ys.astype(np.float32), "R": R,
            "t": t, "ratios": ratio, "mutuals": mutual.astype(np.float32),
            "K0": shift @ cam0.calibration_matrix(), "K1": shift @ cam1.calibration_matrix(),
            "angles": angles, "log_scales": log_scales}


def build_pairs_from_model(model: str | os.PathLike, images: str | os.PathLike, output: str | os.PathLike,
                           options: PairOptions = PairOptions(), workers: int = 2,
                           progress: Callable[[int, int, int], None] | None = None) -> FromModelStats:
    """Write the labelled pairs of `model` (a COLMAP model folder) into the OANet-layout file `output`,
    with images read from `images`. A file made with other options (or from another model) is refused; one
    made with the same ones is continued. `progress(done, selected, skipped)` is called after every pair.
    Features are computed by `workers` processes, a chunk of pairs at a time, once per image."""
    import multiprocessing

    from sfmcli.datasets.oanet_h5 import OANetH5Writer

    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if options.max_pairs_per_image < 1 or options.min_covisible < 1 or options.min_matches < 1:
        raise InputError("--max-pairs-per-image, --min-covisible and --min-matches must be at least 1")
    if not 0.0 < options.image_scale <= 1.0:
        raise InputError(f"--image-scale must be in (0, 1], got {options.image_scale}")
    check_sift_keep(options.sift_keep)
    images = Path(images)
    if not images.is_dir():
        raise InputError(f"image folder not found: {images}")
    rec = load_model(model)
    pairs = select_pairs(rec, options)
    implausible = rec.num_reg_images() - len(plausible_images(rec))
    if not pairs:
        left_out = f", {implausible} of them with implausible cameras" if implausible else ""
        raise InputError(f"no image pair of the model in {model} passes the selection ({rec.num_reg_images()} "
                         f"registered images{left_out}; --min-covisible {options.min_covisible}, rotation "
                         f"{options.min_rotation_deg:g}-{options.max_rotation_deg:g} deg)")
    _check_images(rec, images, {n for p in pairs for n in (p.name0, p.name1)})
    settings = asdict(options)
    if settings["sift_keep"] == "response":  # files written before the option existed stay resumable
        del settings["sift_keep"]
    if settings["image_scale"] == 1.0:  # likewise
        del settings["image_scale"]
    fingerprint = json.dumps({"options": settings, "pairs": [[p.name0, p.name1] for p in pairs]})
    stats = FromModelStats(len(pairs), 0, 0, 0, 0.0, implausible)
    ratio_sum = 0.0
    chunk = 8 * workers
    # spawned workers: a fork of a process with threads (the pruner's loader, BLAS, OpenCV pools) can deadlock
    pool = multiprocessing.get_context("spawn").Pool(workers, initializer=init_worker) if workers > 1 else None
    try:
        with OANetH5Writer(output) as writer:
            attrs = writer.attrs
            if (len(writer) or "sfmcli_next_pair" in attrs) and attrs.get("sfmcli_from_model") != fingerprint:
                raise InputError(f"{output} already holds pairs made from another model or with other options; "
                                 f"write a new file")
            attrs["sfmcli_from_model"] = fingerprint
            start = int(attrs.get("sfmcli_next_pair", 0))
            if progress is not None:
                progress(start, len(pairs), 0)
            last_use = {n: k for k, p in enumerate(pairs) for n in (p.name0, p.name1)}
            feats: dict = {}  # each image's features, extracted once and dropped after its last pair
            for first in range(start, len(pairs), chunk):
                todo = pairs[first:first + chunk]
                names = sorted({n for p in todo for n in (p.name0, p.name1)} - feats.keys())
                jobs = [(str(images / n), options.max_keypoints, options.sift_keep, options.image_scale)
                        for n in names]
                feats.update(zip(names, pool.map(_features, jobs) if pool else map(_features, jobs), strict=True))
                for k, pair in enumerate(todo, first):
                    record = label_pair(rec, pair, feats[pair.name0], feats[pair.name1])
                    # the pair counter is stored before the pair, whose append flushes both (as synth dataset)
                    attrs["sfmcli_next_pair"] = k + 1
                    if int(np.sum(record["ys"] < INLIER_THRESHOLD)) < options.min_matches:
                        stats.skipped += 1
                        writer.flush()
                    else:
                        writer.append(**record)
                        stats.written += 1
                        ratio_sum += float(np.mean(record["ys"] < INLIER_THRESHOLD))
                    if progress is not None:
                        progress(k + 1, len(pairs), stats.skipped)
                for n in [n for n in feats if last_use[n] < first + chunk]:
                    del feats[n]
            stats.total = len(writer)
    finally:
        if pool is not None:
            pool.terminate()
    stats.mean_inlier_ratio = ratio_sum / stats.written if stats.written else 0.0
    return stats
