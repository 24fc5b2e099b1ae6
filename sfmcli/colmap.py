"""COLMAP export and reconstruction: our SIFT + SFMambaNet two-view geometry in a pycolmap database, then
pycolmap's mappers; COLMAP's own pipeline on the same images for comparison; alignment to GT cameras.

Conventions: COLMAP puts pixel centres at +0.5 (the top-left corner is (0, 0)) while OpenCV keypoints and
our intrinsics put them at integers, so keypoints and principal points get +0.5 on the way in. Each camera
gets a rig with it as reference sensor and each image a frame of its camera's rig (as COLMAP's importer).
Descriptors are stored as COLMAP's uint8 SIFT: round(512 x unit-norm value), clipped to 255.

`run_colmap(inputs, output, config, options)` is the whole command; the steps are public for reuse.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sfmcli import batch, retrieval
from sfmcli.batch import ImageEntry, PairResult, Skipped
from sfmcli.datasets.cameras import Camera, read_cameras
from sfmcli.errors import InputError
from sfmcli.features import colmap_descriptors, colmap_keypoints
from sfmcli.io import atomic_write
from sfmcli.pipeline import NO_BASELINE, MatchConfig

CAMERA_MODES = ("exif", "single", "per-folder", "per-image")
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
MAPPERS = ("incremental", "global")
MAP_ATTEMPTS = 3  # incremental mapping runs at most (see reconstruct)
VERIFIERS = ("ours", "colmap")
GEOMETRY_CHOICES = ("auto", "essential", "fundamental")
MIN_NUM_INLIERS = 15  # COLMAP's TwoViewGeometryOptions.min_num_inliers: fewer = no verified geometry
MIN_PARTNERS = 3  # verified partners in a model that make an image left out of it worth another mapping run
MIN_MODEL_SIZE = 3  # models of fewer images are dropped (COLMAP: 10, which loses the small scenes of a mixed folder)
WORKSPACE = ".sfmcli"  # inside the output folder: feature cache, pair journal, temporary models

Log = Callable[[str], None]


@dataclass
class CameraSpec:
    """One COLMAP camera: K (3,3) in our pixel convention (centres at integers), size, where K came from
    ("exif" / "prior") and the names of the images that share it."""

    K: np.ndarray
    width: int
    height: int
    source: str
    images: list[str] = field(default_factory=list)


@dataclass
class ColmapOptions:
    """Settings of `run_colmap` beyond the two-view MatchConfig (see `sfmcli colmap --help`)."""

    pairs: str = "exhaustive"
    camera_mode: str = "exif"
    camera_model: str = "SIMPLE_RADIAL"
    mapper: str = "incremental"
    verify: str = "ours"
    geometry: str = "auto"
    reconstruct: bool = True
    export_txt: bool = False
    export_ply: bool = False
    overwrite: bool = False
    resume: bool = False
    recursive: bool = False
    workers: int | None = 1  # None: batch.auto_workers
    cache_dir: str | None = None
    gt_cameras: str | None = None
    map_attempts: int = MAP_ATTEMPTS
    map_seed: int = 0
    map_threads: int = 1  # incremental mapper threads (0: all cores); one makes mapping repeatable
    max_pairs: int | None = None  # test hook: stop (as if killed) after this many newly matched pairs
    verbose: bool = False  # COLMAP's own log lines on stderr (else only its fatal errors)

    def validate(self) -> None:
        """InputError naming the option for an unknown choice."""
        for option, value, choices in (("--camera-mode", self.camera_mode, CAMERA_MODES),
                                       ("--camera-model", self.camera_model, CAMERA_MODELS),
                                       ("--mapper", self.mapper, MAPPERS), ("--verify", self.verify, VERIFIERS),
                                       ("--geometry", self.geometry, GEOMETRY_CHOICES)):
            if value not in choices:
                raise InputError(f"{option} must be one of {', '.join(choices)}, got {value!r}")
        if self.map_threads < 0:
            raise InputError(f"--map-threads must be 0 (all cores) or more, got {self.map_threads}")
        if self.map_attempts < 1:
            raise InputError(f"--map-attempts must be at least 1, got {self.map_attempts}")
        if self.overwrite and self.resume:
            raise InputError("--overwrite and --resume exclude each other")
        retrieval.check_spec(self.pairs)  # InputError for a --pairs part that is no pairing and no file


def colmap_log(verbose: bool) -> None:
    """Show COLMAP's (glog's) log lines from INFO up when `verbose`, else only fatal ones, in this process and in the
    worker processes it starts (through GLOG_minloglevel, which they read in `worker_log`)."""
    os.environ["GLOG_minloglevel"] = "0" if verbose else "3"
    worker_log()


def worker_log() -> None:
    """COLMAP's log level from GLOG_minloglevel (set by `colmap_log`; fatal only when unset)."""
    import pycolmap

    pycolmap.logging.minloglevel = int(os.environ.get("GLOG_minloglevel", "3"))


