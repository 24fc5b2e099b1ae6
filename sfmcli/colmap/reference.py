"""COLMAP's own pipeline on the same images, for comparisons (`run_reference`)."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

from sfmcli.batch import ImageEntry
from sfmcli.colmap.mapping import image_root, reconstruct
from sfmcli.colmap.run import _summary
from sfmcli.datasets.cameras import Camera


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
