"""The pruner's keep threshold (`sfmcli.pipeline.KEEP_PROB`: the matches with probability at least this, or verified,
go to the robust estimator) on the validation split: the pipeline with the pruner on every pair, AUC@5 / @10 means
over the seeds, per threshold and ratio. One forward per pair and ratio (cached features, one thread); every
threshold and seed reuses it.

    python -m benchmarks.experiments.keep_threshold --sets data/val_images [--weights W] [--ratios 1.0]
        [--thresholds 0.3,0.4,0.5,0.6] [--seeds 0,1,2] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path


class CachedPruner:
    """A pruner whose outputs are remembered per input, so that every threshold and seed sees one forward."""

    def __init__(self, pruner) -> None:
        self.pruner, self.cfg, self.memo = pruner, pruner.cfg, {}

    def predict(self, x, geometry: str = "essential", side=None):
        key = (x.tobytes(), geometry, None if side is None else side.tobytes())
        if key not in self.memo:
            self.memo[key] = self.pruner.predict(x, geometry=geometry, side=side)
        return self.memo[key]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", required=True)
    parser.add_argument("--weights", default=None)
    parser.add_argument("--ratios", default="1.0")
    parser.add_argument("--thresholds", default="0.3,0.4,0.5,0.6")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--json")
    args = parser.parse_args()
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import numpy as np
    import torch

    from benchmarks.reproduce.targets import validation_collections
    from sfmcli import geometry, pipeline
    from sfmcli.datasets.pairs import read_pairs
    from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache
    from sfmcli.evaluation.metrics import pose_auc

    torch.set_num_threads(1)
    base = pipeline.MatchConfig(gate=False, weights=args.weights)
    cache = FeatureCache.for_config(DEFAULT_CACHE_DIR, base)
    pruner = CachedPruner(pipeline.load_pruner(base, warm=True))
    thresholds = [float(t) for t in args.thresholds.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    errors: dict[tuple[float, float, int], list[float]] = {}
    for name in validation_collections():
        folder = Path(args.sets) / name
        for pair in read_pairs(folder / "pairs_with_gt.txt"):
            f0, f1 = cache.get(folder / "images" / pair.name0), cache.get(folder / "images" / pair.name1)
            R_gt, t_gt = pair.T_0to1[:3, :3], pair.T_0to1[:3, 3]
            for ratio in (float(r) for r in args.ratios.split(",")):
                for keep in thresholds:
                    pipeline.KEEP_PROB = keep
                    for seed in seeds:
                        config = dataclasses.replace(base, ratio=ratio, seed=seed)
                        res = pipeline.match_features(f0, f1, pair.K0, pair.K1, config, pruner=pruner)
                        err = (180.0 if res.R is None or res.t is None
                               else max(geometry.pose_error(R_gt, t_gt, res.R, res.t)))
                        errors.setdefault((ratio, keep, seed), []).append(err)
        print(name, flush=True)
    report = {}
    for ratio in sorted({k[0] for k in errors}):
        for keep in thresholds:
            aucs = np.array([100 * np.asarray(pose_auc(errors[(ratio, keep, s)], [5, 10])) for s in seeds])
            report[f"ratio {ratio:g}, keep {keep:g}"] = {"auc@5": aucs[:, 0].tolist(), "auc@10": aucs[:, 1].tolist()}
            print(f"ratio {ratio:g}, keep {keep:g}: AUC@5 {aucs[:, 0].mean():.2f} ("
                  + " / ".join(f"{a:.2f}" for a in aucs[:, 0]) + f"), AUC@10 {aucs[:, 1].mean():.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
