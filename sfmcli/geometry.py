"""Two-view geometry: normalisation, epipolar errors, pose errors and robust estimation.

Everything is numpy float64. Robust estimation goes through OpenCV's USAC framework (MAGSAC++ =
``cv2.USAC_MAGSAC``, GC-RANSAC = ``cv2.USAC_ACCURATE``, plain ``cv2.RANSAC``; every call seeds OpenCV's RNG
first so that runs repeat) or through PoseLib (``"poselib"``: LO-RANSAC with non-linear refinement, seeded by
its ``RansacOptions``).

Conventions: ``x0`` are points in image 0, ``x1`` the corresponding points in image 1; ``E`` satisfies
``x1^T E x0 = 0`` for homogeneous normalised coordinates and ``(R, t)`` maps camera-0 coordinates to
camera-1 coordinates (``X1 = R X0 + t``), so ``E = [t]_x R``.
"""

from __future__ import annotations

import cv2
import numpy as np

from sfmcli.errors import InputError

OPENCV_FLAGS = {"magsac": cv2.USAC_MAGSAC, "gc-ransac": cv2.USAC_ACCURATE, "ransac": cv2.RANSAC}
POSELIB = "poselib"
METHODS = (*OPENCV_FLAGS, POSELIB)


def _method_flag(method: str) -> int:
    try:
        return OPENCV_FLAGS[method]
    except KeyError:
        raise ValueError(f"unknown robust estimator {method!r}; expected one of {sorted(METHODS)}") from None


def _poselib():
    """The poselib module (imported on first use); InputError when it is not installed. A Ctrl-C (or a stop
    signal turned into KeyboardInterrupt) during the extension's initialisation reaches here wrapped in poselib's
    own RuntimeError; it is raised again as the interrupt it was."""
    try:
        import poselib
    except Exception as exc:  # noqa: BLE001 - looking for the interrupt inside whatever the import raised
        cause: BaseException | None = exc
        while cause is not None:
            if isinstance(cause, KeyboardInterrupt):
                raise cause from None
            cause = cause.__cause__ or cause.__context__
        if isinstance(exc, ImportError):
            raise InputError("the poselib estimator needs PoseLib: pip install poselib") from None
        raise
    return poselib


def _poselib_options(threshold_key: str, threshold: float, confidence: float, max_iters: int,
                     seed: int, min_iters: int | None = None, progressive: bool = False) -> dict:
    """PoseLib RansacOptions with the OpenCV path's meaning: inlier threshold (`threshold_key` is
    max_epipolar_error or max_reproj_error), success probability, iteration limit (the minimum of iterations,
    `min_iters` or PoseLib's default 1000, is capped at it) and seed; with `progressive`, PROSAC sampling
    (samples drawn from the first correspondences first, so the input must be ordered best first); everything
    else at PoseLib's defaults."""
    options = _poselib().RansacOptions()
    minimum = options["min_iterations"] if min_iters is None else int(min_iters)
    options.update({threshold_key: float(threshold), "success_prob": float(confidence),
                    "max_iterations": int(max_iters), "min_iterations": min(int(max_iters), minimum),
                    "seed": int(seed), "progressive_sampling": bool(progressive)})
    return options


def _check_progressive(method: str, progressive: bool) -> None:
    if progressive and method != POSELIB:
        raise ValueError(f"progressive sampling is PoseLib's; {method!r} has none here")


def _poselib_camera(K: np.ndarray) -> dict:
    """A PoseLib (COLMAP-style) PINHOLE camera dict of intrinsics K (3,3)."""
    K = np.asarray(K, dtype=np.float64)
    return {"model": "PINHOLE", "width": 0, "height": 0, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}


def _shuffle_seed(method: str, seed: int) -> int:
    """The seed `_robust` shuffles and seeds OpenCV with: 0 for PoseLib, which takes `seed` in its options."""
    return 0 if method == POSELIB else seed


def mean_focal(K0: np.ndarray, K1: np.ndarray) -> float:
    """Mean of fx, fy of both cameras: the scale of a pixel threshold in normalised coordinates."""
    return float(np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]))


def _homogeneous(x: np.ndarray) -> np.ndarray:
    """(N,2) -> (N,3) with a column of ones."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
    return np.concatenate([x, np.ones((len(x), 1))], axis=1)


def _points(x: np.ndarray) -> np.ndarray:
    """Contiguous (N,2) float64 copy, the layout OpenCV expects."""
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 2))


def normalize_keypoints(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel keypoints (N,2) -> normalised camera coordinates (N,2), i.e. K^-1 [x, y, 1]^T."""
    xh = _homogeneous(kpts) @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    return xh[:, :2] / xh[:, 2:]


