"""How clean must the weighted eight-point algorithm's input be? The network-alone setting ("without RANSAC":
the weighted eight-point estimate and full-size verification) can only beat RANSAC if the weight the network
gives to outliers is almost nil. This measures that requirement on real pairs with ground truth.

    python -m benchmarks.experiments.eight_point_sensitivity --pairs pairs_with_gt.txt [--images DIR] [--ratio 1.0]
    python -m benchmarks.experiments.eight_point_sensitivity --cameras cameras.txt --min-gap 4

Every row solves the same weighted eight-point problem (`sfmcli.model.eight_point`) on all plain
nearest-neighbour matches with 0/1 (or the network's) weights, then recovers the pose on the matches verified
under that E (symmetric epipolar distance < 1e-4, as the network's full-size verification). Rows:
    ground-truth inliers          the labels themselves (an oracle)
    + p% outliers                 the oracle set plus random outliers making up p% of it
    lowest-ratio k                the k matches with the lowest ratio-test values
    network                       the shipped pruner's own weighted eight-point (`sfmamba` in pose-eval)
Printed per row: mean share of inliers in the set (by weight), mAP@5/10/20 and the median pose error.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from benchmarks.pair_args import add_pair_args, load_pairs
from sfmcli import geometry
from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache
from sfmcli.evaluation.metrics import pose_map
from sfmcli.matching import match_nn
from sfmcli.model.eight_point import project_to_essential, weighted_eight_point
from sfmcli.pruner import Pruner

VERIFY = 1e-4
OUTLIER_SHARES = (0.01, 0.02, 0.05)
RATIO_SETS = (500, 300)


def pose_from_E(E: np.ndarray, x0: np.ndarray, x1: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> float:
    """max(rotation, translation) error (deg) of E's pose, recovered on the matches verified under E."""
    if not np.isfinite(E).all():
        return 180.0
    verified = geometry.symmetric_epipolar_distance(x0, x1, E) < VERIFY
    if verified.sum() < 5:
        return 180.0
    R, t, _ = geometry.recover_pose(E, x0, x1, verified)
    return max(geometry.pose_error(R_gt, t_gt, R, t))


def eight_point(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The network's weighted eight-point (projected to an essential matrix) on x (N, 4) with weights w (N,)."""
    xt = torch.as_tensor(x, dtype=torch.float32)[None]
    E = project_to_essential(weighted_eight_point(xt, torch.as_tensor(w, dtype=torch.float32)[None]))
    return E[0].double().numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_pair_args(parser, ratio=1.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    pairs, images = load_pairs(parser, args)
    cache = FeatureCache(DEFAULT_CACHE_DIR, args.max_keypoints)
    pruner = Pruner(None, "cpu")
    rng = np.random.default_rng(args.seed)
    rows: dict[str, tuple[list[float], list[float]]] = {}

    def record(name: str, E: np.ndarray, w: np.ndarray, labels: np.ndarray, p) -> None:
        errors, clean = rows.setdefault(name, ([], []))
        errors.append(pose_from_E(E, x[:, :2], x[:, 2:], p.R, p.t))
        clean.append(float((w * labels).sum() / max(w.sum(), 1e-12)))

    for p in pairs:
        f0, f1 = cache.get(images / p.name0), cache.get(images / p.name1)
        m = match_nn(f0.descriptors, f1.descriptors, ratio=args.ratio)
        x = np.concatenate([geometry.normalize_keypoints(f0.keypoints[m.idx0], p.K0),
                            geometry.normalize_keypoints(f1.keypoints[m.idx1], p.K1)], 1)
        labels = geometry.symmetric_epipolar_distance(x[:, :2], x[:, 2:],
                                                      geometry.essential_from_pose(p.R, p.t)) < VERIFY
        w = labels.astype(np.float64)
        record("ground-truth inliers", eight_point(x, w), w, labels, p)
        outliers = np.flatnonzero(~labels)
        for share in OUTLIER_SHARES:
            w = labels.astype(np.float64)
            count = min(len(outliers), int(round(share * labels.sum() / (1 - share))))
            w[rng.choice(outliers, count, replace=False)] = 1.0
            record(f"+ {100 * share:g}% outliers", eight_point(x, w), w, labels, p)
        order = np.argsort(m.ratio, kind="stable")
        for k in RATIO_SETS:
            w = np.zeros(len(x))
            w[order[:k]] = 1.0
            record(f"lowest-ratio {k}", eight_point(x, w), w, labels, p)
        out = pruner.predict(x)
        prob = out.prob.astype(np.float64)  # the kept set's weights relu(tanh(logit)), from p = sigmoid(logit)
        w = np.where(out.kept, np.maximum(0.0, (2 * prob - 1) / (prob ** 2 + (1 - prob) ** 2)), 0.0)
        record("network", out.model if out.model is not None else np.full((3, 3), np.nan), w, labels, p)
    print(f"{len(pairs)} pairs, ratio {args.ratio}, {args.max_keypoints} keypoints; weighted eight-point, pose on "
          "the matches verified under E")
    print(f"  {'set':24s} {'inliers %':>9s}  mAP@5 / 10 / 20   median deg")
    for name, (errors, clean) in rows.items():
        maps = " / ".join(f"{100 * v:.1f}" for v in pose_map(errors))
        print(f"  {name:24s} {100 * np.mean(clean):9.1f}  {maps:16s} {np.median(errors):8.2f}")


if __name__ == "__main__":
    main()
