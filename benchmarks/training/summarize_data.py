"""The real-photo training data at a glance: per collection, photos, images registered by COLMAP's own pipeline
(and its camera mode), 3D points, split, labelled pairs and their median inlier ratios among all NN matches and
among those with ratio < 0.8; a markdown table for the model card.

    python -m benchmarks.training.summarize_data [--data data]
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("data"))
    args = parser.parse_args()
    summary = json.loads((args.data / "recon" / "summary.json").read_text())
    val = set(validation_collections())
    print("| collection | photos | registered (COLMAP) | camera mode | 3D points | split | pairs | inliers, plain NN "
          "| inliers, ratio 0.8 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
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
        print("| " + " | ".join(str(c) for c in cells) + " |")
    print(f"\n{totals['train']} training pairs, {totals['validation']} validation pairs")


if __name__ == "__main__":
    main()
