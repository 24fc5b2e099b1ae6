"""Mapping a database into models: pycolmap's incremental mapper with retries while the largest model could
hold more images, one mapping per scene of a mixed folder (in processes of their own), GLOMAP, model statistics
and export."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

from sfmcli import batch
from sfmcli.batch import ImageEntry
from sfmcli.colmap.options import MAP_ATTEMPTS, MIN_NUM_INLIERS, MIN_PARTNERS, worker_log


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
        models += load_models(task["out_dir"]).values()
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


def load_models(sparse: Path) -> dict:
    """The models in the numbered folders of `sparse`, by number."""
    import pycolmap

    return {int(d.name): pycolmap.Reconstruction(d) for d in sorted(sparse.iterdir())
            if d.is_dir() and d.name.isdigit()}
