"""Is pycolmap's incremental mapping repeatable on one database? Maps DATABASE (e.g. a `colmap --no-reconstruct`
output) --repeats times per setting, seeded as `sfmcli colmap` seeds it (random_seed 0), with the default
threads and with one thread; prints per run the registered images, 3D points and mean reprojection error, and
whether the runs of a setting agree exactly (same points to the last bit).

Usage: python -m benchmarks.experiments.mapping_repeat DATABASE IMAGES_DIR [--repeats 4] [--threads -1,1]
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np


def map_once(database: Path, images: Path, out: Path, threads: int) -> dict:
    """One seeded incremental mapping run; its largest model's figures and a digest of its points."""
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 0
    options.num_threads = threads
    out.mkdir(parents=True)
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(database, images, out, options)
    seconds = time.perf_counter() - t
    rec = max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D()))
    xyz = np.array([p.xyz for _, p in sorted(rec.points3D.items())], np.float64)
    return {"registered": rec.num_reg_images(), "points": rec.num_points3D(),
            "reprojection_px": rec.compute_mean_reprojection_error(), "seconds": seconds,
            "digest": hashlib.sha1(xyz.tobytes()).hexdigest()[:12]}


def main() -> None:
    import pycolmap

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("database", type=Path)
    parser.add_argument("images", type=Path)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--threads", default="-1,1", help="Thread settings to compare (-1: all cores).")
    args = parser.parse_args()
    pycolmap.logging.minloglevel = 2
    with tempfile.TemporaryDirectory() as tmp:
        for threads in (int(t) for t in args.threads.split(",")):
            runs = [map_once(args.database, args.images, Path(tmp) / f"t{threads}-{i}", threads)
                    for i in range(args.repeats)]
            for r in runs:
                print(f"threads {threads:>2}: {r['registered']} images, {r['points']} points, "
                      f"{r['reprojection_px']:.4f} px, {r['seconds']:.1f} s, points {r['digest']}", flush=True)
            same = len({(r["registered"], r["points"], r["digest"]) for r in runs}) == 1
            print(f"threads {threads:>2}: runs {'identical' if same else 'differ'}", flush=True)


if __name__ == "__main__":
    main()