# --- cameras -------------------------------------------------------------------------------------------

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


# --- database ------------------------------------------------------------------------------------------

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


# --- reconstruction ------------------------------------------------------------------------------------

def image_root(images: Sequence[ImageEntry], workspace: Path) -> Path:
    """A folder where every image is found under its name: the common input folder, or else a folder of
    symbolic links in `workspace` (COLMAP reads images from one folder, e.g. for point colours)."""
    roots = {e.path.parents[len(Path(e.name).parts) - 1] for e in images}
    if len(roots) == 1:
        return roots.pop()
    links = workspace / "images"
    shutil.rmtree(links, ignore_errors=True)
    for e in images:
        target = links / e.name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.symlink_to(e.path.resolve())
    return links


def verified_pairs(database: Path) -> list[tuple[int, int]]:
    """The image-id pairs of `database` with a verified geometry (one with inliers)."""
    import pycolmap

    C = pycolmap.TwoViewGeometryConfiguration
    with pycolmap.Database.open(database) as db:
        pair_ids, geometries = db.read_two_view_geometries()
    return [pycolmap.pair_id_to_image_pair(p) for p, g in zip(pair_ids, geometries, strict=True)
            if len(g.inlier_matches) and g.config not in (C.UNDEFINED, C.DEGENERATE)]


def verified_components(database: Path) -> list[set[int]]:
    """Image ids of `database` grouped by the verified pairs that join them, one set per connected group (a
    scene of a mixed folder); an image in no verified pair is in none."""
    return batch.connected_groups(verified_pairs(database))


def connected_images(database: Path) -> int:
    """Images of `database` in at least one verified pair (a geometry with inliers): what mapping can reach."""
    return sum(len(c) for c in verified_components(database))


