"""Cost growth of `sfmcli colmap` with the number of photos, and the scenes of a mixed folder.

    python -m benchmarks.reproduce.colmap_growth run --photos ../shared/data/train_photos --work runs/growth \
        --sizes 50 100 200 481 --pairs retrieval:10 --cache-dir runs/growth/cache
    python -m benchmarks.reproduce.colmap_growth scenes runs/growth/481-retrieval_10 \
        --alone data/recon/summary.json

`run`: for each size n, a folder of symbolic links to n photos (a fixed random order of every photo of the
collections, seed 0; nested subsets) and `sfmcli colmap` on it for each --pairs spec, measuring wall time and
the peak memory of the whole process tree (the sum of every process's resident set, sampled every 0.2 s);
one JSON line per run in WORK/growth.jsonl. With --cache-dir shared, SIFT comes from a warm cache (extraction
is then measured once, cold, separately). `scenes`: per collection (the top folder of an image name), the
largest model's share of its photos, against the collection reconstructed alone, and any model that holds
photos of two collections.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm")


def make_subset(photos: Path, n: int, out: Path) -> int:
    """Symbolic links out/<collection>/<file> to the first `n` photos of a seeded random order; returns the
    number linked."""
    files = sorted(p for p in photos.glob("*/*") if p.suffix.lower() in SUFFIXES)
    random.Random(0).shuffle(files)
    for p in files[:n]:
        link = out / p.parent.name / p.name
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.is_symlink():
            link.symlink_to(p.resolve())
    return min(n, len(files))


def tree_rss(root: int) -> int:
    """Resident bytes of process `root` and all its descendants (from /proc)."""
    parent, rss = {}, {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            parent[int(d)] = int(fields[1])
            rss[int(d)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            continue
    keep, frontier = {root}, [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p and c not in keep]
        keep.update(kids)
        frontier += kids
    return sum(rss.get(p, 0) for p in keep)


def measure(cmd: list[str]) -> tuple[int, float, int]:
    """(exit code, wall seconds, peak tree RSS bytes) of running `cmd`."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd)
    peak = 0
    stop = threading.Event()

    def sample() -> None:
        nonlocal peak
        while not stop.wait(0.2):
            peak = max(peak, tree_rss(proc.pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    code = proc.wait()
    stop.set()
    sampler.join()
    return code, time.perf_counter() - t, peak


def run(args: argparse.Namespace) -> None:
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    for n in args.sizes:
        subset = work / f"photos-{n}"
        count = make_subset(Path(args.photos), n, subset)
        for spec in args.pairs:
            out = work / f"{n}-{spec.replace(':', '_').replace('+', '-')}"
            cmd = ["sfmcli", "colmap", str(subset), "-r", "-o", str(out), "--pairs", spec, "--overwrite",
                   "--json", str(out) + ".json", "-q"]
            if args.cache_dir:
                cmd += ["--cache-dir", args.cache_dir]
            print(" ".join(cmd), flush=True)
            code, wall, peak = measure(cmd)
            record = {"photos": count, "pairs_spec": spec, "exit_code": code, "wall_s": round(wall, 1),
                      "peak_rss_mib": round(peak / 2**20), "warm_cache": bool(args.cache_dir)}
            if code == 0:
                s = json.loads(Path(str(out) + ".json").read_text())
                record.update(num_pairs=s["num_pairs"], verified_pairs=s["verified_pairs"],
                              timings_s=s["timings_s"], models=[m["registered_images"] for m in s["models_detail"]])
            with open(work / "growth.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
            print(json.dumps(record), flush=True)


def scenes(args: argparse.Namespace) -> None:
    import pycolmap

    out = Path(args.output)
    alone = json.loads(Path(args.alone).read_text()) if args.alone else {}
    per_model = []
    for d in sorted((out / "sparse").iterdir()):
        if d.is_dir() and d.name.isdigit():
            names = [im.name for im in pycolmap.Reconstruction(d).images.values() if im.has_pose]
            counts: dict[str, int] = {}
            for n in names:
                counts[n.split("/")[0]] = counts.get(n.split("/")[0], 0) + 1
            per_model.append((d.name, counts))
    mixed = [(m, c) for m, c in per_model if len(c) > 1]
    photos = {p.name: sum(1 for f in p.iterdir() if f.suffix.lower() in SUFFIXES)
              for p in Path(args.photos).iterdir() if p.is_dir()}
    rows, met = [], True
    print("| collection | photos | alone (COLMAP) | largest model in the union | share | target |")
    print("| --- | ---: | ---: | ---: | ---: | --- |")
    for scene in sorted(photos):
        best = max((c.get(scene, 0) for _, c in per_model), default=0)
        ref = alone.get(scene, {}).get("registered_images")
        share = best / ref if ref else None
        ok = "n/a" if not ref else ("met" if best >= 0.9 * ref else "missed")
        met &= ok != "missed"
        rows.append({"collection": scene, "photos": photos[scene], "alone": ref, "union": best, "share": share})
        print(f"| {scene} | {photos[scene]} | {ref if ref is not None else '-'} | {best} | "
              f"{'-' if share is None else f'{100 * share:.0f} %'} | {ok} |")
    print(f"\nmodels: {len(per_model)}; models mixing collections: {len(mixed)} {mixed if mixed else ''}")
    print(f"target (>= 90 % of the alone run, every collection it registers): {'met' if met else 'missed'}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "mixed_models": mixed, "models": per_model}, indent=1))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="colmap at several sizes")
    r.add_argument("--photos", required=True, help="folder of collection folders")
    r.add_argument("--work", required=True)
    r.add_argument("--sizes", type=int, nargs="+", required=True)
    r.add_argument("--pairs", nargs="+", default=["retrieval:10"])
    r.add_argument("--cache-dir", default=None, help="shared SIFT cache (warm runs)")
    s = sub.add_parser("scenes", help="per collection: the union's largest model against the alone run")
    s.add_argument("output", help="the union's colmap output folder")
    s.add_argument("--photos", required=True, help="folder of collection folders")
    s.add_argument("--alone", default=None, help="summary.json of the collections reconstructed alone")
    s.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    {"run": run, "scenes": scenes}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
