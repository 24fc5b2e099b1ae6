"""Control for the pruner: the same two-view pipeline (robust estimate on a kept subset, re-verification,
competition with the model from all matches) with the network's kept set replaced by as many matches with the
lowest ratio-test values. If this control does as well as the network, the gain over the classical estimator
comes from the pipeline around the network, not from what the network learned.

    python -m benchmarks.reproduce.ratio_control --pairs pairs_with_gt.txt [--images DIR] --ratio 0.8
        --estimator gc-ransac
    python -m benchmarks.reproduce.ratio_control --cameras cameras.txt --min-gap 4 --ratio 1.0 --estimator magsac
        [--weights runs/x/best.pt] [--seed N] [--json out.json]

Prints AUC@5/10/20 of: the estimator alone, shipped pruner + estimator, ratio control + estimator (and writes
them to --json as {"pairs": n, "methods": {name: {"auc@5": ..., ...}}}, in percent).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from types import SimpleNamespace

import numpy as np

from benchmarks.pair_args import add_pair_args, load_pairs
from sfmcli import geometry
from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache
from sfmcli.evaluation.metrics import pose_auc
from sfmcli.io import atomic_write
from sfmcli.matching import match_nn
from sfmcli.pipeline import MatchConfig, keep_mask, match_features
from sfmcli.pruner import Pruner


class RatioPruner:
    """Stands in for a Pruner: keeps as many matches as `real` would, those with the lowest ratio values."""

    def __init__(self, real: Pruner):
        self.real, self.cfg, self.ratio = real, real.cfg, None

    def predict(self, x: np.ndarray, geometry: str, side=None):
        out = self.real.predict(x, geometry=geometry, side=side)
        k = keep_mask(np.asarray(out.prob).reshape(-1), np.asarray(out.verified, bool).reshape(-1)).sum()
        prob = np.zeros(len(x), np.float32)
        prob[np.argsort(self.ratio, kind="stable")[:k]] = 1.0
        return SimpleNamespace(prob=prob, verified=np.zeros(len(x), bool), model=None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_pair_args(parser, ratio=0.8)
    parser.add_argument("--estimator", default="gc-ransac")
    parser.add_argument("--weights", default=None, help="Pruner checkpoint (default: the shipped full.pt).")
    parser.add_argument("--seed", type=int, default=0, help="The estimators' seed, as pose-eval --seed.")
    parser.add_argument("--json", default=None, help="Write the AUCs here.")
    args = parser.parse_args()
    pairs, images = load_pairs(parser, args)
    cache = FeatureCache(DEFAULT_CACHE_DIR, args.max_keypoints)
    real = Pruner(args.weights, "cpu")
    control = RatioPruner(real)
    base = MatchConfig(max_keypoints=args.max_keypoints, ratio=args.ratio, estimator=args.estimator,
                       confidence=0.99999, seed=args.seed, gate=False)  # the pruner on every pair
    errors: dict[str, list[float]] = {"alone": [], "pruner": [], "ratio control": []}
    for p in pairs:
        f0, f1 = cache.get(images / p.name0), cache.get(images / p.name1)
        control.ratio = match_nn(f0.descriptors, f1.descriptors, ratio=args.ratio).ratio
        for name, pruner in (("alone", None), ("pruner", real), ("ratio control", control)):
            config = dataclasses.replace(base, prune=pruner is not None)
            res = match_features(f0, f1, p.K0, p.K1, config, pruner=pruner)
            errors[name].append(180.0 if res.R is None else max(geometry.pose_error(p.R, p.t, res.R, res.t)))
    print(f"{len(pairs)} pairs, ratio {args.ratio}, {args.estimator}: AUC@5/10/20")
    aucs = {name: [100 * a for a in pose_auc(errs)] for name, errs in errors.items()}
    for name, auc in aucs.items():
        print(f"  {name:14s} " + " / ".join(f"{a:.1f}" for a in auc))
    if args.json:
        methods = {name: dict(zip(("auc@5", "auc@10", "auc@20"), auc, strict=True)) for name, auc in aucs.items()}
        with atomic_write(args.json) as tmp:
            tmp.write_text(json.dumps({"pairs": len(pairs), "methods": methods}, indent=1))


if __name__ == "__main__":
    main()