def reconstruct(database: Path, images_dir: Path, out_dir: Path, mapper: str = "incremental",
                progress: batch.Progress | None = None, num_images: int = 0, attempts: int = MAP_ATTEMPTS,
                seed: int | None = 0, min_model_size: int | None = None, threads: int = 1,
                per_scene: bool = True, workers: int = 1) -> tuple[dict, list[dict]]:
    """Run pycolmap's incremental (or global, GLOMAP) mapper on `database`; models go to `out_dir`/0, 1, ...
    (binary, largest first). Returns ({index: pycolmap.Reconstruction}, one record per mapping run).

    With `per_scene`, each scene (a group of images joined by verified pairs) of a mixed folder is mapped on
    its own, so that one scene's failed initial pairs do not use up the mapper's tries for the others; scenes
    smaller than `min_model_size` are left out unless there is no other. Incremental mapping runs with random
    seed `seed` (None: COLMAP's default, unseeded). While the largest model of a scene leaves out an image
    with MIN_PARTNERS verified partners in it (`_can_grow`: two scenes joined by a stray pair do not rerun), it
    runs again, up to `attempts` runs in all, each with the next seed, half the previous run's
    init_min_tri_angle and abs_pose_min_num_inliers lowered from COLMAP's 30 to MIN_NUM_INLIERS; the run whose
    scenes' largest models register the most images (then hold the most points) is kept. Models of fewer than
    `min_model_size` images are dropped when there are others (None: COLMAP's 10). The incremental mapper runs
    `threads` threads (0: all cores); with one, a seeded run is repeatable to the last bit (with more, Ceres'
    bundle adjustment sums in thread order). With `workers` > 1 the scenes are mapped by that many processes
    (spawn start, so scripts need the `__main__` guard), largest first; the models are the same as with one."""
    import pycolmap

    out_dir.mkdir(parents=True, exist_ok=True)
    if mapper == "global":
        models = pycolmap.global_mapping(database, images_dir, out_dir, pycolmap.GlobalPipelineOptions())
        return models, [{"mapper": "global", "registered_images": _largest(models)[0]}]
    for pattern in (f"{out_dir.name}.run*", f"{out_dir.name}.scene*"):  # from a run killed while mapping
        for leftover in out_dir.parent.glob(pattern):
            shutil.rmtree(leftover)
    pairs = verified_pairs(database)
    components = sorted(batch.connected_groups(pairs), key=lambda c: (-len(c), min(c)))
    partners: dict[int, set[int]] = {}
    for a, b in pairs:
        partners.setdefault(a, set()).add(b)
        partners.setdefault(b, set()).add(a)
    smallest = min_model_size or pycolmap.IncrementalPipelineOptions().min_model_size
    scenes = [c for c in components if len(c) >= smallest] or components[:1]
    if not per_scene or len(scenes) <= 1:
        return _map_scene(database, images_dir, out_dir, components, partners, None, progress, num_images,
                          attempts, seed, min_model_size, threads, "map")
    with pycolmap.Database.open(database) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
    tasks = [dict(database=database, images_dir=images_dir, out_dir=out_dir.with_name(f"{out_dir.name}.scene{g}"),
                  components=[scene], partners={i: partners[i] for i in scene},
                  image_names=sorted(names[i] for i in scene), progress=None,
                  num_images=len(scene), attempts=attempts, seed=seed, min_model_size=min_model_size,
                  threads=threads, label=f"map scene {g + 1}/{len(scenes)}") for g, scene in enumerate(scenes)]
    if min(workers, len(scenes)) > 1:
        found = _map_scenes_in_processes(tasks, min(workers, len(scenes)), progress)
    else:
        found = [_map_scene(**{**task, "progress": progress})[1] for task in tasks]
    models: list = []
    runs: list[dict] = []
    for g, (task, scene_runs) in enumerate(zip(tasks, found, strict=True)):
        runs += [{"scene": g, "scene_images": len(scenes[g]), **r} for r in scene_runs]
        models += _load_models(task["out_dir"]).values()
        shutil.rmtree(task["out_dir"])
    models.sort(key=lambda m: (-m.num_reg_images(), -m.num_points3D()))
    for k, rec in enumerate(models):
        (out_dir / str(k)).mkdir()
        rec.write(out_dir / str(k))
    return dict(enumerate(models)), runs


def _map_scene(database: Path, images_dir: Path, out_dir: Path, components: list[set[int]],
               partners: dict[int, set[int]], image_names: list[str] | None, progress: batch.Progress | None,
               num_images: int, attempts: int, seed: int | None, min_model_size: int | None, threads: int,
               label: str) -> tuple[dict, list[dict]]:
    """`reconstruct`'s incremental mapping runs on the images `image_names` (None: all) of `database`, whose
    verified groups are `components` and whose images' verified partners are `partners`; models go to
    `out_dir`/0, 1, ...; progress bars are named `label`. It runs again while `_can_grow` says the best run's
    largest model could hold more."""
    import pycolmap

    # a forward-moving sequence (a street) has few pairs with COLMAP's 16 degree initial triangulation angle;
    # which initial pair the mapper settles on is random, and a poor one leaves a small model. The database holds
    # only the pruner's survivors, so a new image sees fewer 2D-3D correspondences than in COLMAP's own database
    # and COLMAP's 30 stalls such sequences (lund: 2 of 29 images); retries accept MIN_NUM_INLIERS.
    runs: list[dict] = []
    best: tuple[tuple[int, int], Path, dict] | None = None
    out_dir.mkdir(parents=True, exist_ok=True)
    for k in range(max(1, attempts)):
        options = pycolmap.IncrementalPipelineOptions()
        if seed is not None:
            options.random_seed = seed + k
        options.mapper.init_min_tri_angle /= 2 ** k
        if k:
            options.mapper.abs_pose_min_num_inliers = MIN_NUM_INLIERS
        options.num_threads = threads or -1
        if min_model_size is not None:
            options.min_model_size = min_model_size
        if image_names is not None:
            options.image_names = image_names
        step, init_pair = _mapping_callbacks(progress, label if k == 0 else f"{label} (run {k + 1})", num_images)
        folder = out_dir if k == 0 else out_dir.with_name(f"{out_dir.name}.run{k}")
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        models = pycolmap.incremental_mapping(database, images_dir, folder, options,
                                              initial_image_pair_callback=init_pair, next_image_callback=step)
        registered, points = _coverage(models, components)
        score = (registered, len({i for m in models.values() for i in m.reg_image_ids()}), points)
        runs.append({"seed": None if seed is None else seed + k,
                     "init_min_tri_angle": options.mapper.init_min_tri_angle,
                     "abs_pose_min_num_inliers": options.mapper.abs_pose_min_num_inliers,
                     "registered_images": registered, "num_points3d": points})
        if best is None or score > best[0]:
            if best is not None and best[1] != folder:
                shutil.rmtree(best[1])
            best = (score, folder, models)
        elif folder != out_dir:
            shutil.rmtree(folder)
        if not _can_grow(best[2], components, partners):
            break
    if best[1] != out_dir:
        shutil.rmtree(out_dir, ignore_errors=True)
        os.replace(best[1], out_dir)
    return best[2], runs


