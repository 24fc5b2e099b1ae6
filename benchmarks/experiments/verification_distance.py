"""Which distance should the full-size verification use? Section III-A names the Sampson distance, III-F a
symmetric epipolar distance below 1e-4. This runs a pruner on OANet-layout pairs and verifies all
correspondences under the network's E with each distance at several thresholds, reporting precision / recall /
F-score against the labels (symmetric epipolar distance < 1e-4 under the ground truth) and the pose mAP of the
verified sets.

    python -m benchmarks.experiments.verification_distance data/val_real.h5 [--weights weights/full.pt] [--limit 100]

For one pair the symmetric distance is about 4x the Sampson one (d^2 (1/a + 1/b) against d^2 / (a + b) with
a ~ b), so Sampson at 2.5e-5 is the scale-matched counterpart of 1e-4.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from sfmcli import geometry
from sfmcli.datasets.oanet_h5 import OANetH5
from sfmcli.evaluation.metrics import inlier_counts, pose_map, precision_recall_f1
from sfmcli.model.eight_point import project_to_essential
from sfmcli.pruner import load_model

ROWS = (("symmetric", 1e-4), ("symmetric", 4e-4), ("sampson", 1e-5), ("sampson", 2.5e-5), ("sampson", 1e-4))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", help="OANet-layout HDF5 file(s), comma-separated.")
    parser.add_argument("--weights", default="weights/full.pt")
    parser.add_argument("--limit", type=int, default=100)
    args = parser.parse_args()
    model, _ = load_model(args.weights)
    model.eval()
    counts = {row: [] for row in ROWS}
    errors = {row: [] for row in ROWS}
    files = [OANetH5(p) for p in args.data.split(",")]
    items = [f[i] for f in files for i in range(len(f))][:args.limit]
    for item in items:
        with torch.no_grad():
            E = project_to_essential(model({"x": torch.from_numpy(item["xs"])[None]})["E"])[0].double().numpy()
        x0, x1 = item["xs"][:, :2].astype(np.float64), item["xs"][:, 2:].astype(np.float64)
        labels = item["ys"] < 1e-4
        distance = {"symmetric": geometry.symmetric_epipolar_distance(x0, x1, E),
                    "sampson": geometry.sampson_distance(x0, x1, E)}
        for kind, threshold in ROWS:
            verified = distance[kind] < threshold
            counts[(kind, threshold)].append(inlier_counts(verified, labels))
            err = 180.0
            if verified.sum() >= 5:
                R, t, _ = geometry.recover_pose(E, x0, x1, verified)
                err = max(geometry.pose_error(item["R"], item["t"], R, t))
            errors[(kind, threshold)].append(err)
    print(f"{len(items)} pairs, weights {args.weights}")
    print("| distance | threshold | precision | recall | F-score | mAP@5 / 10 / 20 |")
    print("| --- | --- | --- | --- | --- | --- |")
    for row in ROWS:
        p, r, f = precision_recall_f1(counts[row])
        maps = " / ".join(f"{100 * m:.1f}" for m in pose_map(errors[row], (5, 10, 20)))
        print(f"| {row[0]} | {row[1]:g} | {100 * p:.1f} | {100 * r:.1f} | {100 * f:.1f} | {maps} |")


if __name__ == "__main__":
    main()
