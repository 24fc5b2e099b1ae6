"""The five targets of the real-photo network, measured with the product's defaults and reported one by one.

Splits: fountain-P11 (its 40 pairs), fountain wide (camera gaps 4-10), and the held-out validation collections
sceaux_castle and buddha (`benchmarks/training/pairs_from_model.py` images and pseudo ground truth). For each seed it
runs `sfmcli pose-eval` at ratio 0.8 and with plain NN, and `benchmarks/reproduce/ratio_control.py`, writing
OUT/seed<S>/<split>_<what>.json (existing files are kept, so a rerun resumes), then prints:

0. AUC@5 of the best classical estimator alone and of the default pipeline, per split and over both validation
   collections (the README's results table);
1. default pipeline (pruner + PoseLib, ratio 0.8) against the ratio control: margin >= 3 AUC@5;
2. the default pipeline against PoseLib alone at ratio 0.8: ahead on AUC@5/10/20;
3. the network alone (plain NN) against RANSAC, mAP@5;
4. plain NN, pruner + MAGSAC++, against ratio 0.8 + MAGSAC++, AUC@5;
5. pairs solved (error < 10 deg) by the estimator alone and by the pruned pipeline: more solved, at most 1 %
   of the estimator's lost; on fountain wide, and on the widest half (by ground-truth rotation) of each
   validation collection.

With several seeds, each figure is the mean with the range over seeds.

    python -m benchmarks.reproduce.targets OUT [--weights weights/full.pt] [--seeds 0,1,2,3,4]
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np

from sfmcli.datasets.pairs import read_pairs
from sfmcli.geometry import rotation_angle

HERE = Path(__file__).resolve().parent
R08 = "poselib,sfmamba+poselib,magsac,sfmamba+magsac"
NN = "ransac,sfmamba,poselib,sfmamba+poselib,magsac,sfmamba+magsac"
SOLVED_DEG = 10.0


def splits(data: Path, val_images: Path) -> dict[str, list[str]]:
    """Name -> the pair arguments shared by pose-eval and ratio_control.py."""
    fountain = data / "fountain-P11"
    out = {"fountain": ["--pairs", str(fountain / "pairs_with_gt.txt")],
           "fountain_wide": ["--cameras", str(fountain / "cameras.txt"), "--min-gap", "4"]}
    for name in ("sceaux_castle", "buddha"):
        out[name] = ["--pairs", str(val_images / name / "pairs_with_gt.txt")]
    return out


def run(cmd: list[str], target: Path) -> None:
    """Run `cmd` unless `target` exists (a finished earlier run)."""
    if target.exists():
        return
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def measure(out: Path, seed: int, split_args: dict[str, list[str]], weights: str) -> None:
    sfmcli = str(Path(sys.executable).with_name("sfmcli"))
    d = out / f"seed{seed}"
    d.mkdir(parents=True, exist_ok=True)
    for name, args in split_args.items():
        for tag, ratio, methods in (("r0.8", "0.8", R08), ("nn", "1.0", NN)):
            run([sfmcli, "pose-eval", *args, "--ratio", ratio, "--methods", methods, "--weights",
                 f"sfmamba={weights}", "--seed", str(seed), "--csv", str(d / f"{name}_{tag}.csv"),
                 "--json", str(d / f"{name}_{tag}.json")], d / f"{name}_{tag}.json")
        run([sys.executable, "-m", "benchmarks.reproduce.ratio_control", *args, "--ratio", "0.8",
             "--estimator", "poselib", "--weights", weights, "--seed", str(seed),
             "--json", str(d / f"{name}_control.json")],
            d / f"{name}_control.json")


def solved(path: Path, only: set[str] | None) -> dict[str, set[str]]:
    """Method -> the pairs it solves (of `only`, when given), from a pose-eval CSV."""
    out: dict[str, set[str]] = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            if float(row["err_deg"]) < SOLVED_DEG and (only is None or row["pair"] in only):
                out.setdefault(row["method"], set()).add(row["pair"])
    return out


def widest_half(pairs_file: Path) -> set[str]:
    """The pairs of a pairs_with_gt.txt whose ground-truth rotation is above the median ("name0 name1")."""
    pairs = read_pairs(pairs_file)
    angles = np.array([rotation_angle(p.R) for p in pairs])
    return {f"{p.name0} {p.name1}" for p, a in zip(pairs, angles, strict=True) if a > np.median(angles)}


def fmt(values: list[float]) -> str:
    """Mean, and the range when there are several seeds."""
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{statistics.mean(values):.1f} [{min(values):.1f}, {max(values):.1f}]"


def report(out: Path, seeds: list[int], split_args: dict[str, list[str]]) -> None:
    names = list(split_args)
    cache: dict[tuple, dict] = {}

    def v(seed: int, name: str, what: str, method: str, key: str = "auc@5") -> float:
        if (seed, name, what) not in cache:
            path = out / f"seed{seed}" / f"{name}_{what}.json"
            cache[seed, name, what] = json.loads(path.read_text())["methods"]
        return cache[seed, name, what][method][key]

    print(f"seeds {','.join(map(str, seeds))}; AUC in percent; mean [min, max] over seeds")
    print("\n0. AUC@5 (mean over seeds): the best classical estimator alone against the default pipeline "
          "(pruner + PoseLib); validation = sceaux_castle and buddha, weighted by pairs")
    groups = {n: {n: 1} for n in names}
    groups["validation"] = {n: len(read_pairs(split_args[n][1])) for n in ("sceaux_castle", "buddha")}

    def auc5(group: dict[str, int], tag: str, method: str) -> float:
        total = sum(group.values())
        return statistics.mean(sum(w * v(s, n, tag, method) for n, w in group.items()) / total for s in seeds)

    for tag, label in (("r0.8", "ratio 0.8"), ("nn", "plain NN")):
        classical = ("magsac", "poselib") if tag == "r0.8" else ("ransac", "magsac", "poselib")
        for name, group in groups.items():
            alone = {m: auc5(group, tag, m) for m in classical}
            best = max(alone, key=alone.get)
            print(f"   {label:9s} {name:14s} {best:8s} {alone[best]:5.1f}   pruner + PoseLib "
                  f"{auc5(group, tag, 'sfmamba+poselib'):5.1f}")
    print("\n1. default pipeline - ratio control, AUC@5 (target >= 3)")
    for n in names:
        m = [v(s, n, "r0.8", "sfmamba+poselib") - v(s, n, "control", "ratio control") for s in seeds]
        print(f"   {n:14s} {fmt(m):22s} {'met' if statistics.mean(m) >= 3 else 'missed'}")
    print("\n2. ratio 0.8: default pipeline - PoseLib alone, AUC@5 / @10 / @20 (target: all > 0)")
    for n in names:
        ms = [[v(s, n, "r0.8", "sfmamba+poselib", k) - v(s, n, "r0.8", "poselib", k) for s in seeds]
              for k in ("auc@5", "auc@10", "auc@20")]
        means = [round(statistics.mean(m), 1) for m in ms]  # ahead at the reported precision
        verdict = "met" if min(means) > 0 else "level, missed" if min(means) == 0 else "missed"
        print(f"   {n:14s} {' / '.join(fmt(m) for m in ms):40s} {verdict}")
    print("\n3. plain NN, mAP@5: network alone against RANSAC (target: level or ahead)")
    for n in names:
        net = [v(s, n, "nn", "sfmamba", "map@5") for s in seeds]
        ransac = [v(s, n, "nn", "ransac", "map@5") for s in seeds]
        ok = statistics.mean(net) >= statistics.mean(ransac)
        print(f"   {n:14s} network {fmt(net):20s} RANSAC {fmt(ransac):20s} {'met' if ok else 'missed'}")
    print("\n4. AUC@5: plain NN + pruner + MAGSAC++ against ratio 0.8 + MAGSAC++ (target: ahead)")
    for n in names:
        m = [v(s, n, "nn", "sfmamba+magsac") - v(s, n, "r0.8", "magsac") for s in seeds]
        print(f"   {n:14s} {fmt(m):22s} {'met' if statistics.mean(m) > 0 else 'missed'}")
    print(f"\n5. pairs solved (< {SOLVED_DEG:g} deg): estimator alone -> pruned (rescued / lost); target: more, "
          "lost <= 1 %")
    wide: dict[str, set[str] | None] = {"fountain_wide": None}
    for n in ("sceaux_castle", "buddha"):
        wide[n] = widest_half(Path(split_args[n][1]))
    for n, only in wide.items():
        label = n if only is None else f"{n} widest {len(only)}"
        for tag in ("r0.8", "nn"):
            for est in ("poselib", "magsac"):
                rows = []
                for s in seeds:
                    sv = solved(out / f"seed{s}" / f"{n}_{tag}.csv", only)
                    alone, pruned = sv.get(est, set()), sv.get(f"sfmamba+{est}", set())
                    rows.append((len(alone), len(pruned), len(pruned - alone), len(alone - pruned)))
                a, p, r, lost = (statistics.mean(c) for c in zip(*rows, strict=True))
                ok = p > a and lost <= 0.01 * a
                print(f"   {label:22s} {tag:5s} {est:8s} {a:5.1f} -> {p:5.1f} ({r:.1f} / {lost:.1f})  "
                      f"{'met' if ok else 'missed'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("--weights", default="weights/full.pt")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--data", type=Path, default=HERE.parents[2] / "shared" / "data")
    parser.add_argument("--val-images", type=Path, default=Path("data/val_images"))
    parser.add_argument("--report-only", action="store_true", help="Print the report from existing files.")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    split_args = splits(args.data, args.val_images)
    if not args.report_only:
        for seed in seeds:
            measure(args.out, seed, split_args, args.weights)
    report(args.out, seeds, split_args)


if __name__ == "__main__":
    main()