def _map_scene_task(task: dict) -> list[dict]:
    """`_map_scene(**task)` in a worker process (Ctrl-C left to the main process) on a copy of the database of its
    own, so that no two processes open one database file (under load pycolmap then failed to open it); returns its
    mapping runs, its models stay in the task's folder."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    worker_log()
    out_dir = Path(task["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    own = out_dir.parent / f".{out_dir.name}.database.db"
    shutil.copyfile(task["database"], own)
    try:
        return _map_scene(**{**task, "database": own})[1]
    finally:
        own.unlink(missing_ok=True)


def _map_scenes_in_processes(tasks: list[dict], workers: int, progress: batch.Progress | None) -> list[list[dict]]:
    """Each scene's `_map_scene` `tasks` (largest first) in `workers` spawned processes (one BLAS thread each);
    per task its mapping runs. `progress` counts the images of the scenes done."""
    import multiprocessing

    from sfmcli.evaluation.parallel import one_blas_thread

    total, done = sum(task["num_images"] for task in tasks), 0
    found: list[list[dict]] = []
    with one_blas_thread():
        pool = multiprocessing.get_context("spawn").Pool(workers)
    try:
        for task, job in [(task, pool.apply_async(_map_scene_task, (task,))) for task in tasks]:
            found.append(job.get())
            done += task["num_images"]
            if progress:
                progress("map scenes", done, total)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
    return found


def _mapping_callbacks(progress: batch.Progress | None, label: str, num_images: int) -> tuple[Callable, Callable]:
    """The mapper's (next image, initial pair) callbacks, counting registered images on `progress`."""
    registered = 0

    def step() -> None:
        nonlocal registered
        registered += 1
        if progress:
            progress(label, min(registered, num_images), num_images)

    def init_pair() -> None:
        step()
        step()

    return step, init_pair


def _largest_per_group(models: dict, components: list[set[int]]) -> dict[int, object]:
    """The largest model (most registered images, then 3D points) of each group g of `components`, keyed by g
    (-1 for models of images in no group)."""
    group_of = {i: g for g, c in enumerate(components) for i in c}
    largest: dict[int, object] = {}
    for m in models.values():
        ids = m.reg_image_ids()
        g = group_of.get(next(iter(ids)), -1) if ids else -1
        if g not in largest or (m.num_reg_images(), m.num_points3D()) > (largest[g].num_reg_images(),
                                                                          largest[g].num_points3D()):
            largest[g] = m
    return largest


def _can_grow(models: dict, components: list[set[int]], partners: dict[int, set[int]]) -> bool:
    """Whether another mapping run might register more: some group of `components` has an image in no
    model with MIN_PARTNERS verified `partners`, or one left out of the group's largest model with
    MIN_PARTNERS partners in it (as many as the model has images, when it has fewer). The photos of a second
    scene joined to a scene by a stray verified pair, each mapped into a model of their own, do not count."""
    anywhere = {i for m in models.values() for i in m.reg_image_ids()}
    largest = _largest_per_group(models, components)
    for g, c in enumerate(components):
        model = set(largest[g].reg_image_ids()) if g in largest else set()
        need = min(MIN_PARTNERS, len(model))
        for i in c - model:
            mates = partners.get(i, set())
            if len(mates & model) >= need or (i not in anywhere and len(mates) >= MIN_PARTNERS):
                return True
    return False


