"""Where PoseLib's progressive sampling (PROSAC) on the pruner's ranking pays: the default pipeline (PROSAC on the
pruned and re-verified matches), the same with uniform samples (`prosac=False`), and every match ordered by the
pruner's probability in one PROSAC call, alone or with the default's competing classical fit. AUC@5/10/20 per
seed and estimation time per pair, on cached features, one thread.

    python -m benchmarks.experiments.prosac --pairs data/val_images/buddha/pairs_with_gt.txt --seeds 0,1,2
    python -m benchmarks.experiments.prosac --sets data/val_images --ratio 1.0

With --sets, every collection of benchmarks/training/validation_split.txt under that folder, pair-weighted.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

VARIANTS = ("default", "uniform", "every match", "every match + competitor")


def main() -> None:
    from benchmarks.pair_args import add_pair_args, load_pairs

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_pair_args(parser, 0.8)
    parser.add_argument("--sets", help="Folder of the validation collections (NAME/pairs_with_gt.txt).")
    parser.add_argument("--seeds", default="0,1,2")
    args = parser.parse_args()
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import numpy as np
    import torch

    from sfmcli import geometry, pipeline
    from sfmcli.datasets.pairs import read_pairs
    from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache
    from sfmcli.evaluation.metrics import pose_auc

    torch.set_num_threads(1)
    if args.sets:
        split = Path(__file__).parents[1] / "training" / "validation_split.txt"
        names = [line.split()[1] for line in split.read_text().splitlines() if line and not line.startswith("#")]
        jobs = [(read_pairs(Path(args.sets) / n / "pairs_with_gt.txt"), Path(args.sets) / n / "images")
                for n in names]
    else:
        jobs = [load_pairs(parser, args)]
    base = pipeline.MatchConfig(ratio=args.ratio, max_keypoints=args.max_keypoints, gate=False)  # the pruned path
    cache = FeatureCache.for_config(DEFAULT_CACHE_DIR, base)
    pruner = pipeline.load_pruner(base, warm=True)
    poselib = geometry._poselib()
    seeds = [int(s) for s in args.seeds.split(",")]
    errors = {(v, s): [] for v in VARIANTS for s in seeds}
    ms = dict.fromkeys(VARIANTS, 0.0)

    def prosac(res, seed: int, min_iters: int):
        """PoseLib on every match, best probability first, progressive sampling: (R, t, E) or None."""
        order = np.argsort(-res.prob, kind="stable")
        kp0 = res.keypoints0[res.matches[order, 0]]
        kp1 = res.keypoints1[res.matches[order, 1]]
        options = geometry._poselib_options("max_epipolar_error", base.threshold_px, base.confidence,
                                            base.max_iters, seed, min_iters, progressive=True)
        cams = geometry._poselib_camera(res.K0), geometry._poselib_camera(res.K1)
        pose, info = poselib.estimate_relative_pose(kp0, kp1, *cams, options)
        if not info["num_inliers"]:
            return None
        return pose.R, pose.t, geometry.essential_from_pose(pose.R, pose.t)

    def competitor(res, seed: int):
        """The default's classical fit (ratio <= rival_ratio, one-to-one) as (R, t, E) or None."""
        kp0, kp1 = res.keypoints0[res.matches[:, 0]], res.keypoints1[res.matches[:, 1]]
        every = np.flatnonzero(res.ratio <= base.rival_ratio + 1e-7)
        every = every[pipeline.one_to_one_matches(kp0[every], kp1[every], res.ratio[every])]
        if len(every) < pipeline.MIN_MATCHES:
            return None
        E, mask = geometry.estimate_relative_pose(kp0[every], kp1[every], res.K0, res.K1, base.estimator,
                                                  base.threshold_px, base.confidence, base.max_iters, seed,
                                                  pipeline.RIVAL_MIN_ITERS)
        if E is None or not mask.any():
            return None
        x0n, x1n = geometry.normalize_keypoints(kp0, res.K0), geometry.normalize_keypoints(kp1, res.K1)
        R, t, _ = geometry.recover_pose(E, x0n[every], x1n[every], mask)
        return R, t, E

    def error(T, model) -> float:
        return 180.0 if model is None or model[0] is None else max(geometry.pose_error(T[:3, :3], T[:3, 3],
                                                                                        model[0], model[1]))

    for pairs, images in jobs:
        for seed in seeds:
            for p in pairs:
                f0, f1 = cache.get(images / p.name0), cache.get(images / p.name1)
                T = p.T_0to1
                res = pipeline.match_features(f0, f1, p.K0, p.K1, dataclasses.replace(base, seed=seed),
                                              pruner=pruner)
                ms["default"] += res.timings_ms.get("estimation", 0.0)
                errors["default", seed].append(error(T, None if res.R is None else (res.R, res.t)))
                if res.prob is None or len(res.matches) < pipeline.MIN_MATCHES:
                    for v in VARIANTS[1:]:
                        errors[v, seed].append(180.0)
                    continue
                uniform = pipeline.match_features(f0, f1, p.K0, p.K1, dataclasses.replace(base, seed=seed,
                                                  prosac=False), pruner=pruner)
                ms["uniform"] += uniform.timings_ms.get("estimation", 0.0)
                errors["uniform", seed].append(error(T, None if uniform.R is None else (uniform.R, uniform.t)))
                start = time.perf_counter()
                pro = prosac(res, seed, pipeline.PRUNED_MIN_ITERS)
                ms["every match"] += (time.perf_counter() - start) * 1e3
                errors["every match", seed].append(error(T, pro))
                start = time.perf_counter()
                rival = competitor(res, seed)
                best = pro
                if rival is not None:
                    kp0, kp1 = res.keypoints0[res.matches[:, 0]], res.keypoints1[res.matches[:, 1]]
                    a, b = geometry.normalize_keypoints(kp0, res.K0), geometry.normalize_keypoints(kp1, res.K1)
                    thr = base.threshold_px / geometry.mean_focal(res.K0, res.K1)
                    w = res.prob.astype(np.float64)
                    if pro is None or (geometry.msac_score(rival[2], a, b, thr, weights=w)
                                       > geometry.msac_score(pro[2], a, b, thr, weights=w)):
                        best = rival
                ms["every match + competitor"] += (time.perf_counter() - start) * 1e3  # plus its PROSAC call
                errors["every match + competitor", seed].append(error(T, best))
    ms["every match + competitor"] += ms["every match"]
    runs = len(seeds) * sum(len(p) for p, _ in jobs)
    for v in VARIANTS:
        aucs = "; ".join(" / ".join(f"{x:.1f}" for x in np.asarray(pose_auc(errors[v, s])) * 100) for s in seeds)
        mean5 = np.mean([pose_auc(errors[v, s])[0] * 100 for s in seeds])
        print(f"ratio {args.ratio} {v}: AUC@5/10/20 per seed {aucs}; mean AUC@5 {mean5:.2f}; "
              f"estimation {ms[v] / runs:.1f} ms per pair", flush=True)


if __name__ == "__main__":
    main()
