"""The `sfmcli colmap` command: `run_colmap` (images -> cached SIFT -> pairs -> journaled matching -> database ->
mapping) and its summary."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from sfmcli import batch, retrieval
from sfmcli.batch import ImageEntry, Skipped
from sfmcli.colmap.align import align_to_gt
from sfmcli.colmap.cameras import assign_cameras, camera_rule
from sfmcli.colmap.database import write_database
from sfmcli.colmap.mapping import export_models, image_root, load_models, model_stats, reconstruct
from sfmcli.colmap.options import MIN_MODEL_SIZE, WORKSPACE, ColmapOptions, Log, colmap_log
from sfmcli.datasets.cameras import read_cameras
from sfmcli.errors import InputError
from sfmcli.io import atomic_write
from sfmcli.pipeline import MatchConfig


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


DATABASE_SETTINGS = "database.json"  # in the workspace: the settings the finished database was made with


def run_settings(config: MatchConfig, options: ColmapOptions, images: Sequence[ImageEntry]) -> dict:
    """What the matched pairs and the database depend on: the two-view settings, the camera mode, the verifier, the
    geometry and the images (paths, sizes and modification times, digested)."""
    files = {e.name: [str(e.path.resolve()), e.path.stat().st_size, e.path.stat().st_mtime_ns] for e in images}
    return json.loads(json.dumps({
        **batch.config_settings(config), "camera_mode": options.camera_mode, "verify": options.verify,
        "geometry": options.geometry, "pairs": options.pairs, "images": batch.settings_digest(files),
        **({"matches": str(Path(options.matches).resolve())} if options.matches else {})}, default=str))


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
        K_of, geometry = camera_rule(options.camera_mode, options.geometry)[1](images, sizes)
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
                                  journal, progress, options.max_pairs, geometry=geometry))
        timings["match"] = time.perf_counter() - t
        summary = _write_database_file(db_path, work, images, cameras, pool.features, pairs, results, options,
                                       progress, timings, settings)
    journal.clear()
    return images, summary


def _write_database_file(db_path: Path, work: Path, images: list[ImageEntry], cameras: list, load_features: Callable,
                         pairs: list, results: dict, options: ColmapOptions, progress: batch.Progress | None,
                         timings: dict[str, float], settings: dict) -> dict:
    """`write_database` into a temporary file moved onto `db_path`, its `settings` recorded beside it in the
    workspace once it is complete; returns the summary counts and adds the "database" timing."""
    t = time.perf_counter()
    (work / DATABASE_SETTINGS).unlink(missing_ok=True)
    with atomic_write(db_path, suffix=".db") as tmp:
        tmp.unlink()
        counts = write_database(tmp, images, cameras, options.camera_model, load_features, pairs, results,
                                options.verify, progress)
    with atomic_write(work / DATABASE_SETTINGS) as tmp:
        tmp.write_text(json.dumps(settings, sort_keys=True, default=str))
    timings["database"] = time.perf_counter() - t
    return {"num_images": counts["images"], "num_pairs": len(pairs), "verified_pairs": counts["verified_pairs"],
            "failed_pairs": sum(1 for r in results.values() if r.status != "ok"), "cameras": len(cameras)}


def _import_database(images: list[ImageEntry], skipped: list[Skipped], db_path: Path, work: Path,
                     options: ColmapOptions, progress: batch.Progress | None, timings: dict[str, float],
                     settings: dict) -> tuple[list[ImageEntry], dict]:
    """The database from `match-pairs --colmap` output (options.matches and the features file beside it, as
    match-pairs names it): the shards' SIFT and verified pairs, with colmap's cameras. InputError for a file that
    was not matched with this run's cameras or whose images are not these. Returns what `_build_database` does."""
    import cv2

    t = time.perf_counter()
    matches_path = Path(options.matches)
    features_path = batch.features_path_for(matches_path)
    for path in (matches_path, features_path):
        if not path.is_file():
            raise InputError(f"--matches: {path} not found (match-pairs writes the matches and, beside them, the "
                             "features)")
    results_by_key, attrs = batch.read_matches_h5(matches_path)
    want = camera_rule(options.camera_mode, options.geometry)[0]
    made = json.loads(attrs.get("sfmcli_settings", "{}")).get("cameras")
    if made != want:
        raise InputError(f"--matches {matches_path} was matched with cameras {made or 'of match-pairs (EXIF or prior)'}"
                         f", not this run's {want}: match the pairs with `match-pairs --colmap` (and the same "
                         "--camera-mode and --geometry)")
    feats = batch.read_features_h5(features_path)
    by_key = {e.name.replace("/", "-"): e for e in images}
    unknown = sorted({k for pair in results_by_key for k in pair} - by_key.keys())
    if unknown:
        raise InputError(f"--matches {matches_path} holds images that are not among the inputs (first: {unknown[0]})")
    for entry in images:
        feat = feats.get(entry.name)
        if feat is not None:
            image = cv2.imread(str(entry.path), cv2.IMREAD_UNCHANGED)
            size = None if image is None else (image.shape[1], image.shape[0])
            if size != tuple(feat.image_size):
                raise InputError(f"--matches: {entry.name} is {size} here but {tuple(feat.image_size)} in "
                                 f"{features_path}: the files are of other images")
    skipped += [Skipped(e.name, f"not in {features_path.name}: not in the database")
                for e in images if e.name not in feats]
    images = [e for e in images if e.name in feats]
    sizes = {e.name: tuple(feats[e.name].image_size) for e in images}
    cameras = assign_cameras(images, sizes, options.camera_mode)
    results = {(by_key[a].name, by_key[b].name): dataclasses.replace(r, name0=by_key[a].name, name1=by_key[b].name)
               for (a, b), r in results_by_key.items()}
    pairs = list(results)
    timings["import"] = time.perf_counter() - t
    return images, _write_database_file(db_path, work, images, cameras, lambda e: feats[e.name], pairs, results,
                                        options, progress, timings, settings)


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
        images, summary = (_import_database(images, skipped, db_path, work, options, progress, timings, settings)
                           if options.matches else
                           _build_database(images, skipped, db_path, work, config, options, progress, note,
                                           timings, settings))
        if sparse.exists():
            shutil.rmtree(sparse)  # built from the database just replaced
    summary.update(skipped=[{"name": s.name, "reason": s.reason} for s in skipped], database=str(db_path),
                   models=[])
    if options.reconstruct:
        if reuse_db and sparse.exists():
            note(f"--resume: using the existing models in {sparse}")
            models = load_models(sparse)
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
