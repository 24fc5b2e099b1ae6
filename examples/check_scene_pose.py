"""Relative-pose check on a rendered scene: SIFT (2000 keypoints) + ratio test 0.8 + OpenCV MAGSAC++
(cv2.findEssentialMat with USAC_MAGSAC, 1 px threshold, on the scene's intrinsics), compared with the ground
truth of the scene's pairs_with_gt.txt.

Usage: python examples/check_scene_pose.py [SCENE_DIR]   (default: examples/scene)
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from sfmcli.datasets.pairs import read_pairs
from sfmcli.features import extract_sift, load_image
from sfmcli.geometry import pose_error
from sfmcli.matching import match_nn


def main(scene: Path) -> None:
    feats = {}
    errors = []
    print("pair                 matches inliers  err_R(deg) err_t(deg)")
    for pair in read_pairs(scene / "pairs_with_gt.txt"):
        for name in (pair.name0, pair.name1):
            if name not in feats:
                feats[name] = extract_sift(load_image(scene / "images" / name).image, 2000)
        f0, f1 = feats[pair.name0], feats[pair.name1]
        m = match_nn(f0.descriptors, f1.descriptors, ratio=0.8)
        pts = np.unique(np.concatenate([f0.keypoints[m.idx0], f1.keypoints[m.idx1]], 1), axis=0).astype(float)
        k0, k1 = pts[:, :2], pts[:, 2:]  # SIFT repeats keypoints with several orientations: drop duplicates
        E, mask = cv2.findEssentialMat(k0, k1, pair.K0, method=cv2.USAC_MAGSAC, prob=0.9999, threshold=1.0,
                                       maxIters=10000)
        _, R, t, _ = cv2.recoverPose(E[:3], k0, k1, pair.K0, mask=mask.copy())
        err_R, err_t = pose_error(pair.R, pair.t, R, t.ravel())
        errors.append(max(err_R, err_t))
        print(f"{pair.name0} {pair.name1}  {len(k0):7d} {int(mask.sum()):7d}  {err_R:10.2f} {err_t:10.2f}")
    print(f"max(err_R, err_t): median {np.median(errors):.2f} deg, worst {max(errors):.2f} deg")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "scene")
