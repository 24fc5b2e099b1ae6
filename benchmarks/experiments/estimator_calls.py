"""What each PoseLib call of the default pipeline buys: AUC@5/10/20, PoseLib calls and time per pair, and which
estimate won, for the default pipeline and variants without the competing classical fit, without re-verification,
or with the competitor at PoseLib's own 1000 minimum iterations, per seed, on cached features, one thread.

    python -m benchmarks.experiments.estimator_calls --pairs ../shared/data/fountain-P11/pairs_with_gt.txt
    python -m benchmarks.experiments.estimator_calls --pairs data/val_images/buddha/pairs_with_gt.txt --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import time

VARIANTS = {"default": {}, "competitor at 1000 iterations": {}, "no competitor": {"pruned_only": True},
            "no re-verification": {"reverify": False}, "pruned fit only": {"pruned_only": True, "reverify": False}}


def main() -> None:
    from benchmarks.pair_args import add_pair_args, load_pairs

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_pair_args(parser, 0.8)
    parser.add_argument("--seeds", default="0,1,2")
    args = parser.parse_args()
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import numpy as np
    import torch

    from sfmcli import geometry, pipeline
    from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache
    from sfmcli.evaluation.metrics import pose_auc

    torch.set_num_threads(1)
    pairs, images = load_pairs(parser, args)
    base = pipeline.MatchConfig(ratio=args.ratio, max_keypoints=args.max_keypoints, gate=False)  # the pruned path
    cache = FeatureCache.for_config(DEFAULT_CACHE_DIR, base)
    pruner = pipeline.load_pruner(base, warm=True)
    fit, variant = geometry.estimate_relative_pose, ["default"]
    calls: collections.Counter = collections.Counter()
    seconds: collections.Counter = collections.Counter()

    def timed_fit(*a):
        start = time.perf_counter()
        out = fit(*a)
        seconds[variant[0]] += time.perf_counter() - start
        calls[variant[0]] += 1
        return out

    geometry.estimate_relative_pose = timed_fit
    seeds = [int(s) for s in args.seeds.split(",")]
    rival = pipeline.RIVAL_MIN_ITERS
    errors = {(name, seed): [] for name in VARIANTS for seed in seeds}
    winners = {name: collections.Counter() for name in VARIANTS}
    for seed in seeds:
        for p in pairs:  # the variants in turns on every pair, so that a changing load hits all alike
            f0, f1 = cache.get(images / p.name0), cache.get(images / p.name1)
            T = p.T_0to1
            for name, overrides in VARIANTS.items():
                variant[0] = name
                pipeline.RIVAL_MIN_ITERS = None if name == "competitor at 1000 iterations" else rival  # None: PoseLib's
                res = pipeline.match_features(f0, f1, p.K0, p.K1, dataclasses.replace(base, seed=seed, **overrides),
                                              pruner=pruner)
                winners[name][res.model_from] += 1
                errors[name, seed].append(180.0 if res.R is None
                                          else max(geometry.pose_error(T[:3, :3], T[:3, 3], res.R, res.t)))
    pipeline.RIVAL_MIN_ITERS = rival
    runs = len(seeds) * len(pairs)
    for name in VARIANTS:
        aucs = "; ".join(" / ".join(f"{v:.1f}" for v in np.asarray(pose_auc(errors[name, s])) * 100) for s in seeds)
        print(f"{name}: AUC@5/10/20 per seed {aucs}; PoseLib {calls[name] / runs:.2f} calls, "
              f"{seconds[name] * 1e3 / runs:.1f} ms per pair; winners {dict(winners[name])}", flush=True)

if __name__ == "__main__":
    main()