def _coverage(models: dict, components: list[set[int]]) -> tuple[int, int]:
    """(registered images, 3D points) of the largest model of each group of `components` (the scenes of a
    mixed folder), summed; for a single scene those of the largest model."""
    if len(components) <= 1:
        return _largest(models)
    best = _largest_per_group(models, components).values()
    return sum(m.num_reg_images() for m in best), sum(m.num_points3D() for m in best)


def _largest(models: dict) -> tuple[int, int]:
    """(registered images, 3D points) of the largest model of `models` ((0, 0) when empty)."""
    return max(((m.num_reg_images(), m.num_points3D()) for m in models.values()), default=(0, 0))


def model_stats(models: dict) -> list[dict]:
    """Per model (largest first): index, registered images, 3D points, mean track length and mean
    reprojection error (px)."""
    stats = [{"index": int(k), "registered_images": rec.num_reg_images(), "num_points3d": rec.num_points3D(),
              "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
              "mean_reprojection_error": float(rec.compute_mean_reprojection_error())
              if rec.num_points3D() else 0.0}
             for k, rec in models.items()]
    return sorted(stats, key=lambda s: (-s["registered_images"], -s["num_points3d"], s["index"]))


def export_models(models: dict, sparse: Path, txt: bool, ply: bool) -> None:
    """Write text files (cameras.txt, images.txt, points3D.txt, ...) and / or points3D.ply beside each
    binary model in `sparse`/<index>/."""
    for k, rec in models.items():
        folder = sparse / str(k)
        if txt:
            rec.write_text(folder)
        if ply:
            rec.export_PLY(folder / "points3D.ply")


# --- ground-truth alignment ----------------------------------------------------------------------------

def align_to_gt(rec, gt: dict[str, Camera]) -> dict | None:
    """Align a reconstruction to GT cameras by a similarity on camera centres (Umeyama, pycolmap's
    estimate_sim3d) and report per-image errors: rotation (degrees), rotation once the rotation shared by
    all cameras in their own frame is removed (a calibration bias such as a principal point off the GT one
    shows up there as "common_rotation_offset_deg"), the relative rotation of every pair of cameras (free of
    the alignment), and camera centre (GT units). Images are matched by
    name, or by base name. None when fewer than 3 images are in common."""
    import pycolmap

    from sfmcli.geometry import angle_error_R

    by_base = {Path(n).name: c for n, c in gt.items()}
    est, ref, names = [], [], []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = gt.get(image.name) or by_base.get(Path(image.name).name)
        if cam is not None:
            est.append(image)
            ref.append(cam)
            names.append(image.name)
    if len(est) < 3:
        return None
    src = np.array([im.projection_center() for im in est], np.float64)
    tgt = np.array([c.center for c in ref], np.float64)
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        return None
    R_sim = np.asarray(sim.rotation.matrix())
    aligned = (sim.scale * (R_sim @ src.T)).T + np.asarray(sim.translation).reshape(1, 3)
    centre_err = np.linalg.norm(aligned - tgt, axis=1)
    R_est = [np.asarray(im.cam_from_world().rotation.matrix()) @ R_sim.T for im in est]
    rot_err = np.array([angle_error_R(c.R, R) for c, R in zip(ref, R_est, strict=True)])
    # the rotation all cameras share in their own frame (R_est = R_off R_gt), e.g. from a principal point
    # that differs from GT; its chordal mean is removed for the second rotation error
    U, _, Vt = np.linalg.svd(sum(R @ c.R.T for c, R in zip(ref, R_est, strict=True)))
    R_off = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    rot_err_unbiased = np.array([angle_error_R(c.R, R_off.T @ R) for c, R in zip(ref, R_est, strict=True)])
    scene_size = float(np.median(np.linalg.norm(tgt - tgt.mean(axis=0), axis=1)))
    # gauge-free: the relative rotation of every pair of aligned cameras against the ground truth's
    rel_err = np.array([angle_error_R(ref[j].R @ ref[i].R.T, R_est[j] @ R_est[i].T)
                        for i in range(len(est)) for j in range(i + 1, len(est))])

    def summary(x: np.ndarray) -> dict:
        return {"median": float(np.median(x)), "mean": float(np.mean(x)), "max": float(np.max(x))}

    return {"num_aligned": len(est), "rotation_error_deg": summary(rot_err),
            "rotation_error_offset_removed_deg": summary(rot_err_unbiased),
            "relative_rotation_error_deg": summary(rel_err),
            "common_rotation_offset_deg": angle_error_R(np.eye(3), R_off), "center_error": summary(centre_err),
            "scene_radius": scene_size, "per_image": {n: {"rotation_deg": float(r), "center": float(c)}
                                                      for n, r, c in zip(names, rot_err, centre_err, strict=True)}}


