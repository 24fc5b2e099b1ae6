"""Benchmark metrics on lists of per-pair errors (numpy only, no I/O).

Pose: `pose_auc` (SuperGlue's area under the recall-vs-error curve), `pose_map` (OANet's histogram mAP).
Homography: `corner_error` (mean distance of the four warped image corners, SuperPoint protocol) and
`accuracy_at` (fraction of pairs at or under each threshold). Inlier classification: `inlier_counts` per
pair and `precision_recall_f1` over pairs. All fractions are in [0, 1]; callers scale to percent.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from sfmcli.geometry import transfer_error

POSE_THRESHOLDS = (5, 10, 20)
HOMOGRAPHY_THRESHOLDS = (3, 5, 10)


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = POSE_THRESHOLDS) -> list[float]:
    """Area under the cumulative recall-vs-error curve up to each threshold T, divided by T (SuperGlue).

    `errors` (N,) in degrees (failures = 180 or inf). Returns one value in [0, 1] per threshold; an empty
    error list gives zeros.
    """
    errors = np.sort(np.asarray(errors, dtype=np.float64).ravel())
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(1, errors.size + 1) / errors.size
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last = int(np.searchsorted(errors, t))
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


def pose_map(errors: Sequence[float], thresholds: Sequence[int] = POSE_THRESHOLDS) -> list[float]:
    """OANet's mAP: for threshold T, the mean over bins t in {5, 10, ..., T} of the fraction with error < t.

    Computed exactly as OANet does (histogram over 5-degree bins [0,5), [5,10), ..., [25,30], cumulative
    sum, mean of the first T/5 entries). Thresholds must be multiples of 5 up to 30.
    """
    errors = np.asarray(errors, dtype=np.float64).ravel()
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    bins = np.arange(7) * 5.0
    hist, _ = np.histogram(errors, bins)
    acc = np.cumsum(hist.astype(np.float64) / errors.size)
    out = []
    for t in thresholds:
        if t % 5 or not 5 <= t <= 30:
            raise ValueError(f"OANet mAP thresholds are multiples of 5 in [5, 30], got {t}")
        out.append(float(np.mean(acc[: int(t) // 5])))
    return out


def accuracy_at(errors: Sequence[float], thresholds: Sequence[float]) -> list[float]:
    """Fraction of errors <= each threshold (failures as inf or nan never count)."""
    errors = np.asarray(errors, dtype=np.float64).ravel()
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    finite = np.where(np.isnan(errors), np.inf, errors)
    return [float(np.mean(finite <= t)) for t in thresholds]


def corner_error(H_gt: np.ndarray, H: np.ndarray | None, image_size: tuple[int, int]) -> float:
    """Mean distance in pixels between the four corners of image 0 (w, h) warped by H_gt and by H.

    Returns inf when there is no estimate or it sends a corner to infinity.
    """
    if H is None:
        return float("inf")
    w, h = image_size
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    target = cv2.perspectiveTransform(corners[None], np.asarray(H_gt, dtype=np.float64))[0]
    err = transfer_error(H, corners, target)
    return float(np.mean(err)) if np.all(np.isfinite(err)) else float("inf")


@dataclass
class InlierCounts:
    """Classification counts of one pair: `tp` predicted and true, `predicted` all predicted, `positives`
    all ground-truth inliers."""

    tp: int
    predicted: int
    positives: int


def inlier_counts(predicted: np.ndarray, labels: np.ndarray) -> InlierCounts:
    """Counts for one pair from the final inlier mask `predicted` (M,) bool and the GT `labels` (M,) bool."""
    predicted = np.asarray(predicted, dtype=bool).ravel()
    labels = np.asarray(labels, dtype=bool).ravel()
    if predicted.shape != labels.shape:
        raise ValueError(f"mask shapes differ: {predicted.shape} vs {labels.shape}")
    return InlierCounts(int(np.sum(predicted & labels)), int(predicted.sum()), int(labels.sum()))


def precision_recall_f1(counts: Sequence[InlierCounts]) -> tuple[float, float, float]:
    """Mean per-pair precision and recall, and F1 = 2PR/(P+R) of those means (OANet / CLNet convention).

    A pair with no prediction has precision 0; pairs with no ground-truth inlier are left out of the recall
    mean. Returns nan for all three when `counts` is empty.
    """
    if not counts:
        return float("nan"), float("nan"), float("nan")
    precision = float(np.mean([c.tp / c.predicted if c.predicted else 0.0 for c in counts]))
    recalls = [c.tp / c.positives for c in counts if c.positives]
    recall = float(np.mean(recalls)) if recalls else float("nan")
    if np.isnan(recall):
        return precision, recall, float("nan")
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, float(f1)

