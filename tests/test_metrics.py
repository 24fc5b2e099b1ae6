"""Benchmark metrics on hand-made error lists with exact answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sfmcli.evaluation import plot_curves, write_csv, write_json
from sfmcli.evaluation.metrics import (
    InlierCounts,
    accuracy_at,
    corner_error,
    inlier_counts,
    pose_auc,
    pose_map,
    precision_recall_f1,
)


def test_pose_auc_perfect_and_empty():
    assert pose_auc([0.0, 0.0, 0.0]) == pytest.approx([1.0, 1.0, 1.0])
    assert pose_auc([]) == [0.0, 0.0, 0.0]
    assert pose_auc([180.0, 180.0]) == pytest.approx([0.0, 0.0, 0.0])


def test_pose_auc_trapezoid_exact():
    # recall steps 0.25, 0.5 at errors 1 and 3; the rest fail. Area up to 5: 0.125 + 0.75 + 1.0 = 1.875.
    errors = [3.0, 180.0, 1.0, 180.0]
    assert pose_auc(errors, [5, 10]) == pytest.approx([1.875 / 5, 4.375 / 10])


def test_pose_map_oanet_histogram():
    errors = [1.0, 3.0, 7.0, 12.0, 180.0]
    assert pose_map(errors) == pytest.approx([0.4, 0.5, 0.65])
    # bins are half-open: an error of exactly 5 is not under 5 degrees
    assert pose_map([5.0], [5, 10]) == pytest.approx([0.0, 0.5])
    with pytest.raises(ValueError):
        pose_map(errors, [7])


def test_accuracy_at_counts_failures_as_wrong():
    assert accuracy_at([1.0, 3.0, math.inf, math.nan], [3, 10]) == pytest.approx([0.5, 0.5])


def test_corner_error():
    H_gt = np.array([[1.0, 0, 2.0], [0, 1.0, 0], [0, 0, 1.0]])
    assert corner_error(H_gt, np.eye(3), (640, 480)) == pytest.approx(2.0)
    assert corner_error(H_gt, H_gt, (640, 480)) == pytest.approx(0.0, abs=1e-9)
    assert corner_error(H_gt, None, (640, 480)) == math.inf


def test_precision_recall_f1_per_pair_means():
    pred = np.array([1, 1, 1, 1, 0, 0, 0, 0], bool)
    labels = np.array([1, 1, 1, 0, 1, 1, 1, 0], bool)
    first = inlier_counts(pred, labels)
    assert (first.tp, first.predicted, first.positives) == (3, 4, 6)
    p, r, f1 = precision_recall_f1([first, InlierCounts(tp=0, predicted=0, positives=2)])
    assert (p, r, f1) == pytest.approx((0.375, 0.25, 0.3))
    assert all(math.isnan(v) for v in precision_recall_f1([]))


def test_writers(tmp_path):
    write_json(tmp_path / "r.json", {"a": 1.5, "b": math.nan, "c": {"d": math.inf}})
    assert json.loads((tmp_path / "r.json").read_text()) == {"a": 1.5, "b": None, "c": {"d": None}}
    write_csv(tmp_path / "r.csv", ["m", "x"], [["ransac", 1.0]])
    assert (tmp_path / "r.csv").read_text().splitlines() == ["m,x", "ransac,1.0"]
    plot_curves(tmp_path / "p.png", [1, 2, 3], {"a": [10, 20, 30]}, "px", "%", "t")
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png", "r.csv", "r.json"]