# --- the command ---------------------------------------------------------------------------------------

def _summary(models: dict, sparse: Path, num_images: int, gt: dict | None) -> dict:
    """The JSON summary fields of the reconstruction (largest model first in "models")."""
    stats = model_stats(models)
    best = stats[0] if stats else {"registered_images": 0, "num_points3d": 0, "mean_track_length": 0.0,
                                   "mean_reprojection_error": 0.0}
    out = {"num_images": num_images, "registered_images": best["registered_images"],
           "registered_images_total": sum(s["registered_images"] for s in stats),
           "num_points3d": best["num_points3d"], "mean_track_length": best["mean_track_length"],
           "mean_reprojection_error": best["mean_reprojection_error"],
           "models": [str(sparse / str(s["index"])) for s in stats], "models_detail": stats}
    if gt is not None and stats:
        out["gt_alignment"] = align_to_gt(models[stats[0]["index"]], gt)
    return out


def no_model_reason(summary: dict) -> str:
    """Why a run's summary (with no models) has no model, in a few words."""
    verified = summary.get("verified_pairs")
    if verified == 0:
        return (f"no image pair was verified among the {summary.get('num_pairs', 0)} matched (the photos do not "
                "overlap, or too few matches agree on a geometry)")
    pairs = f" among the {verified} verified pairs" if verified is not None else ""
    return f"COLMAP's mapper found no initial image pair it accepts{pairs} (too little parallax or overlap)"


def _load_models(sparse: Path) -> dict:
    import pycolmap

    return {int(d.name): pycolmap.Reconstruction(d) for d in sorted(sparse.iterdir())
            if d.is_dir() and d.name.isdigit()}


DATABASE_SETTINGS = "database.json"  # in the workspace: the settings the finished database was made with


def run_settings(config: MatchConfig, options: ColmapOptions, images: Sequence[ImageEntry]) -> dict:
    """What the matched pairs and the database depend on: the two-view settings, the camera mode, the verifier, the
    geometry and the images (paths, sizes and modification times, digested)."""
    files = {e.name: [str(e.path.resolve()), e.path.stat().st_size, e.path.stat().st_mtime_ns] for e in images}
    return json.loads(json.dumps({
        **batch.config_settings(config), "camera_mode": options.camera_mode, "verify": options.verify,
        "geometry": options.geometry, "pairs": options.pairs, "images": batch.settings_digest(files)}, default=str))


def check_database_settings(path: Path, settings: dict, db_path: Path) -> None:
    """InputError when the finished database's recorded settings (`path`) differ from `settings`; a database
    recorded by no run of this kind (older outputs) is taken as it is."""
    if not path.is_file():
        return
    stored = json.loads(path.read_text())
    if stored != settings:
        keys = sorted(k for k in stored.keys() | settings.keys() if stored.get(k) != settings.get(k))
        raise InputError(f"cannot --resume: {db_path} was made with other settings ({', '.join(keys)}); use "
                         "--overwrite to rebuild it")


