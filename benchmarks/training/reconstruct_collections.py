"""Reconstruct photo collections with COLMAP's own pipeline (pycolmap SIFT, exhaustive matching with COLMAP's
verification, incremental mapping; CPU, default options) for pseudo-ground-truth training pairs.

    python -m benchmarks.training.reconstruct_collections ../shared/data/train_photos --work data/recon
        [--only fox,cake] [--skip kitti]

One sub-folder of the input is one collection; each gets WORK/<name>/ (database.db, sparse/<k>/) and a line in
WORK/summary.json (images, registered images of the largest model, 3D points, seconds, camera mode). COLMAP's
default is one camera per image; where its largest model holds less than half of the photos, the collection is
reconstructed again with one shared camera (COLMAP's `single` camera mode: video frames and one-camera sets
without EXIF, whose focal length is otherwise a guess per image), and the better run is kept. Collections whose
summary line exists are skipped, so an interrupted run resumes. Our own pruner is not involved, so the labels
built from these models do not inherit its errors.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from sfmcli.batch import collect_images
from sfmcli.colmap import run_reference


def collections(root: str | Path, only: str = "", skip: str = "") -> list[str]:
    """Sorted names of the sub-folders of `root`, restricted to the comma-separated `only` when given, without
    the comma-separated `skip`."""
    names = sorted(p.name for p in Path(root).iterdir() if p.is_dir() and p.name not in skip.split(","))
    return [n for n in names if n in only.split(",")] if only else names


def load_store(work: Path, name: str) -> tuple[Path, dict]:
    """(path, contents) of the JSON store `name` in `work` (created), {} when absent."""
    work.mkdir(parents=True, exist_ok=True)
    path = work / name
    return path, json.loads(path.read_text()) if path.exists() else {}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", help="Folder of collections (one sub-folder each).")
    parser.add_argument("--work", required=True)
    parser.add_argument("--only", default="", help="Comma-separated collection names (default: all).")
    parser.add_argument("--skip", default="", help="Comma-separated collection names to leave out.")
    args = parser.parse_args(argv)
    work = Path(args.work)
    summary_path, summary = load_store(work, "summary.json")
    for name in collections(args.root, args.only, args.skip):
        done = summary.get(name)
        if done and ("camera_mode" in done or done["registered_images"] >= done["images"] / 2):
            continue
        images, _ = collect_images([Path(args.root) / name])
        out, mode = run_reference(images, work / name), "per-image"
        if out["registered_images"] < len(images) / 2:
            retry = run_reference(images, work / f"{name}.single", camera_mode="single")
            if retry["registered_images"] > out["registered_images"]:
                shutil.rmtree(work / name)
                (work / f"{name}.single").rename(work / name)
                retry["timings_s"]["total"] += out["timings_s"]["total"]
                out, mode = retry, "single"
            else:
                shutil.rmtree(work / f"{name}.single")
        summary[name] = {"images": len(images), "registered_images": out["registered_images"],
                         "models": len(out["models"]), "num_points3d": out["num_points3d"],
                         "seconds": out["timings_s"]["total"], "camera_mode": mode}
        print(name, summary[name], flush=True)
        tmp = summary_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        tmp.replace(summary_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
