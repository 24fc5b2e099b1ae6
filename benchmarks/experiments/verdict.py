"""The two-view verdict (`sfmcli.pipeline.verdict`) on pairs that have no answer and on pairs that have one: how many
pairs of photos of unrelated collections `match` would report as ok, and how many validation pairs solved
(pose error < 5 deg) the verdict would turn away, at the default pipeline with ratio 0.8 and with plain NN.

    python -m benchmarks.experiments.verdict --photos ../shared/data/train_photos --sets data/val_images
        [--unrelated 16] [--ratios 0.8,1.0] [--weights PATH] [--json OUT]

Unrelated pairs: the first photo (in name order) of collection i against that of collection i + K, for the
collections in name order (K = the number of collections // 2), the first `--unrelated` of them. Validation pairs:
every pair of each collection of benchmarks/training/validation_split.txt (its retired ones left out) under --sets,
with their intrinsics; "solved" counts the estimated pose whatever the verdict, "kept" the solved ones it accepts.
The JSON also lists, for every unrelated pair and every solved pair, the statistics the verdict reads (inliers,
their share of the ratio-tested matches, `pipeline.inlier_spread`), so that other thresholds can be read off it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path


def support(res, label: str) -> dict:
    """The statistics the verdict reads of one result, and its status."""
    from sfmcli import pipeline

    return {"pair": label, "status": res.status, "inliers": res.num_inliers,
            "share": round(pipeline.ratio_tested_share(res), 4),
            "spread": round(pipeline.inlier_spread(res), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", required=True, help="Folder of collections (one sub-folder each).")
    parser.add_argument("--sets", required=True, help="Folder of the validation collections (NAME/pairs_with_gt.txt).")
    parser.add_argument("--unrelated", type=int, default=16)
    parser.add_argument("--ratios", default="0.8,1.0")
    parser.add_argument("--weights", default=None, help="The pruner's weights (default: match's).")
    parser.add_argument("--json")
    args = parser.parse_args()
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import torch

    from benchmarks.reproduce.targets import validation_collections
    from sfmcli import geometry, pipeline
    from sfmcli.batch import collect_images
    from sfmcli.datasets.pairs import read_pairs

    torch.set_num_threads(1)
    names = sorted(p.name for p in Path(args.photos).iterdir() if p.is_dir())
    firsts = [collect_images([Path(args.photos) / n])[0][0].path for n in names]
    half = len(firsts) // 2
    unrelated = [(firsts[i], firsts[i + half]) for i in range(min(args.unrelated, half))]
    base = pipeline.MatchConfig(weights=args.weights)
    pruner = pipeline.load_pruner(base, warm=True)
    report = {}
    for ratio in (float(r) for r in args.ratios.split(",")):
        config = dataclasses.replace(base, ratio=ratio)
        passed, stats = [], {"unrelated": [], "solved": []}
        for a, b in unrelated:
            res = pipeline.match_images(a, b, config, pruner=pruner)
            stats["unrelated"].append(support(res, f"{Path(a).parent.name}/{Path(a).name} "
                                                   f"{Path(b).parent.name}/{Path(b).name}"))
            if res.ok:
                passed.append((str(a), str(b), res.num_inliers))
        rows = {}
        for name in validation_collections():
            folder = Path(args.sets) / name
            solved = kept = total = 0
            lost = []
            for pair in read_pairs(folder / "pairs_with_gt.txt"):
                res = pipeline.match_images(folder / "images" / pair.name0, folder / "images" / pair.name1, config,
                                            K0=pair.K0, K1=pair.K1, pruner=pruner)
                total += 1
                if res.R is None:
                    continue
                R_gt, t_gt = pair.T_0to1[:3, :3], pair.T_0to1[:3, 3]
                # without t (no baseline) the rotation alone decides, and the pair counts as lost
                err = (geometry.rotation_angle(R_gt.T @ res.R) if res.t is None
                       else max(geometry.pose_error(R_gt, t_gt, res.R, res.t)))
                if err < 5.0:
                    solved += 1
                    stats["solved"].append(support(res, f"{name}/{pair.name0} {pair.name1}"))
                    kept += res.ok
                    if not res.ok:
                        lost.append(f"{pair.name0} {pair.name1}: {res.status}")
            rows[name] = {"pairs": total, "solved": solved, "kept": kept, "lost": lost}
        report[f"ratio {ratio:g}"] = {"unrelated_pairs": len(unrelated), "unrelated_ok": passed, "validation": rows,
                                      "support": stats}
        print(f"ratio {ratio:g}: unrelated pairs reported ok {len(passed)} of {len(unrelated)}")
        for a, b, n in passed:
            print(f"  ok: {Path(a).parent.name}/{Path(a).name} - {Path(b).parent.name}/{Path(b).name} ({n} inliers)")
        for name, row in rows.items():
            print(f"  {name}: {row['pairs']} pairs, solved {row['solved']}, kept by the verdict {row['kept']}")
            for line in row["lost"]:
                print(f"    lost {line}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