def _build_database(images: list[ImageEntry], skipped: list[Skipped], db_path: Path, work: Path,
                    config: MatchConfig, options: ColmapOptions, progress: batch.Progress | None, note: Log,
                    timings: dict[str, float], settings: dict) -> tuple[list[ImageEntry], dict]:
    """Extraction, pairs, journaled matching and the database (moved onto `db_path` when complete, its
    `settings` (`run_settings`) recorded beside it in the workspace). Returns the readable images and the summary
    counts; appends to `skipped` and `timings`."""
    cache_dir = Path(options.cache_dir).expanduser() if options.cache_dir else work / "features"
    num_pairs = retrieval.estimate_num_pairs(options.pairs, len(images))
    with batch.WorkerPool(config, cache_dir, options.workers, num_pairs=num_pairs) as pool:
        t = time.perf_counter()
        failed = pool.extract(images, progress)
        timings["extract"] = time.perf_counter() - t
        skipped += [Skipped(name, f"cannot be read: {msg}") for name, msg in failed.items()]
        images = [e for e in images if e.name not in failed]
        if len(images) < 2:
            raise InputError(f"fewer than 2 readable images among the {len(images) + len(failed)} given")
        sizes = {}
        for e in images:
            feat = pool.features(e)
            sizes[e.name] = tuple(feat.image_size)
            if len(feat) == 0:
                skipped.append(Skipped(e.name, "no features (kept in the database; it cannot be registered)"))
        cameras = assign_cameras(images, sizes, options.camera_mode)
        K_of = {name: cam.K for cam in cameras for name in cam.images}
        calibrated = {name for cam in cameras if cam.source in ("exif", "user") for name in cam.images}
        t = time.perf_counter()
        by_name = {e.name: e for e in images}
        pairs, unknown = retrieval.make_pairs(
            options.pairs, [e.name for e in images], lambda n: pool.features(by_name[n]), work / "retrieval",
            retrieval.feature_key(config, images), progress)
        timings["pairs"] = time.perf_counter() - t
        skipped += unknown
        if not pairs:
            raise InputError(f"no image pairs to match (--pairs {options.pairs})")
        journal = batch.PairJournal(work / "journal", run_settings(config, options, images))
        if journal.exists() and not options.resume:
            note("--overwrite: discarding the matched pairs of an interrupted run")
        results = journal.start(options.resume)
        if results:
            note(f"--resume: {len(results)} of {len(pairs)} pairs already matched")
        t = time.perf_counter()
        results.update(pool.match([p for p in pairs if p not in results], {e.name: e for e in images}, K_of,
                                  journal, progress, options.max_pairs,
                                  geometry=lambda a, b: pair_geometry(options.geometry,
                                                                      a in calibrated and b in calibrated)))
        timings["match"] = time.perf_counter() - t
        t = time.perf_counter()
        (work / DATABASE_SETTINGS).unlink(missing_ok=True)
        with atomic_write(db_path, suffix=".db") as tmp:
            tmp.unlink()
            counts = write_database(tmp, images, cameras, options.camera_model, pool.features, pairs, results,
                                    options.verify, progress)
        with atomic_write(work / DATABASE_SETTINGS) as tmp:
            tmp.write_text(json.dumps(settings, sort_keys=True, default=str))
        timings["database"] = time.perf_counter() - t
    journal.clear()
    return images, {"num_images": counts["images"], "num_pairs": len(pairs),
                    "verified_pairs": counts["verified_pairs"],
                    "failed_pairs": sum(1 for r in results.values() if r.status != "ok"), "cameras": len(cameras)}


