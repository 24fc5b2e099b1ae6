"""Latency of `sfmcli match` against the OpenCV-only pipeline (`benchmarks/reproduce/opencv_match.py`).

Cold processes: each round runs, one after another, the OpenCV-only script, `sfmcli match` (defaults: the
pruner and PoseLib) and `sfmcli match --prune never`, from process start to exit; the medians over the rounds and
their ratios to the OpenCV-only script are printed, as wall time and as CPU time (user + system, which a busy
machine inflates less). Running them in turns lets a load that changes over time hit all three alike.

Warm, per pair (`--pairs-dir`): the many-pair cost that `match-pairs` and `colmap` pay once their worker is
running, with the features cached: one thread (as their workers run), SIFT extracted once per image, the
pruner loaded and warmed; then, for every pair of consecutive images, the OpenCV-only matching and MAGSAC++ +
recoverPose against `sfmcli.pipeline.match_features` with the default settings and with --prune never.

    python -m benchmarks.reproduce.match_latency                      # the DSC_0410 / DSC_0411 photos, 5 rounds
    python -m benchmarks.reproduce.match_latency --pairs-dir ../shared/data/fountain-P11/images --json latency.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PAIRS = HERE.parents[2] / "shared" / "data" / "pairs"


def run_cold(cmd: list[str]) -> tuple[float, float]:
    """(wall s, CPU s) of one process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    res = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        sys.exit(f"Error: {' '.join(cmd)} exited with {res.returncode}: {res.stderr.strip()[-300:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def cold(img0: str, img1: str, rounds: int) -> dict:
    """Medians of wall and CPU time per command over `rounds` rounds run in turns."""
    sfmcli = str(Path(sys.executable).with_name("sfmcli"))
    commands = {"opencv": [sys.executable, str(HERE / "opencv_match.py"), img0, img1],
                "sfmcli match": [sfmcli, "match", img0, img1],
                "sfmcli match --prune never": [sfmcli, "match", img0, img1, "--prune", "never"]}
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name in commands}
    for _ in range(rounds):
        for name, cmd in commands.items():
            runs[name].append(run_cold(cmd))
    out = {}
    for name, values in runs.items():
        out[name] = {"wall_s": statistics.median(v[0] for v in values),
                     "cpu_s": statistics.median(v[1] for v in values),
                     "wall_all": [round(v[0], 3) for v in values]}
    for name in commands:
        out[name]["wall_over_opencv"] = out[name]["wall_s"] / out["opencv"]["wall_s"]
        out[name]["cpu_over_opencv"] = out[name]["cpu_s"] / out["opencv"]["cpu_s"]
    return out


def warm(folder: Path, limit: int) -> dict:
    """Median per-pair wall and CPU ms of the OpenCV-only step and of match_features (default, --prune never) on
    cached features of consecutive images of `folder`, single-threaded, with sfmcli's stage timings."""
    if "numpy" in sys.modules:
        sys.exit("Error: numpy was loaded before its BLAS could be set to one thread")
    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # numpy's BLAS (the NN search's products) reads it when it loads
    import cv2
    import numpy as np
    import torch

    from benchmarks.reproduce import opencv_match
    from sfmcli.features import extract_sift, load_image
    from sfmcli.intrinsics import resolve_intrinsics
    from sfmcli.pipeline import MatchConfig, load_pruner, match_features

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".ppm"))
    paths = paths[: limit + 1]
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
    cv_feats = [opencv_match.features(im) for im in images]
    ours = [extract_sift(load_image(p).image, 2000) for p in paths]
    Ks = [resolve_intrinsics(p, f.image_size)[0] for p, f in zip(paths, ours, strict=True)]
    config, unpruned = MatchConfig(), MatchConfig(prune=False)
    pruner = load_pruner(config, warm=True)
    times: dict[str, list[tuple[float, float]]] = {"opencv": [], "sfmcli": [], "sfmcli --prune never": []}
    stages: dict[str, list[dict]] = {"sfmcli": [], "sfmcli --prune never": []}

    def timed(fn, *args, **kwargs) -> tuple[object, tuple[float, float]]:
        start, cpu = time.perf_counter(), time.process_time()
        res = fn(*args, **kwargs)
        return res, ((time.perf_counter() - start) * 1e3, (time.process_time() - cpu) * 1e3)

    def opencv(i: int) -> None:
        (kp0, d0), (kp1, d1) = cv_feats[i], cv_feats[i + 1]
        m = opencv_match.ratio_matches(d0, d1)
        if len(m) >= 8:
            opencv_match.relative_pose(kp0[m[:, 0]], kp1[m[:, 1]], Ks[i], Ks[i + 1])

    for i in range(len(paths) - 1):
        times["opencv"].append(timed(opencv, i)[1])
        for name, cfg, p in (("sfmcli", config, pruner), ("sfmcli --prune never", unpruned, None)):
            res, t = timed(match_features, ours[i], ours[i + 1], Ks[i], Ks[i + 1], cfg, pruner=p)
            times[name].append(t)
            stages[name].append(res.timings_ms)
    out = {name: {"ms_per_pair": float(np.median([v[0] for v in values])),
                  "cpu_ms_per_pair": float(np.median([v[1] for v in values])),
                  "ms_all": [round(v[0], 1) for v in values]} for name, values in times.items()}
    for name in times:
        out[name]["over_opencv"] = out[name]["ms_per_pair"] / out["opencv"]["ms_per_pair"]
        out[name]["cpu_over_opencv"] = out[name]["cpu_ms_per_pair"] / out["opencv"]["cpu_ms_per_pair"]
    for name, rows in stages.items():
        out[name]["stages_ms"] = {k: float(np.median([r.get(k, 0.0) for r in rows])) for k in rows[0]}
    return {"pairs": len(paths) - 1, "folder": str(folder), **out}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("images", nargs="*", default=[str(PAIRS / "DSC_0410.JPG"), str(PAIRS / "DSC_0411.JPG")])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--pairs-dir", type=Path, default=None, help="Also time warm per-pair costs on this folder.")
    parser.add_argument("--limit", type=int, default=10, help="Pairs of --pairs-dir (consecutive images).")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if len(args.images) != 2:
        sys.exit("Error: give two images (or none for the DSC_0410 / DSC_0411 photos)")
    result = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": len(os.sched_getaffinity(0)),
              "images": args.images, "rounds": args.rounds, "cold": cold(*args.images, args.rounds)}
    print(f"cold process, median of {args.rounds} rounds in turns ({result['cpus']} CPUs):")
    for name, r in result["cold"].items():
        print(f"  {name:26s} wall {r['wall_s']:6.2f} s ({r['wall_over_opencv']:.2f}x)   "
              f"CPU {r['cpu_s']:6.2f} s ({r['cpu_over_opencv']:.2f}x)")
    if args.pairs_dir is not None:
        result["warm"] = warm(args.pairs_dir, args.limit)
        print(f"warm, cached features, one thread, median of {result['warm']['pairs']} pairs:")
        for name in ("opencv", "sfmcli", "sfmcli --prune never"):
            r = result["warm"][name]
            stages = ", ".join(f"{k} {v:.0f}" for k, v in r.get("stages_ms", {}).items() if k != "total")
            print(f"  {name:26s} {r['ms_per_pair']:7.1f} ms/pair ({r['over_opencv']:.2f}x)   CPU "
                  f"{r['cpu_ms_per_pair']:7.1f} ms ({r['cpu_over_opencv']:.2f}x)"
                  + (f"   [{stages}]" if stages else ""))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
