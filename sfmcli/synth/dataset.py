"""Training pairs at scale: rendered scenes -> SIFT -> plain nearest-neighbour matches -> OANet-layout HDF5.

Each attempt renders a random two-view scene (indoor / outdoor layout, 480-1024 px wide, relative rotation
up to ~45 degrees, random focal lengths and texture repetition), extracts SIFT on both renders, keeps every
nearest-neighbour match (ratio 1.0, ratio and mutual flags stored as side information) and labels each match
with its squared symmetric epipolar distance under the ground-truth essential matrix. Attempts with fewer than
`min_matches` ground-truth inliers (ys < INLIER_THRESHOLD) are skipped. Attempt k of a run with seed s is
deterministic in (s, k), results are written in attempt order, and the file remembers where it stopped, so a
rerun continues after the pairs already written.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sfmcli.datasets.builders import INLIER_THRESHOLD, init_worker
from sfmcli.errors import InputError
from sfmcli.features import SIFT_KEEP_DEFAULT, check_sift_keep

ASPECTS = (4 / 3, 4 / 3, 3 / 2, 16 / 9, 1.0, 3 / 4)


@dataclass
class DatasetStats:
    """Outcome of `generate_dataset`: pairs in the file, pairs `written` by this run, `attempts` made by this
    run, `skipped` attempts (too few inliers, or `failed` with an error) and the mean inlier ratio of the
    written pairs."""

    total: int
    written: int
    attempts: int
    skipped: int
    mean_inlier_ratio: float
    failed: int = 0


def attempt_seed(seed: int, attempt: int) -> int:
    """The render seed of attempt `attempt` of a run with `seed` (well mixed, 63-bit)."""
    state = np.random.SeedSequence([seed, attempt]).generate_state(2, np.uint32)
    return int(state[0]) << 31 | int(state[1]) >> 1


def sample_settings(seed: int, width_range: tuple[int, int] = (480, 1024)) -> dict:
    """Random scene settings for one attempt: layout, image size (width in `width_range`), rotation spread,
    field of view, texture repetition (tiling density and how many surfaces repeat exactly), photometric
    strength, shared or separate intrinsics."""
    rng = np.random.default_rng([seed, 1])
    width = int(rng.integers(width_range[0], width_range[1] + 1)) // 8 * 8
    height = int(round(width / ASPECTS[int(rng.integers(len(ASPECTS)))] / 8)) * 8
    lo = rng.uniform(35, 65)
    return {
        "layout": ("indoor", "outdoor")[int(rng.integers(2))],
        "image_size": (width, height),
        "max_rotation_deg": float((1 + rng.uniform() * (math.sqrt(45) - 1)) ** 2),  # 1-45, median ~15
        "fov_deg": (lo, lo + rng.uniform(0, 20)),
        "repeat": float(math.exp(rng.uniform(math.log(0.5), math.log(3.0)))),
        "photometric_strength": float(rng.uniform(0.3, 1.5)),
        "shared_intrinsics": bool(rng.random() < 0.7),
        "periodic": float(rng.uniform(0.0, 0.6)),
    }


def make_pair(seed: int, textures: str | os.PathLike | None = None, max_keypoints: int = 2000,
              min_matches: int = 15, width_range: tuple[int, int] = (480, 1024),
              sift_keep: str = SIFT_KEEP_DEFAULT) -> dict | None:
    """Render one random pair and build its training record, or None when it has fewer than `min_matches`
    ground-truth inliers (`sift_keep`: which `max_keypoints` SIFT are kept, as extract_sift).
    Record: xs (N,4) float32 normalised [x0n, y0n, x1n, y1n], ys (N,), R (3,3),
    t (3,) unit norm, ratios (N,), mutuals (N,), K0, K1 (3,3), angles and log_scales (N,) (`side_info`)."""
    import cv2

    from sfmcli.features import extract_sift
    from sfmcli.geometry import essential_from_pose, normalize_keypoints, symmetric_epipolar_distance
    from sfmcli.matching import match_nn
    from sfmcli.side_info import keypoint_changes
    from sfmcli.synth.render import render_scene

    scene = render_scene(seed, num_views=2, textures=textures, **sample_settings(seed, width_range))
    feats = [extract_sift(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), max_keypoints, keep=sift_keep)
             for img in scene.images]
    matches = match_nn(feats[0].descriptors, feats[1].descriptors, ratio=1.0)
    if len(matches) < min_matches:
        return None
    K0, K1 = scene.cameras[0].K, scene.cameras[1].K
    x0 = normalize_keypoints(feats[0].keypoints[matches.idx0], K0)
    x1 = normalize_keypoints(feats[1].keypoints[matches.idx1], K1)
    T = scene.relative_pose(0, 1)
    R, t = T[:3, :3], T[:3, 3] / np.linalg.norm(T[:3, 3])
    ys = symmetric_epipolar_distance(x0, x1, essential_from_pose(R, t))
    if int(np.sum(ys < INLIER_THRESHOLD)) < min_matches:
        return None
    angles, log_scales = keypoint_changes(feats[0].angles, feats[0].sizes, feats[1].angles, feats[1].sizes,
                                          matches.idx0, matches.idx1)
    return {"xs": np.concatenate([x0, x1], axis=1).astype(np.float32), "ys": ys.astype(np.float32), "R": R,
            "t": t, "ratios": matches.ratio, "mutuals": matches.mutual.astype(np.float32), "K0": K0, "K1": K1,
            "angles": angles, "log_scales": log_scales}


def _job(args: tuple) -> dict | str | None:
    """make_pair(*args), or the error message if it raised (one bad attempt must not stop a long run)."""
    try:
        return make_pair(*args)
    except Exception as exc:  # counted (and reported when frequent) by _fill
        return f"{type(exc).__name__}: {exc}"


def generate_dataset(out: str | os.PathLike, num_pairs: int, seed: int = 0, workers: int = 2,
                     textures: str | os.PathLike | None = None, min_matches: int = 15, max_keypoints: int = 2000,
                     width_range: tuple[int, int] = (480, 1024), sift_keep: str = SIFT_KEEP_DEFAULT,
                     progress: Callable[[int, int, int], None] | None = None) -> DatasetStats:
    """Fill the OANet-layout file `out` up to `num_pairs` pairs, appending to an existing file made with the
    same seed. `progress(pairs_in_file, attempts, skipped)` is called after every attempt. With `workers` > 1
    a forked multiprocessing Pool renders in parallel (the caller should not run helper threads, e.g. use
    rich's Progress with auto_refresh=False); `workers` == 1 runs in this process. Image widths are drawn
    from `width_range`; `sift_keep` as extract_sift (a file is continued only with the keep it was made with)."""
    import multiprocessing

    if num_pairs < 1:
        raise InputError(f"--pairs must be at least 1, got {num_pairs}")
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if min_matches < 1:
        raise InputError(f"--min-matches must be at least 1, got {min_matches}")
    check_sift_keep(sift_keep)
    from sfmcli.synth.render import load_textures

    load_textures(textures)  # fail early on a bad textures folder (and share the loaded photos with forks)
    textures = None if textures is None else str(Path(textures).resolve())
    job = (textures, max_keypoints, min_matches, tuple(width_range), sift_keep)
    with _sigterm_as_interrupt():
        if workers == 1:
            return _fill(out, num_pairs, seed, job, progress, None, 1)
        # fork before the HDF5 file is opened so that the workers hold no handle to it
        with multiprocessing.get_context("fork").Pool(workers, initializer=init_worker) as pool:
            try:
                return _fill(out, num_pairs, seed, job, progress, pool, workers)
            finally:
                pool.terminate()


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """While active (main thread only), SIGTERM raises KeyboardInterrupt, so that a killed background run
    stops its workers and closes the HDF5 file cleanly."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _fill(out, num_pairs: int, seed: int, job: tuple, progress, pool, workers: int) -> DatasetStats:
    """The writing loop of `generate_dataset`: attempt k runs make_pair(attempt_seed(seed, k), *job); results
    are consumed (and written) in attempt order."""
    from sfmcli.datasets.oanet_h5 import OANetH5Writer

    with OANetH5Writer(out) as writer:
        attrs = writer.attrs
        if len(writer) and "sfmcli_next_attempt" not in attrs:
            raise InputError(f"{out} already holds pairs not written by `sfmcli synth dataset`; write a new file")
        if len(writer) and int(attrs["sfmcli_seed"]) != seed:
            raise InputError(f"{out} was generated with --seed {int(attrs['sfmcli_seed'])}; resume with that "
                             f"seed or write a new file")
        keep = str(attrs.get("sfmcli_sift_keep", "response"))  # files from before the option: response
        if len(writer) and keep != job[-1]:
            raise InputError(f"{out} was generated with --sift-keep {keep}; resume with it or write a new file")
        attrs["sfmcli_seed"] = seed
        attrs["sfmcli_sift_keep"] = job[-1]
        attempt = int(attrs.get("sfmcli_next_attempt", 0))
        stats = DatasetStats(len(writer), 0, 0, 0, 0.0)
        ratio_sum = 0.0
        if progress is not None:
            progress(len(writer), 0, 0)
        pending: collections.deque = collections.deque()
        submitted = attempt
        while len(writer) < num_pairs:
            if pool is None:
                result = _job((attempt_seed(seed, attempt), *job))
            else:
                while len(pending) < 3 * workers:  # keep a few attempts per worker in flight
                    pending.append(pool.apply_async(_job, ((attempt_seed(seed, submitted), *job),)))
                    submitted += 1
                result = pending.popleft().get()
            attempt += 1
            stats.attempts += 1
            # the attempt counter is stored before the pair, whose append flushes both: a crash can lose at
            # most one attempt, never duplicate a pair
            attrs["sfmcli_next_attempt"] = attempt
            if isinstance(result, str):
                stats.failed += 1
                if stats.failed > max(10, stats.attempts // 10):
                    raise RuntimeError(f"synth dataset: {stats.failed} of {stats.attempts} attempts failed; "
                                       f"last error: {result}")
            if result is None or isinstance(result, str):
                stats.skipped += 1
            else:
                writer.append(**result)
                stats.written += 1
                ratio_sum += float(np.mean(result["ys"] < INLIER_THRESHOLD))
            if progress is not None:
                progress(len(writer), stats.attempts, stats.skipped)
        stats.total = len(writer)
        stats.mean_inlier_ratio = ratio_sum / stats.written if stats.written else 0.0
        return stats
