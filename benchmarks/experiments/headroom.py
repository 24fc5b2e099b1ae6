"""Where the network loses the headroom: on the validation split with plain NN matches, the pairs the oracle solves
(PoseLib on the ground truth's inliers, < 5 deg) and the pipeline with the pruner on every pair does not. For each:
the precision and recall of the pruner's kept set against the ground-truth labels (2 px Sampson, as the oracle's),
its number of true inliers and their spread (the share of a 4 x 4 grid of each image they reach, the smaller of the
two), and whether PoseLib on exactly the kept true inliers would solve it. One seed, cached features, one thread.

    python -m benchmarks.experiments.headroom --sets data/val_images [--seed 0] [--json OUT]

The summary says which failure dominates: too few true inliers kept (recall), too many outliers kept (precision),
kept inliers bunched in one part of the image (spread), or a good kept set that the estimator still got wrong.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

SOLVED_DEG = 5.0


def pose_error_of(kp0, kp1, pair, seed: int) -> float:
    """Pose error (deg) of PoseLib on the correspondences kp0 <-> kp1 (pixels) of `pair`; 180 without a model."""
    from sfmcli import geometry

    if len(kp0) < 5:
        return 180.0
    E, mask = geometry.estimate_relative_pose(kp0, kp1, pair.K0, pair.K1, "poselib", 1.0, 0.9999, 10000, seed)
    if E is None or not mask.any():
        return 180.0
    x0, x1 = geometry.normalize_keypoints(kp0, pair.K0), geometry.normalize_keypoints(kp1, pair.K1)
    R, t, _ = geometry.recover_pose(E, x0, x1, mask)
    return max(geometry.pose_error(pair.T_0to1[:3, :3], pair.T_0to1[:3, 3], R, t))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json")
    args = parser.parse_args()
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import numpy as np
    import torch

    from benchmarks.reproduce.targets import validation_collections
    from sfmcli import geometry, pipeline
    from sfmcli.datasets.pairs import read_pairs
    from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache
    from sfmcli.evaluation.methods import oracle_inliers

    torch.set_num_threads(1)
    config = pipeline.MatchConfig(ratio=1.0, gate=False, seed=args.seed)
    cache = FeatureCache.for_config(DEFAULT_CACHE_DIR, config)
    pruner = pipeline.load_pruner(config, warm=True)
    rows = []

    def spread(kp: np.ndarray, size) -> float:
        cells = {tuple(c) for c in np.floor(kp / np.asarray(size, float) * 4).astype(int)}
        return len(cells) / 16.0

    for name in validation_collections():
        folder = Path(args.sets) / name
        for pair in read_pairs(folder / "pairs_with_gt.txt"):
            f0, f1 = cache.get(folder / "images" / pair.name0), cache.get(folder / "images" / pair.name1)
            R_gt, t_gt = pair.T_0to1[:3, :3], pair.T_0to1[:3, 3]
            res = pipeline.match_features(f0, f1, pair.K0, pair.K1, config, pruner=pruner)
            if res.prob is None:
                continue
            kp0, kp1 = res.keypoints0[res.matches[:, 0]], res.keypoints1[res.matches[:, 1]]
            truth = oracle_inliers(kp0, kp1, pair.K0, pair.K1, geometry.essential_from_pose(R_gt, t_gt))

            def solve(sel: np.ndarray, kp0=kp0, kp1=kp1, pair=pair) -> float:
                return pose_error_of(kp0[sel], kp1[sel], pair, args.seed)

            oracle_err = solve(truth)
            pipe_err = 180.0 if res.R is None or res.t is None else max(geometry.pose_error(R_gt, t_gt, res.R, res.t))
            if oracle_err >= SOLVED_DEG or pipe_err < SOLVED_DEG:
                continue
            kept = res.pruned
            tp = int((kept & truth).sum())
            rows.append({"collection": name, "pair": f"{pair.name0} {pair.name1}", "pipeline_err": pipe_err,
                         "matches": len(truth), "true": int(truth.sum()), "kept": int(kept.sum()), "kept_true": tp,
                         "precision": tp / max(int(kept.sum()), 1), "recall": tp / max(int(truth.sum()), 1),
                         "spread": min(spread(kp0[kept & truth], res.image_sizes[0]),
                                       spread(kp1[kept & truth], res.image_sizes[1])),
                         "kept_true_solves": solve(kept & truth) < SOLVED_DEG,
                         "model_from": res.model_from})
        print(name, len(rows), flush=True)
    print(f"\n{len(rows)} pairs the oracle solves and the pipeline (pruner on every pair, plain NN) does not\n")
    print("| collection | pair | true / matches | kept | precision | recall | spread | kept inliers solve | model |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['collection']} | {r['pair']} | {r['true']} / {r['matches']} | {r['kept']} | "
              f"{100 * r['precision']:.0f} % | {100 * r['recall']:.0f} % | {100 * r['spread']:.0f} % | "
              f"{'yes' if r['kept_true_solves'] else 'no'} | {r['model_from']} |")
    if rows:
        med = {k: float(np.median([r[k] for r in rows])) for k in ("precision", "recall", "spread", "kept_true")}
        print(f"\nmedians: precision {100 * med['precision']:.0f} %, recall {100 * med['recall']:.0f} %, spread "
              f"{100 * med['spread']:.0f} %, kept true inliers {med['kept_true']:.0f}; the kept true inliers alone "
              f"solve {sum(r['kept_true_solves'] for r in rows)} of {len(rows)}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
