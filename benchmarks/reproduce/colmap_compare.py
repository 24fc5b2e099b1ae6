"""Side-by-side: `sfmcli colmap` (our SIFT + SFMambaNet matches) vs COLMAP's own pipeline (pycolmap SIFT,
matching + verification, incremental mapping) on the same images.

    python -m benchmarks.reproduce.colmap_compare IMAGES --work DIR [--gt-cameras cameras.txt] [--pairs exhaustive]
        [--camera-mode MODE] [--json out.json] [-- extra `sfmcli colmap` options, e.g. --prune never]

Ours runs as the real command (`python -m sfmcli colmap`, its defaults unless overridden after `--`; `--camera-mode`
goes to both, and without it each pipeline uses its own default: sfmcli's exif, COLMAP's per-image), from
scratch (fresh output folder and feature cache); then COLMAP's own pipeline on the CPU. Reported: registered
images, 3D points, mean track length, mean reprojection error, wall time; with GT cameras, both models are
aligned to them (similarity on camera centres) and camera rotation / centre errors are given. Prints a
markdown table.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from sfmcli.batch import collect_images
from sfmcli.colmap import run_reference
from sfmcli.datasets.cameras import read_cameras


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
                            ("rotation_error_offset_removed_deg", "rotation error, common offset removed (deg)",
                             "{:.3f}"),
                            ("relative_rotation_error_deg", "relative rotation error of camera pairs (deg)",
                             "{:.3f}"),
                            ("center_error", "camera centre error (GT units)", "{:.4f}")):
        a, b = ours.get("gt_alignment"), theirs.get("gt_alignment")
        for stat in ("median", "max"):
            lines.append(_row(f"{label}, {stat}", a[key][stat] if a else None, b[key][stat] if b else None, fmt))
    for stage in ("extract", "match", "database", "mapping", "total"):
        lines.append(_row(f"time {stage} (s)", ours["timings_s"].get(stage), theirs["timings_s"].get(stage),
                          "{:.1f}"))
    lines.append(_row("wall time of the command (s)", ours.get("wall_s"), theirs["timings_s"]["total"], "{:.1f}"))
    ratio = ours.get("wall_s", ours["timings_s"]["total"]) / max(theirs["timings_s"]["total"], 1e-9)
    lines.append(f"| wall time ratio (ours / COLMAP) | {ratio:.2f} | 1.00 |")
    return "\n".join(lines)


def run_ours(args: argparse.Namespace, extra: list[str]) -> dict:
    """`sfmcli colmap` in a subprocess on a fresh output folder; its JSON summary, with "wall_s" added."""
    out = Path(args.work) / "ours"
    shutil.rmtree(out, ignore_errors=True)
    summary = Path(args.work) / "ours.json"
    cmd = [sys.executable, "-m", "sfmcli", "colmap", *args.images, "--output", str(out), "--json", str(summary),
           "--pairs", args.pairs, "--camera-model", args.camera_model, "-q"]
    if args.camera_mode:
        cmd += ["--camera-mode", args.camera_mode]
    if args.gt_cameras:
        cmd += ["--gt-cameras", args.gt_cameras]
    if args.recursive:
        cmd.append("--recursive")
    t = time.perf_counter()
    subprocess.run(cmd + extra, check=True, stdout=sys.stderr)
    result = json.loads(summary.read_text())
    result["wall_s"] = time.perf_counter() - t
    return result


def reference_camera_mode(mode: str | None) -> str:
    """COLMAP's camera mode for our `mode` (None: COLMAP's default, one camera per image; it has no exif mode)."""
    return "per-image" if mode in (None, "exif") else mode


def split_extra(argv: list[str] | None) -> tuple[list[str], list[str]]:
    """(the script's own arguments, the `sfmcli colmap` options after `--`) of `argv` (default sys.argv)."""
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        return argv, []
    return argv[:argv.index("--")], argv[argv.index("--") + 1:]


def main(argv: list[str] | None = None) -> int:
    argv, extra = split_extra(argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("images", nargs="+")
    parser.add_argument("--work", required=True, help="Working folder (its ours/ and colmap/ are replaced).")
    parser.add_argument("--gt-cameras", default=None)
    parser.add_argument("--pairs", default="exhaustive")
    parser.add_argument("--camera-mode", default=None,
                        help="Both pipelines' camera mode (COLMAP has no exif mode: per-image there).")
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL")
    parser.add_argument("--recursive", action="store_true")
    parser.add_argument("--skip-colmap", action="store_true", help="Only run ours.")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    Path(args.work).mkdir(parents=True, exist_ok=True)
    ours = run_ours(args, extra)
    theirs = {"registered_images": 0, "num_images": 0, "models": [], "num_points3d": 0, "mean_track_length": 0.0,
              "mean_reprojection_error": 0.0, "timings_s": {"total": float("nan")}}
    if not args.skip_colmap:
        gt = read_cameras(args.gt_cameras) if args.gt_cameras else None
        images, _ = collect_images(args.images, args.recursive)
        theirs = run_reference(images, Path(args.work) / "colmap", args.pairs, reference_camera_mode(args.camera_mode),
                               args.camera_model, gt)
    print(table(ours, theirs))
    if args.json:
        Path(args.json).write_text(json.dumps({"ours": ours, "colmap": theirs, "ours_options": extra}, indent=2)
                                   + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
