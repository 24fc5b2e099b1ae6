"""How far the no-sampling path (`sfmamba+irls`) can go with its candidates: per validation collection, the
share of pairs under 5 deg (OANet's mAP@5) of the model `irls` chooses, of the best of its candidates chosen
with the ground truth (an oracle), and of the eight-point fit of the ground-truth inliers (the solver on clean
matches); with the share of ground-truth inliers among all matches, the kept ones and the 16 most probable.
Plain NN matches by default, cached features, deterministic (no seed).

    python -m benchmarks.experiments.irls_ceiling data/val_images [--ratio 1.0]

Ground-truth inliers: Sampson distance under the ground-truth E within GT_PX pixels.
"""

from __future__ import annotations

import argparse
from pathlib import Path

GT_PX = 3.0
SOLVED_DEG = 5.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sets", help="Folder of the validation collections (NAME/pairs_with_gt.txt, NAME/images).")
    parser.add_argument("--ratio", type=float, default=1.0)
    args = parser.parse_args()
    import numpy as np
    import torch

    from benchmarks.reproduce.targets import validation_collections
    from sfmcli import geometry, pipeline
    from sfmcli.datasets.pairs import read_pairs
    from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache
    from sfmcli.model.eight_point import project_to_essential, weighted_eight_point

    torch.set_num_threads(1)
    config = pipeline.MatchConfig(ratio=args.ratio, estimator="none")
    cache = FeatureCache.for_config(DEFAULT_CACHE_DIR, config)
    pruner = pipeline.load_pruner(config, warm=True)

    def error(E, x0n, x1n, thr, p) -> float:
        if E is None or not np.isfinite(E).all():
            return 180.0
        R, t, _ = geometry.recover_pose(E, x0n, x1n, geometry.accepts(E, x0n, x1n, thr))
        return 180.0 if R is None else max(geometry.pose_error(p.R, p.t, R, t))

    totals = np.zeros(3)
    count = 0
    for name in validation_collections():
        folder = Path(args.sets) / name
        rows = []
        for p in read_pairs(folder / "pairs_with_gt.txt"):
            f0, f1 = cache.get(folder / "images" / p.name0), cache.get(folder / "images" / p.name1)
            res = pipeline.match_features(f0, f1, p.K0, p.K1, config, pruner=pruner)
            if res.E is None:
                rows.append((180.0, 180.0, 180.0, 0.0, 0.0, 0.0))
                continue
            kp0, kp1 = res.keypoints0[res.matches[:, 0]], res.keypoints1[res.matches[:, 1]]
            x0n, x1n, N0, N1 = pipeline._normalise(res, kp0, kp1)
            candidates, a, b, thr = pipeline.irls_candidates(res, res.E, x0n, x1n, N0, N1)
            chosen = candidates[pipeline.irls_choice(res, candidates, a, b, thr)]
            E_gt = geometry.essential_from_pose(p.R, p.t / np.linalg.norm(p.t))
            gt = geometry.sampson_distance(x0n, x1n, E_gt) < (GT_PX * thr) ** 2
            clean = None
            if gt.sum() >= 8:
                x = torch.from_numpy(np.concatenate([x0n[gt], x1n[gt]], axis=1))[None]
                clean = project_to_essential(weighted_eight_point(x, torch.ones(1, int(gt.sum()),
                                                                                dtype=torch.float64)))[0].numpy()
            top = np.argsort(-res.prob, kind="stable")[:16]
            kept = res.pruned
            rows.append((error(chosen, x0n, x1n, thr, p), min(error(M, x0n, x1n, thr, p) for M in candidates),
                         error(clean, x0n, x1n, thr, p), gt.mean(), gt[kept].mean() if kept.any() else 0.0,
                         gt[top].mean()))
        r = np.array(rows)
        solved = (r[:, :3] < SOLVED_DEG).mean(0) * 100
        totals += solved * len(r)
        count += len(r)
        print(f"{name} ({len(r)} pairs): mAP@5 chosen {solved[0]:.1f}, best candidate {solved[1]:.1f}, eight-point "
              f"of the ground-truth inliers {solved[2]:.1f}; ground-truth inliers, median over pairs: all matches "
              f"{np.median(r[:, 3]) * 100:.0f} %, kept {np.median(r[:, 4]) * 100:.0f} %, 16 most probable "
              f"{np.median(r[:, 5]) * 100:.0f} %", flush=True)
    mean = totals / count
    print(f"validation ({count} pairs): mAP@5 chosen {mean[0]:.1f}, best candidate {mean[1]:.1f}, eight-point of "
          f"the ground-truth inliers {mean[2]:.1f}")


if __name__ == "__main__":
    main()