def run_colmap(inputs: Sequence[str | os.PathLike], output: str | os.PathLike, config: MatchConfig,
               options: ColmapOptions, progress: batch.Progress | None = None, log: Log | None = None) -> dict:
    """The `sfmcli colmap` command: images -> cached SIFT -> pairs -> match + prune + verify (worker pool,
    journaled) -> OUTPUT/database.db (written to a temp file, then moved in place) -> pycolmap mapping ->
    OUTPUT/sparse/<i>/ (written beside, then moved in place). Returns the summary dict (docs/formats.md);
    `log` receives one-line notes. With workers > 1, scripts need the `__main__` guard (spawned processes)."""
    import pycolmap

    options.validate()
    config.validate()
    note = log or (lambda _msg: None)
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    out = Path(output)
    if out.exists() and not out.is_dir():
        raise InputError(f"--output exists and is not a folder: {out}")
    db_path, sparse, work = out / "database.db", out / "sparse", out / WORKSPACE
    for existing in (db_path, sparse):
        if existing.exists() and not (options.overwrite or options.resume):
            raise InputError(f"{existing} already exists; use --overwrite to replace it or --resume to continue")
    if batch.PairJournal(work / "journal", {}).exists() and not (options.overwrite or options.resume):
        raise InputError(f"{out} holds the matched pairs of an interrupted run; use --resume to continue it or "
                         "--overwrite to discard them")
    gt = read_cameras(options.gt_cameras) if options.gt_cameras else None
    images, skipped = batch.collect_images(inputs, options.recursive)
    work.mkdir(parents=True, exist_ok=True)
    colmap_log(options.verbose)
    settings = run_settings(config, options, images)
    reuse_db = options.resume and db_path.exists()
    if reuse_db:
        check_database_settings(work / DATABASE_SETTINGS, settings, db_path)
        note(f"--resume: using the existing {db_path}")
        batch.PairJournal(work / "journal", {}).clear()  # left when a run was killed after the database moved in
        with pycolmap.Database.open(db_path) as db:
            summary = {"num_images": db.num_images()}
    else:
        images, summary = _build_database(images, skipped, db_path, work, config, options, progress, note,
                                          timings, settings)
        if sparse.exists():
            shutil.rmtree(sparse)  # built from the database just replaced
    summary.update(skipped=[{"name": s.name, "reason": s.reason} for s in skipped], database=str(db_path),
                   models=[])
    if options.reconstruct:
        if reuse_db and sparse.exists():
            note(f"--resume: using the existing models in {sparse}")
            models = _load_models(sparse)
        else:
            t = time.perf_counter()
            tmp_sparse = work / "sparse"
            shutil.rmtree(tmp_sparse, ignore_errors=True)
            models, runs = reconstruct(db_path, image_root(images, work), tmp_sparse, options.mapper, progress,
                                       summary["num_images"], options.map_attempts, options.map_seed,
                                       MIN_MODEL_SIZE, options.map_threads,
                                       workers=options.workers or min(os.cpu_count() or 1, 4))
            summary["mapping_runs"] = runs
            os.replace(tmp_sparse, sparse)
            timings["mapping"] = time.perf_counter() - t
        if options.export_txt or options.export_ply:
            export_models(models, sparse, options.export_txt, options.export_ply)
        summary.update(_summary(models, sparse, summary["num_images"], gt))
    timings["total"] = time.perf_counter() - t_start
    summary["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    return summary


# --- COLMAP's own pipeline -----------------------------------------------------------------------------

def run_reference(images: Sequence[ImageEntry], work_dir: str | os.PathLike, pairs: str = "exhaustive",
                  camera_mode: str = "per-image", camera_model: str = "SIMPLE_RADIAL",
                  gt: dict[str, Camera] | None = None) -> dict:
    """COLMAP's own pipeline on `images` (CPU): pycolmap SIFT extraction, exhaustive / sequential (no
    quadratic overlap, no loop detection) / imported-pairs matching with COLMAP's verification, and
    incremental mapping, in `work_dir` (replaced). Returns the same summary fields as `run_colmap`."""
    import pycolmap

    work = Path(work_dir)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db = work / "database.db"
    root = image_root(images, work)
    pycolmap.logging.minloglevel = 2
    mode = {"single": pycolmap.CameraMode.SINGLE, "per-folder": pycolmap.CameraMode.PER_FOLDER,
            "per-image": pycolmap.CameraMode.PER_IMAGE}[camera_mode]
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    timings = {}
    t0 = t = time.perf_counter()
    pycolmap.extract_features(db, root, image_names=[e.name for e in images], camera_mode=mode,
                              reader_options=reader, device=pycolmap.Device.cpu)
    timings["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    if pairs == "exhaustive":
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    elif pairs.startswith("sequential:"):
        seq = pycolmap.SequentialPairingOptions()
        seq.overlap, seq.quadratic_overlap = int(pairs.split(":")[1]), False
        pycolmap.match_sequential(db, pairing_options=seq, device=pycolmap.Device.cpu)
    else:
        imported = pycolmap.ImportedPairingOptions()
        imported.match_list_path = str(pairs)
        pycolmap.match_image_pairs(db, pairing_options=imported, device=pycolmap.Device.cpu)
    timings["match"] = time.perf_counter() - t
    t = time.perf_counter()
    models, _ = reconstruct(db, root, work / "sparse", attempts=1, seed=None, threads=0,  # COLMAP's defaults
                            per_scene=False)
    timings["mapping"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    with pycolmap.Database.open(db) as d:
        verified = d.num_verified_image_pairs()
    out = _summary(models, work / "sparse", len(images), gt)
    out.update(verified_pairs=verified, timings_s={k: round(v, 3) for k, v in timings.items()})
    return out