def image_size_K(image_size: tuple[int, int]) -> np.ndarray:
    """Pseudo-intrinsics (3,3) that normalise pixels by image size: centre (w/2, h/2), scale max(w,h)/2.

    ``normalize_keypoints(kpts, image_size_K((w, h)))`` maps the image into roughly [-1, 1]^2; it is how
    homography correspondences are normalised for the pruner (no camera model involved).
    """
    w, h = image_size
    s = max(w, h) / 2.0
    return np.array([[s, 0.0, w / 2.0], [0.0, s, h / 2.0], [0.0, 0.0, 1.0]])


def skew(t: np.ndarray) -> np.ndarray:
    """Cross-product matrix (3,3) of a 3-vector: skew(t) @ v == cross(t, v)."""
    x, y, z = np.asarray(t, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Essential matrix (3,3) E = [t]_x R of the relative pose (R (3,3), t (3,))."""
    return skew(t) @ np.asarray(R, dtype=np.float64)


def _epipolar_terms(x0: np.ndarray, x1: np.ndarray, E: np.ndarray):
    """Return (d = x1^T E x0 (N,), E x0 (N,3), E^T x1 (N,3)) for homogeneous normalised points."""
    x0h, x1h = _homogeneous(x0), _homogeneous(x1)
    E = np.asarray(E, dtype=np.float64)
    Ex0 = x0h @ E.T
    Etx1 = x1h @ E
    return np.sum(x1h * Ex0, axis=1), Ex0, Etx1


def symmetric_epipolar_distance(x0: np.ndarray, x1: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Squared symmetric epipolar distance (N,) of correspondences x0, x1 (N,2) under E (OANet's ys).

    d^2 * (1/((E x0)_1^2 + (E x0)_2^2) + 1/((E^T x1)_1^2 + (E^T x1)_2^2)), d = x1^T E x0.
    """
    d, Ex0, Etx1 = _epipolar_terms(x0, x1, E)
    eps = 1e-15
    n0 = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + eps
    n1 = Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2 + eps
    return d**2 * (1.0 / n0 + 1.0 / n1)


def sampson_distance(x0: np.ndarray, x1: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Squared Sampson error (N,) of x0, x1 (N,2) under E (or F with pixel coordinates).

    d^2 / ((E x0)_1^2 + (E x0)_2^2 + (E^T x1)_1^2 + (E^T x1)_2^2), d = x1^T E x0.
    """
    d, Ex0, Etx1 = _epipolar_terms(x0, x1, E)
    return d**2 / (Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2 + 1e-15)


def angle_error_R(R_gt: np.ndarray, R: np.ndarray) -> float:
    """Angle in degrees of the rotation R_gt^T R (0 when R == R_gt)."""
    cos = (np.trace(np.asarray(R_gt, dtype=np.float64).T @ np.asarray(R, dtype=np.float64)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def angle_error_t(t_gt: np.ndarray, t: np.ndarray) -> float:
    """Angle in degrees between translation directions, sign-invariant: min(err, 180 - err).

    0 when the ground-truth translation is zero (direction undefined), 90 when the estimate is zero.
    """
    t_gt = np.asarray(t_gt, dtype=np.float64).reshape(3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    n_gt, n = np.linalg.norm(t_gt), np.linalg.norm(t)
    if n_gt == 0.0:
        return 0.0
    if n == 0.0:
        return 90.0
    err = float(np.degrees(np.arccos(np.clip(np.dot(t_gt, t) / (n_gt * n), -1.0, 1.0))))
    return min(err, 180.0 - err)


def pose_error(R_gt: np.ndarray, t_gt: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees of an estimated pose against ground truth."""
    return angle_error_R(R_gt, R), angle_error_t(t_gt, t)


def _squared_residuals(M: np.ndarray, x0: np.ndarray, x1: np.ndarray, homography: bool) -> np.ndarray:
    """(N,) squared Sampson error for E and F, squared one-way transfer error for a homography (inf where
    a point maps to infinity)."""
    if homography:
        return np.nan_to_num(transfer_error(M, x0, x1) ** 2, nan=np.inf)
    return sampson_distance(x0, x1, M)


def accepts(M: np.ndarray, x0: np.ndarray, x1: np.ndarray, threshold: float, homography: bool = False) -> np.ndarray:
    """The estimators' inlier test (N,) bool: Sampson distance < threshold for E and F (threshold in the
    points' units), one-way transfer error < threshold for a homography."""
    return _squared_residuals(M, x0, x1, homography) < threshold**2


def msac_score(M: np.ndarray, x0: np.ndarray, x1: np.ndarray, threshold: float, homography: bool = False,
               weights: np.ndarray | None = None) -> float:
    """MSAC support of model M on x0, x1 (N,2): the sum of max(0, 1 - r^2 / threshold^2) over the residuals r
    of `accepts`, each term times weights (N,) when given, so a model counts its inliers by how well it fits
    them (and how much they are trusted)."""
    r2 = _squared_residuals(M, x0, x1, homography) / threshold**2
    support = np.clip(1.0 - r2, 0.0, None)
    return float(np.sum(support if weights is None else weights * support))


def _robust(x0: np.ndarray, x1: np.ndarray, min_points: int, seed: int, solve,
            inliers_of) -> tuple[np.ndarray | None, np.ndarray]:
    """Shared driver of the robust estimators on correspondences x0, x1 (N,2).

    Identical correspondences are collapsed first (see `_unique`). `solve(a, b) -> (models (3k,3) | None,
    mask)` runs with OpenCV's RNG seeded to `seed`; OpenCV's USAC estimators draw their samples from a fixed
    internal state instead, so a non-zero `seed` also shuffles their input (PoseLib's solvers take their seed in
    their options and get `seed` 0 here). OpenCV 5's RANSAC 5-point solver
    raises on samples in which two matches share a keypoint (many-to-one NN matches make that near-certain);
    it is then rerun on
    a one-to-one subset and every match is labelled with `inliers_of(M, x0, x1) -> (N,) bool`, which also
    picks the best of several stacked models. Returns (model (3,3) or None, inlier mask (N,) bool).
    """
    n = len(x0)
    x0, x1 = _points(x0), _points(x1)
    first, slot = _unique(x0, x1)
    x0u, x1u = x0[first], x1[first]
    models = mask = None
    for sel in (np.arange(len(first)), one_to_one(x0u, x1u)):
        if len(sel) < min_points:
            break
        if seed:
            sel = sel[np.random.default_rng(seed).permutation(len(sel))]
        cv2.setRNGSeed(int(seed))
        try:
            models, mask = solve(x0u[sel], x1u[sel])
        except cv2.error:
            continue
        break
    if models is None or mask is None or models.shape[0] < 3 or models.shape[0] % 3:
        return None, _empty_mask(n)
    models = models.astype(np.float64)
    if models.shape[0] == 3 and len(sel) == len(first):
        unique_mask = np.zeros(len(first), bool)
        unique_mask[sel] = mask.ravel() > 0
        return models, unique_mask[slot]
    candidates = [models[3 * i: 3 * i + 3] for i in range(len(models) // 3)]
    masks = [inliers_of(M, x0u, x1u) for M in candidates]
    k = int(np.argmax([m.sum() for m in masks]))
    return candidates[k], masks[k][slot]


def one_to_one(x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Indices (K,) of the rows of x0, x1 (N,2) whose point is the first occurrence in both images (SIFT repeats
    a location once per dominant orientation, so NN matches are often many-to-one)."""
    _, first1 = np.unique(x1, axis=0, return_index=True)
    keep = np.zeros(len(x0), bool)
    keep[first1] = True
    _, first0 = np.unique(x0, axis=0, return_index=True)
    keep0 = np.zeros(len(x0), bool)
    keep0[first0] = True
    return np.flatnonzero(keep & keep0)


def _empty_mask(n: int) -> np.ndarray:
    return np.zeros(n, dtype=bool)


def _unique(x0: np.ndarray, x1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first index of each distinct correspondence (U,), inverse (N,) mapping every row to its slot in U).

    SIFT repeats a keypoint for each dominant orientation, so identical correspondences are common; they
    add no information and make minimal samples degenerate (OpenCV's 5-point solver then raises).
    """
    _, first, inverse = np.unique(np.concatenate([x0, x1], axis=1), axis=0, return_index=True,
                                  return_inverse=True)
    order = np.argsort(first)
    slot = np.empty_like(order)
    slot[order] = np.arange(len(order))
    return first[order], slot[inverse.ravel()]


def estimate_essential(x0n: np.ndarray, x1n: np.ndarray, method: str = "magsac", threshold: float = 1e-3,
                       confidence: float = 0.9999, max_iters: int = 10000,
                       seed: int = 0) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust essential matrix from normalised correspondences x0n, x1n (N,2) (cv2.findEssentialMat, K = I).

    `threshold` is in normalised units (pixels / focal). Returns (E (3,3) or None, inlier mask (N,) bool);
    duplicates of a correspondence share its label. When OpenCV returns several stacked solutions, the one
    with most Sampson inliers is kept. PoseLib works on pixels and intrinsics: see `estimate_relative_pose`.
    """
    if method == POSELIB:
        raise ValueError("the poselib estimator needs pixels and intrinsics: use estimate_relative_pose")
    flag = _method_flag(method)

    # OpenCV's USAC estimators misbehave with K = I and a threshold of ~1e-3 (on the example scene MAGSAC++'s
    # median pose error is 1.1 deg against 0.27 at pixel scale), so the points are scaled to a virtual camera
    # K = diag(s, s, 1) with s = 1 / threshold, which makes the threshold 1 and leaves E unchanged.
    scale = 1.0 / threshold
    K = np.diag([scale, scale, 1.0])

    def solve(a: np.ndarray, b: np.ndarray):
        return cv2.findEssentialMat(a * scale, b * scale, K, method=flag, prob=confidence, threshold=1.0,
                                    maxIters=max_iters)

    return _robust(x0n, x1n, 5, seed, solve, lambda M, a, b: accepts(M, a, b, threshold))


def estimate_relative_pose(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                           method: str = "magsac", threshold_px: float = 1.0, confidence: float = 0.9999,
                           max_iters: int = 10000, seed: int = 0,
                           min_iters: int | None = None,
                           progressive: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust essential matrix from pixel correspondences kp0, kp1 (N,2) of cameras K0, K1 (3,3).

    E is in normalised coordinates (x1n^T E x0n = 0); the inlier threshold is a Sampson distance in pixels.
    OpenCV methods run `estimate_essential` on the normalised points with the threshold divided by
    `mean_focal`; "poselib" runs poselib.estimate_relative_pose with K0, K1 as PINHOLE cameras and
    max_epipolar_error = threshold_px, and E = [t]_x R of the pose (R, t) it returns, refined on its inliers
    (PoseLib's pose maps camera 0 to camera 1, X1 = R X0 + t, as here). `min_iters`: PoseLib's minimum number
    of iterations (None: its default; OpenCV has none). `progressive`: PoseLib's PROSAC on the correspondences
    in their given order, best first (PoseLib only). Returns (E or None, mask (N,) bool).
    """
    x0n, x1n = normalize_keypoints(kp0, K0), normalize_keypoints(kp1, K1)
    threshold = threshold_px / mean_focal(K0, K1)
    _check_progressive(method, progressive)
    if method != POSELIB:
        return estimate_essential(x0n, x1n, method, threshold, confidence, max_iters, seed)
    poselib = _poselib()
    cameras = _poselib_camera(K0), _poselib_camera(K1)
    options = _poselib_options("max_epipolar_error", threshold_px, confidence, max_iters, seed, min_iters,
                               progressive)

    def solve(a: np.ndarray, b: np.ndarray):
        pose, info = poselib.estimate_relative_pose(a, b, *cameras, options)
        model = essential_from_pose(pose.R, pose.t) if info["num_inliers"] else None
        return model, np.asarray(info["inliers"], np.uint8)

    def inliers_of(M: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return accepts(M, normalize_keypoints(a, K0), normalize_keypoints(b, K1), threshold)

    return _robust(kp0, kp1, 5, _shuffle_seed(method, seed), solve, inliers_of)


def _poselib_solver(estimate, threshold_key: str, threshold_px: float, confidence: float, max_iters: int,
                    seed: int, min_iters: int | None = None, progressive: bool = False):
    """`solve(a, b) -> (model (3,3) | None, mask)` for `_robust` from poselib.estimate_fundamental or
    estimate_homography (`estimate`), with the threshold under `threshold_key`."""
    options = _poselib_options(threshold_key, threshold_px, confidence, max_iters, seed, min_iters, progressive)

    def solve(a: np.ndarray, b: np.ndarray):
        model, info = estimate(a, b, options)
        return (np.asarray(model) if info["num_inliers"] else None), np.asarray(info["inliers"], np.uint8)

    return solve


def recover_pose(E: np.ndarray, x0n: np.ndarray, x1n: np.ndarray,
                 mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decompose E with a chirality check (cv2.recoverPose) on normalised points x0n, x1n (N,2).

    `mask` (N,) bool selects the points used (all when None). Returns (R (3,3), t (3,) unit, mask (N,) bool
    of the points in front of both cameras).
    """
    x0n, x1n = _points(x0n), _points(x1n)
    m = np.ones(len(x0n), np.uint8) if mask is None else np.asarray(mask).astype(np.uint8)
    _, R, t, out = cv2.recoverPose(np.asarray(E, dtype=np.float64), x0n, x1n, np.eye(3),
                                   mask=m.reshape(-1, 1).copy())
    return R.astype(np.float64), t.astype(np.float64).ravel(), out.ravel() > 0


def refine_essential(E: np.ndarray, x0n: np.ndarray, x1n: np.ndarray, threshold: float) -> np.ndarray:
    """E (3,3) refined without sampling: PoseLib's Levenberg-Marquardt on the Sampson error of the normalised
    correspondences x0n, x1n (N,2) with a Cauchy loss of scale `threshold` (normalised units), from E's pose
    (`recover_pose` on the points E accepts, or on all when fewer than 5). Returns [t]_x R of the refined pose."""
    poselib = _poselib()
    mask = accepts(E, x0n, x1n, threshold)
    R, t, _ = recover_pose(E, x0n, x1n, mask if mask.sum() >= 5 else None)
    pose = poselib.CameraPose()
    pose.R, pose.t = R, t
    camera = _poselib_camera(np.eye(3))
    pose, _ = poselib.refine_relative_pose(_points(x0n), _points(x1n), pose, camera, camera,
                                           {"loss_type": "CAUCHY", "loss_scale": float(threshold),
                                            "max_iterations": 50})
    return essential_from_pose(pose.R, pose.t)


def _pixel_model(kp0: np.ndarray, kp1: np.ndarray, method: str, threshold_px: float, confidence: float,
                 max_iters: int, seed: int, homography: bool,
                 min_iters: int | None = None, progressive: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """The robust F (or H with `homography`) of pixel correspondences through PoseLib (at least `min_iters`
    iterations, None: its default; PROSAC with `progressive`) or OpenCV's USAC."""
    _check_progressive(method, progressive)
    if method == POSELIB:
        estimate = _poselib().estimate_homography if homography else _poselib().estimate_fundamental
        solve = _poselib_solver(estimate, "max_reproj_error" if homography else "max_epipolar_error", threshold_px,
                                confidence, max_iters, seed, min_iters, progressive)
    else:
        flag = _method_flag(method)

        def solve(a: np.ndarray, b: np.ndarray):
            if homography:
                return cv2.findHomography(a, b, flag, threshold_px, maxIters=max_iters, confidence=confidence)
            return cv2.findFundamentalMat(a, b, flag, threshold_px, confidence, max_iters)

    return _robust(kp0, kp1, 4 if homography else 8, _shuffle_seed(method, seed), solve,
                   lambda M, a, b: accepts(M, a, b, threshold_px, homography))


def estimate_fundamental(kp0: np.ndarray, kp1: np.ndarray, method: str = "magsac", threshold_px: float = 1.0,
                         confidence: float = 0.9999, max_iters: int = 10000, seed: int = 0,
                         min_iters: int | None = None,
                         progressive: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust fundamental matrix from pixel correspondences kp0, kp1 (N,2): (F (3,3) or None, mask (N,)).
    "poselib" runs poselib.estimate_fundamental (max_epipolar_error = threshold_px, at least `min_iters`
    iterations; PROSAC in the given order with `progressive`)."""
    return _pixel_model(kp0, kp1, method, threshold_px, confidence, max_iters, seed, False, min_iters, progressive)


def estimate_homography(kp0: np.ndarray, kp1: np.ndarray, method: str = "magsac", threshold_px: float = 1.0,
                        confidence: float = 0.9999, max_iters: int = 10000, seed: int = 0,
                        min_iters: int | None = None,
                        progressive: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust homography H (3,3) mapping kp0 to kp1 (N,2 pixels), scaled to H[2,2] = 1: (H or None, mask).
    "poselib" runs poselib.estimate_homography (max_reproj_error = threshold_px, at least `min_iters`
    iterations; PROSAC in the given order with `progressive`)."""
    H, mask = _pixel_model(kp0, kp1, method, threshold_px, confidence, max_iters, seed, True, min_iters,
                           progressive)
    if H is None or abs(H[2, 2]) < 1e-12:
        return None, _empty_mask(len(kp0))
    return H / H[2, 2], mask


def transfer_error(H: np.ndarray, kp0: np.ndarray, kp1: np.ndarray) -> np.ndarray:
    """One-way reprojection error (N,) in pixels: ||kp1 - H(kp0)||."""
    xh = _homogeneous(kp0) @ np.asarray(H, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = xh[:, :2] / xh[:, 2:]
    return np.linalg.norm(proj - np.asarray(kp1, dtype=np.float64).reshape(-1, 2), axis=1)


def rotation_angle(R: np.ndarray) -> float:
    """Rotation angle in degrees of R (3,3) (its axis-angle magnitude)."""
    return angle_error_R(np.eye(3), R)
