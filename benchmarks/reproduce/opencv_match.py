"""The classical two-view pipeline with OpenCV alone: the reference that `benchmarks/reproduce/match_latency.py` times
`sfmcli match` against.

SIFT (2000 strongest keypoints), nearest neighbours with Lowe's ratio test (0.8), MAGSAC++ essential matrix at
pixel scale (normalised points times the mean focal length, threshold 1 px), recoverPose. Intrinsics: the
prior `sfmcli match` uses without --K or EXIF (focal 1.2 x the longer side, principal point at the centre).

    python -m benchmarks.reproduce.opencv_match IMG1 IMG2
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

MAX_KEYPOINTS = 2000
RATIO = 0.8
THRESHOLD_PX = 1.0


def prior_K(image: np.ndarray) -> np.ndarray:
    """Focal 1.2 x the longer side, principal point at the image centre."""
    h, w = image.shape[:2]
    f = 1.2 * max(w, h)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])


def features(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,2) keypoints and (N,128) descriptors of the MAX_KEYPOINTS strongest SIFT responses."""
    kps, desc = cv2.SIFT_create(nfeatures=MAX_KEYPOINTS).detectAndCompute(image, None)
    return np.array([k.pt for k in kps], np.float64).reshape(-1, 2), desc


def ratio_matches(desc0: np.ndarray, desc1: np.ndarray) -> np.ndarray:
    """(M,2) indices of the nearest neighbours that pass the ratio test."""
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc0, desc1, k=2)
    return np.array([(m.queryIdx, m.trainIdx) for m, n in (p for p in knn if len(p) == 2)
                     if m.distance <= RATIO * n.distance], np.int64).reshape(-1, 2)


def relative_pose(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray):
    """(R, t, inlier count) from matched pixels kp0[i] <-> kp1[i]; None when MAGSAC++ finds no model."""
    x0 = cv2.undistortPoints(kp0[:, None], K0, None)[:, 0]
    x1 = cv2.undistortPoints(kp1[:, None], K1, None)[:, 0]
    f = (K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1]) / 4
    E, mask = cv2.findEssentialMat(x0 * f, x1 * f, np.diag([f, f, 1.0]), method=cv2.USAC_MAGSAC, prob=0.9999,
                                   threshold=THRESHOLD_PX)
    if E is None or E.shape != (3, 3):
        return None
    n, R, t, _ = cv2.recoverPose(E, x0, x1, np.eye(3), mask=mask)
    return R, t.ravel(), n


def main(path0: str, path1: str) -> int:
    images = [cv2.imread(p, cv2.IMREAD_GRAYSCALE) for p in (path0, path1)]
    if any(im is None for im in images):
        print("Error: cannot read the images", file=sys.stderr)
        return 2
    (kp0, desc0), (kp1, desc1) = (features(im) for im in images)
    m = ratio_matches(desc0, desc1)
    pose = relative_pose(kp0[m[:, 0]], kp1[m[:, 1]], *(prior_K(im) for im in images)) if len(m) >= 8 else None
    if pose is None:
        print(f"{len(kp0)} / {len(kp1)} keypoints, {len(m)} matches, no pose")
        return 1
    R, t, n = pose
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    print(f"{len(kp0)} / {len(kp1)} keypoints, {len(m)} matches, {n} inliers, rotation {angle:.2f} deg, "
          f"t = [{t[0]:+.3f}, {t[1]:+.3f}, {t[2]:+.3f}]")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print("Error: usage: python -m benchmarks.reproduce.opencv_match IMG1 IMG2", file=sys.stderr)
        sys.exit(2)
    sys.exit(main(*sys.argv[1:]))
