"""The real-photo training data at a glance: per collection, photos, images registered by COLMAP's own pipeline
(and its camera mode), 3D points, split, labelled pairs and their median inlier ratios among all NN matches and
among those with ratio < 0.8; a markdown table for the model card. With --check-labels, a check of each
collection's labels against the photos: PoseLib (1 px) on each pair's ratio-tested matches, and of the pairs where
that fit is confident (at least CONFIDENT inliers) the share whose pose is within 10 deg of the label's. A correct
reconstruction agrees on nearly all; a low share points at wrong cameras (or at repeated structure).

    python -m benchmarks.training.summarize_data [--data data] [--check-labels]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.reproduce.targets import validation_collections
from sfmcli.datasets.builders import INLIER_THRESHOLD
from sfmcli.datasets.oanet_h5 import OANetH5
from sfmcli.errors import InputError


def inlier_ratios(path: Path) -> tuple[int, float, float]:
    """(pairs, median inlier share among all matches, median among ratio < 0.8) of an OANet-layout file."""
    shares, ratio_shares = [], []
    with OANetH5(path) as ds:
        for i in range(len(ds)):
            pair = ds[i]
            inlier = pair["ys"] < INLIER_THRESHOLD
            shares.append(inlier.mean())
            tested = pair["ratios"] < 0.8
            if tested.any():
                ratio_shares.append(inlier[tested].mean())
    return len(shares), float(np.median(shares)), float(np.median(ratio_shares)) if ratio_shares else float("nan")


CONFIDENT = 50


def label_agreement(path: Path) -> tuple[int, float]:
    """(pairs with a confident classical fit, the share of them within 10 deg of the label) of an OANet file."""
    from sfmcli import geometry

    errors = []
    with OANetH5(path) as ds:
        for i in range(len(ds)):
            pair = ds[i]
            tested = pair["ratios"] < 0.8
            if tested.sum() < CONFIDENT:
                continue
            x = pair["xs"][tested]
            kp0 = x[:, :2] @ pair["K0"][:2, :2].T + pair["K0"][:2, 2]
            kp1 = x[:, 2:] @ pair["K1"][:2, :2].T + pair["K1"][:2, 2]
            E, mask = geometry.estimate_relative_pose(kp0, kp1, pair["K0"], pair["K1"], method="poselib")
            if E is None or mask.sum() < CONFIDENT:
                continue
            R, t, _ = geometry.recover_pose(E, x[:, :2], x[:, 2:], mask)
            errors.append(max(geometry.pose_error(pair["R"], pair["t"].reshape(3), R, t)))
    return len(errors), float(np.mean(np.asarray(errors) < 10.0)) if errors else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--check-labels", action="store_true", help="Also the labels' agreement with PoseLib.")
    args = parser.parse_args()
    summary = json.loads((args.data / "recon" / "summary.json").read_text())
    val = set(validation_collections())
    print("| collection | photos | registered (COLMAP) | camera mode | 3D points | split | pairs | inliers, plain NN "
          "| inliers, ratio 0.8 |" + (" confident fits within 10 deg of the label |" if args.check_labels else ""))
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if args.check_labels else ""))
    totals = {"train": 0, "validation": 0}
    for name, s in sorted(summary.items()):
        split = "validation" if name in val else "train"
        h5 = args.data / ("val_parts" if split == "validation" else "real") / f"{name}.h5"
        try:
            pairs, share, ratio_share = inlier_ratios(h5) if h5.is_file() else (0, float("nan"), float("nan"))
        except InputError:  # still being written (its writer holds the HDF5 lock)
            pairs, share, ratio_share = 0, float("nan"), float("nan")
        totals[split] += pairs
        cells = [name, s["images"], s["registered_images"], s.get("camera_mode", "per-image"), s["num_points3d"],
                 split, pairs, "-" if not pairs else f"{100 * share:.0f} %",
                 "-" if not pairs else f"{100 * ratio_share:.0f} %"]
        if args.check_labels:
            n, agree = label_agreement(h5) if pairs else (0, float("nan"))
            cells.append(f"{100 * agree:.0f} % of {n}" if n else "-")
        print("| " + " | ".join(str(c) for c in cells) + " |")
    print(f"\n{totals['train']} training pairs, {totals['validation']} validation pairs")


if __name__ == "__main__":
    main()
