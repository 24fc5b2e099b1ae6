"""Image pairs with pseudo ground truth from a COLMAP model, for `pose-eval --pairs` and the benchmark scripts:
COLMAP's image undistorter writes pinhole images and cameras to OUT/images and OUT/sparse, and OUT/pairs_with_gt.txt
lists the pairs `sfmcli dataset from-model` would select (its defaults), with their intrinsics and relative poses.

    python -m benchmarks.training.pairs_from_model data/recon/sceaux_castle/sparse --images PHOTOS
        --out data/val_images/sceaux
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sfmcli.datasets.from_model import PairOptions, load_model, model_relative_pose, select_pairs
from sfmcli.datasets.pairs import PairGT, write_pairs

# COLMAP's pixel centres are at +0.5, this project's at integers
SHIFT = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])


def main() -> None:
    import pycolmap

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model")
    parser.add_argument("--images", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--max-pairs", type=int, default=None,
                        help="Keep at most this many pairs (a seeded random choice, in the selection's order).")
    parser.add_argument("--seed", type=int, default=0, help="Seed of the --max-pairs choice.")
    args = parser.parse_args()
    out = Path(args.out)
    rec = load_model(args.model)
    model_dir = out / "distorted"
    model_dir.mkdir(parents=True, exist_ok=True)
    rec.write(model_dir)
    pycolmap.undistort_images(out, model_dir, args.images)
    pinhole = pycolmap.Reconstruction(out / "sparse")
    ids = {im.name: im.image_id for im in pinhole.images.values()}
    pairs = []
    selected = select_pairs(rec, PairOptions())
    if args.max_pairs is not None and len(selected) > args.max_pairs:
        keep = np.sort(np.random.default_rng(args.seed).choice(len(selected), args.max_pairs, replace=False))
        selected = [selected[k] for k in keep]
    for p in selected:
        i, j = ids[p.name0], ids[p.name1]
        K0, K1 = (SHIFT @ pinhole.cameras[pinhole.images[k].camera_id].calibration_matrix() for k in (i, j))
        pairs.append(PairGT(p.name0, p.name1, K0=K0, K1=K1, T_0to1=model_relative_pose(pinhole, i, j)))
    write_pairs(out / "pairs_with_gt.txt", pairs)
    print(f"{len(pairs)} pairs -> {out / 'pairs_with_gt.txt'}, undistorted images in {out / 'images'}")


if __name__ == "__main__":
    main()
