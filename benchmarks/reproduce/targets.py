"""The targets of the real-photo network against the best classical pipeline, at the product's defaults.

The best classical pipeline is `pose-eval`'s `poselib`: ratio test 0.8, one-to-one matches (the default
`--one-to-one`), PoseLib's LO-RANSAC with 10000 iterations. The default pipeline is `auto` (the gate; where it opens,
the pruner on every match, PoseLib, re-verification, the best classical model competing); `sfmamba+poselib` is the
same with the pruner on every pair, and `oracle` the ceiling (PoseLib on the ground truth's inliers of the same
matches), whose lead over the best classical pipeline is the headroom; section 0 gives the share of it each
pipeline captures. Splits: every collection of
`benchmarks/training/validation_split.txt` (images and pseudo ground truth from `pairs_from_model.py`, in
VAL_IMAGES/<name>) and their pair-weighted mean ("validation"); with `--dev`, fountain-P11 and its wide pairs too
(camera gaps 4-10), reported apart. For each seed it runs `sfmcli pose-eval` at ratio 0.8 and with plain NN,
writing OUT/seed<S>/<split>_<r0.8|nn>.{json,csv} (existing files are kept, so a rerun resumes), then prints:

0. AUC@5/10/20 of the best classical pipeline and of the default pipeline, both settings (the results table);
1. ratio 0.8: the default pipeline ahead of the best classical pipeline by >= 3 AUC@5 and >= 2 AUC@10;
2. plain NN + pruner + PoseLib ahead of ratio 0.8 + the best classical pipeline by >= 3 AUC@5;
3. plain NN: the no-RANSAC path (`sfmamba+irls`) at RANSAC's mAP@5 or above; the paper's `sfmamba` as it is;
4. no validation collection more than 1 AUC@5 behind the best classical pipeline (each setting);
5. pairs solved (error < 10 deg) on the widest half (by ground-truth rotation) of each validation collection:
   the default pipeline solves more than the best classical pipeline and loses at most 1 % of those it solves.

With several seeds, each figure is the mean with the range over seeds.

    python -m benchmarks.reproduce.targets OUT [--weights weights/full.pt] [--seeds 0,1,2] [--dev]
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
SPLIT_FILE = HERE.parent / "training" / "validation_split.txt"
CLASSICAL, PIPELINE, ALWAYS, ORACLE = "poselib", "auto", "sfmamba+poselib", "oracle"
METHODS = {"r0.8": ("0.8", f"{CLASSICAL},{PIPELINE},{ALWAYS},{ORACLE}"),
           "nn": ("1.0", f"ransac,sfmamba,sfmamba+irls,{CLASSICAL},{PIPELINE},{ALWAYS},{ORACLE}")}
SOLVED_DEG = 10.0


ONLY: list[str] = []  # --only: a subset of the validation collections (e.g. while some are not built yet)


def validation_collections() -> list[str]:
    """The collection names of validation_split.txt, in its order, without the retired ones (those of --only, when
    given)."""
    rows = [line.split() for line in SPLIT_FILE.read_text().splitlines() if line.strip() and line[0] != "#"]
    return [row[1] for row in rows if row[0] != "retired" and (not ONLY or row[1] in ONLY)]


def splits(val_images: Path, data: Path | None) -> dict[str, list[str]]:
    """Name -> pose-eval's pair arguments: the validation collections, then (with `data`) fountain-P11's."""
    out = {name: ["--pairs", str(val_images / name / "pairs_with_gt.txt")] for name in validation_collections()}
    if data is not None:
        fountain = data / "fountain-P11"
        out["fountain"] = ["--pairs", str(fountain / "pairs_with_gt.txt")]
        out["fountain_wide"] = ["--cameras", str(fountain / "cameras.txt"), "--min-gap", "4"]
    return out


def measure(out: Path, seed: int, split_args: dict[str, list[str]], weights: str) -> None:
    """pose-eval of every split in both settings for one seed (skipping finished runs)."""
    sfmcli = str(Path(sys.executable).with_name("sfmcli"))
    d = out / f"seed{seed}"
    d.mkdir(parents=True, exist_ok=True)
    for name, args in split_args.items():
        for tag, (ratio, methods) in METHODS.items():
            target = d / f"{name}_{tag}.json"
            if target.exists():
                continue
            cmd = [sfmcli, "pose-eval", *args, "--ratio", ratio, "--methods", methods, "--weights",
                   f"sfmamba={weights}", "--seed", str(seed), "--csv", str(d / f"{name}_{tag}.csv"),
                   "--json", str(target)]
            print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def errors(path: Path, only: set[str] | None = None) -> dict[str, dict[str, float]]:
    """Method -> {pair: pose error (deg)} from a pose-eval CSV (restricted to the pairs `only`)."""
    out: dict[str, dict[str, float]] = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            if only is None or row["pair"] in only:
                out.setdefault(row["method"], {})[row["pair"]] = float(row["err_deg"])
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
    cache: dict[tuple, dict] = {}

    def v(seed: int, name: str, tag: str, method: str, key: str = "auc@5") -> float:
        if (seed, name, tag) not in cache:
            cache[seed, name, tag] = json.loads((out / f"seed{seed}" / f"{name}_{tag}.json").read_text())
        return cache[seed, name, tag]["methods"][method][key]

    def pairs(seed: int, name: str) -> int:
        v(seed, name, "r0.8", CLASSICAL)
        return cache[seed, name, "r0.8"]["pairs"]

    val = validation_collections()
    groups = {n: [n] for n in split_args}
    groups["validation"] = val

    def g(name: str, tag: str, method: str, key: str = "auc@5") -> list[float]:
        """Per seed, the figure of `method` on split or group `name` (pair-weighted over a group)."""
        names = groups[name]
        return [sum(pairs(s, n) * v(s, n, tag, method, key) for n in names) / sum(pairs(s, n) for n in names)
                for s in seeds]

    def diff(a: list[float], b: list[float]) -> list[float]:
        return [x - y for x, y in zip(a, b, strict=True)]

    print(f"seeds {','.join(map(str, seeds))}; AUC and mAP in percent; mean [min, max] over seeds; validation = "
          f"{', '.join(val)} ({sum(pairs(seeds[0], n) for n in val)} pairs, weighted by pairs)")
    print("\n0. AUC@5 / @10 / @20: best classical pipeline (ratio 0.8, one-to-one, PoseLib), the default pipeline "
          "(the gate), the pruner on every pair, the oracle (the ceiling); with the share of the headroom (oracle - "
          "classical, AUC@5) captured")
    for name in groups:
        base = statistics.mean(g(name, "r0.8", CLASSICAL))
        cells = [f"classical {base:.1f}"]
        for tag in ("r0.8", "nn"):
            ceiling = statistics.mean(g(name, tag, ORACLE))
            for label, m in (("auto", PIPELINE), ("always", ALWAYS)):
                got = [statistics.mean(g(name, tag, m, k)) for k in ("auc@5", "auc@10", "auc@20")]
                share = 100 * (got[0] - base) / (ceiling - base) if ceiling > base else float("nan")
                cells.append(f"{label} {tag} " + " / ".join(f"{x:.1f}" for x in got) + f" ({share:.0f} %)")
            cells.append(f"oracle {tag} {ceiling:.1f}")
        print(f"   {name:14s} " + "   ".join(cells))
    print("\n1. ratio 0.8: default pipeline - best classical, AUC@5 (>= 3) and AUC@10 (>= 2)")
    for name in groups:
        d5, d10 = (diff(g(name, "r0.8", PIPELINE, k), g(name, "r0.8", CLASSICAL, k)) for k in ("auc@5", "auc@10"))
        ok = statistics.mean(d5) >= 3 and statistics.mean(d10) >= 2
        print(f"   {name:14s} {fmt(d5):22s} {fmt(d10):22s} {'met' if ok else 'missed'}")
    print("\n2. plain NN + pruner + PoseLib - ratio 0.8 best classical, AUC@5 (>= 3)")
    for name in groups:
        d5 = diff(g(name, "nn", PIPELINE), g(name, "r0.8", CLASSICAL))
        print(f"   {name:14s} {fmt(d5):22s} {'met' if statistics.mean(d5) >= 3 else 'missed'}")
    print("\n3. plain NN, mAP@5: no-RANSAC path (sfmamba+irls) and the paper's sfmamba against RANSAC")
    for name in groups:
        irls, net, ransac = (g(name, "nn", m, "map@5") for m in ("sfmamba+irls", "sfmamba", "ransac"))
        ok = statistics.mean(irls) >= statistics.mean(ransac)
        print(f"   {name:14s} irls {fmt(irls):20s} sfmamba {fmt(net):20s} RANSAC {fmt(ransac):20s} "
              f"{'met' if ok else 'missed'}")
    print("\n4. per validation collection, default pipeline - best classical, AUC@5 (target: >= -1)")
    for name in val:
        cells = []
        for tag in ("r0.8", "nn"):
            d5 = diff(g(name, tag, PIPELINE), g(name, "r0.8", CLASSICAL))
            cells.append(f"{tag} {fmt(d5):22s} {'met' if statistics.mean(d5) >= -1 else 'missed'}")
        print(f"   {name:14s} " + "   ".join(cells))
    print(f"\n5. widest half of each validation collection, pairs solved (< {SOLVED_DEG:g} deg): best classical -> "
          "default pipeline (rescued / lost); target: more, lost <= 1 % of the pipeline's")
    for name in val:
        only = widest_half(Path(split_args[name][1]))
        for tag in ("r0.8", "nn"):
            rows = []
            for s in seeds:
                base = errors(out / f"seed{s}" / f"{name}_r0.8.csv", only)[CLASSICAL]
                ours = errors(out / f"seed{s}" / f"{name}_{tag}.csv", only)[PIPELINE]
                a = {p for p, e in base.items() if e < SOLVED_DEG}
                b = {p for p, e in ours.items() if e < SOLVED_DEG}
                rows.append((len(a), len(b), len(b - a), len(a - b)))
            a, b, rescued, lost = (statistics.mean(c) for c in zip(*rows, strict=True))
            ok = b > a and lost <= 0.01 * b
            print(f"   {name:14s} widest {len(only):3d} {tag:5s} {a:5.1f} -> {b:5.1f} ({rescued:.1f} / {lost:.1f})  "
                  f"{'met' if ok else 'missed'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("--weights", default="weights/full.pt")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--val-images", type=Path, default=Path("data/val_images"))
    parser.add_argument("--dev", action="store_true", help="Also fountain-P11 and its wide pairs (reported apart).")
    parser.add_argument("--data", type=Path, default=HERE.parents[2] / "shared" / "data")
    parser.add_argument("--report-only", action="store_true", help="Print the report from existing files.")
    parser.add_argument("--only", default="", help="Comma-separated validation collections (default: all).")
    args = parser.parse_args()
    ONLY.extend(n for n in args.only.split(",") if n)
    seeds = [int(s) for s in args.seeds.split(",")]
    split_args = splits(args.val_images, args.data if args.dev else None)
    if not args.report_only:
        for seed in seeds:
            measure(args.out, seed, split_args, args.weights)
    report(args.out, seeds, split_args)


if __name__ == "__main__":
    main()
