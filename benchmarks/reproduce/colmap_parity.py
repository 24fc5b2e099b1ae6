"""Registration parity on photo collections: `sfmcli colmap` (its defaults) vs COLMAP's own pipeline (pycolmap
SIFT, exhaustive matching and verification, incremental mapping; default options) on every collection.

    python -m benchmarks.reproduce.colmap_parity ../shared/data/train_photos --work runs/parity_bench
        [--only kitchen,lund] [--json parity.json] [-- extra `sfmcli colmap` options, e.g. --workers 2]

One sub-folder of the root is one collection. Both pipelines run from scratch on the same images, one after the
other (`colmap_compare.run_ours` / `run_reference`); finished collections are kept in WORK/parity.json, so an
interrupted run resumes (`--rerun-ours` runs ours again and keeps COLMAP's stored result). Prints a markdown
table: registered images of the largest model, number of models, 3D points and whole-run wall time for both,
and the wall-time ratio.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmarks.reproduce.colmap_compare import run_ours, split_extra
from benchmarks.training.reconstruct_collections import collections, load_store
from sfmcli.batch import collect_images
from sfmcli.colmap import run_reference


def _cells(summary: dict, seconds: float) -> list[str]:
    return [f"{summary['registered_images']}/{summary['num_images']}", str(len(summary["models"])),
            str(summary["num_points3d"]), f"{seconds:.0f}"]


def table(results: dict) -> str:
    """Markdown table of {collection: {"ours": summary, "colmap": summary}}."""
    lines = ["| collection | COLMAP: registered | models | points | time (s) | sfmcli: registered | models | "
             "points | time (s) | time ratio |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in sorted(results.items()):
        ours, theirs = r["ours"], r["colmap"]
        t_ours, t_theirs = ours["wall_s"], theirs["timings_s"]["total"]
        lines.append("| " + " | ".join([name, *_cells(theirs, t_theirs), *_cells(ours, t_ours),
                                        f"{t_ours / max(t_theirs, 1e-9):.2f}x"]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv, extra = split_extra(argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", help="Folder of collections (one sub-folder each).")
    parser.add_argument("--work", required=True)
    parser.add_argument("--only", default="", help="Comma-separated collection names (default: all).")
    parser.add_argument("--json", default=None, help="Also write the results here.")
    parser.add_argument("--rerun-ours", action="store_true",
                        help="Run ours again where WORK/parity.json holds a collection, keeping COLMAP's result.")
    args = parser.parse_args(argv)
    work = Path(args.work)
    store, results = load_store(work, "parity.json")
    names = collections(args.root, args.only)
    for name in names:
        if name in results and not args.rerun_ours:
            continue
        folder = Path(args.root) / name
        images, _ = collect_images([folder])
        run_args = argparse.Namespace(images=[str(folder)], work=str(work / name), pairs="exhaustive",
                                      camera_mode=None, camera_model="SIMPLE_RADIAL", gt_cameras=None,
                                      recursive=False)
        ours = run_ours(run_args, extra)
        theirs = results[name]["colmap"] if name in results else run_reference(images, work / name / "colmap")
        for summary in (ours, theirs):
            summary.pop("skipped", None)
        results[name] = {"ours": ours, "colmap": theirs}
        print(name, "ours", _cells(ours, ours["wall_s"]), "colmap", _cells(theirs, theirs["timings_s"]["total"]),
              file=sys.stderr, flush=True)
        tmp = store.with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=2) + "\n")
        tmp.replace(store)
    print(table({n: results[n] for n in names}))
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "ours_options": extra}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
