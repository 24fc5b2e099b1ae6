"""Side-by-side: `sfmcli colmap` (our SIFT + SFMambaNet matches) vs COLMAP's own pipeline (pycolmap SIFT,
matching + verification, incremental mapping) on the same images.

    python benchmarks/colmap_compare.py IMAGES --work DIR [--gt-cameras cameras.txt] [--pairs exhaustive]
        [--camera-mode per-image] [--no-prune] [--workers N] [--json out.json]

Both start from scratch (our feature cache is cleared), run on the CPU, and report registered images, 3D
points, mean track length, mean reprojection error and wall time; with GT cameras, both models are aligned
to them (similarity on camera centres) and camera rotation / centre errors are reported. Prints a markdown
table.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from sfmcli.batch import collect_images
from sfmcli.colmap import ColmapOptions, read_gt_cameras, run_colmap, run_reference
from sfmcli.pipeline import MatchConfig


def _row(label: str, ours, theirs, fmt: str = "{}") -> str:
    def cell(v):
        return "-" if v is None else fmt.format(v)

    return f"| {label} | {cell(ours)} | {cell(theirs)} |"


def table(ours: dict, theirs: dict) -> str:
    """Markdown table of the two summaries."""
    lines = ["| | sfmcli colmap | COLMAP |", "| --- | --- | --- |",
             _row("registered images", f"{ours['registered_images']} / {ours['num_images']}",
                  f"{theirs['registered_images']} / {theirs['num_images']}"),
             _row("models", len(ours["models"]), len(theirs["models"])),
             _row("verified pairs", ours.get("verified_pairs"), theirs.get("verified_pairs")),
             _row("3D points", ours["num_points3d"], theirs["num_points3d"]),
             _row("mean track length", ours["mean_track_length"], theirs["mean_track_length"], "{:.2f}"),
             _row("mean reprojection error (px)", ours["mean_reprojection_error"],
                  theirs["mean_reprojection_error"], "{:.3f}")]
    for key, label, fmt in (("rotation_error_deg", "rotation error (deg)", "{:.3f}"),
                            ("center_error", "camera centre error (GT units)", "{:.4f}")):
        a, b = ours.get("gt_alignment"), theirs.get("gt_alignment")
        for stat in ("median", "max"):
            lines.append(_row(f"{label}, {stat}", a[key][stat] if a else None, b[key][stat] if b else None, fmt))
    for stage in ("extract", "match", "database", "mapping", "total"):
        lines.append(_row(f"time {stage} (s)", ours["timings_s"].get(stage), theirs["timings_s"].get(stage),
                          "{:.1f}"))
    ratio = ours["timings_s"]["total"] / max(theirs["timings_s"]["total"], 1e-9)
    lines.append(f"| wall time ratio (ours / COLMAP) | {ratio:.2f} | 1.00 |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("images", nargs="+")
    parser.add_argument("--work", required=True, help="Working folder (its ours/ and colmap/ are replaced).")
    parser.add_argument("--gt-cameras", default=None)
    parser.add_argument("--pairs", default="exhaustive")
    parser.add_argument("--camera-mode", default="per-image")
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL")
    parser.add_argument("--recursive", action="store_true")
    parser.add_argument("--no-prune", action="store_true")
    parser.add_argument("--weights", default=None)
    parser.add_argument("--estimator", default="magsac")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip-colmap", action="store_true", help="Only run ours.")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    work = Path(args.work)
    gt = read_gt_cameras(args.gt_cameras) if args.gt_cameras else None
    config = MatchConfig(prune=not args.no_prune, weights=args.weights, estimator=args.estimator)
    shutil.rmtree(work / "ours", ignore_errors=True)
    options = ColmapOptions(pairs=args.pairs, camera_mode=args.camera_mode, camera_model=args.camera_model,
                            recursive=args.recursive, workers=args.workers, gt_cameras=args.gt_cameras)
    ours = run_colmap(args.images, work / "ours", config, options)
    theirs = {"registered_images": 0, "num_images": 0, "models": [], "num_points3d": 0, "mean_track_length": 0.0,
              "mean_reprojection_error": 0.0, "timings_s": {"total": float("nan")}}
    if not args.skip_colmap:
        images, _ = collect_images(args.images, args.recursive)
        theirs = run_reference(images, work / "colmap", args.pairs, args.camera_mode, args.camera_model, gt)
    print(table(ours, theirs))
    if args.json:
        Path(args.json).write_text(json.dumps({"ours": ours, "colmap": theirs}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
