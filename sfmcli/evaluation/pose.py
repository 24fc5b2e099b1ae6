"""Relative-pose benchmark: image pairs with ground truth (SuperGlue/LoFTR `pairs_with_gt.txt`) or an OANet
HDF5 dump of correspondences, evaluated for every method of `sfmcli.evaluation.methods`.

Per pair and method: pose error = max(rotation error, translation-direction error) in degrees (180 when no
pose is found), the wall time of the method, and inlier classification counts of the method's final inlier
mask against ground-truth labels (symmetric epipolar distance < 1e-4 in normalised coordinates under the
true essential matrix; an OANet dump's stored `ys`). `PoseReport.summary` turns these into AUC@5/10/20
(SuperGlue), mAP@5/10/20 (OANet), the median error and mean precision / recall / F1, in percent.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sfmcli import geometry
from sfmcli.datasets.pairs import PairGT, read_pairs
from sfmcli.errors import InputError
from sfmcli.evaluation.cache import FeatureCache
from sfmcli.evaluation.methods import Method, MethodRunner
from sfmcli.evaluation.metrics import (
    POSE_THRESHOLDS,
    InlierCounts,
    accuracy_at,
    inlier_counts,
    pose_auc,
    pose_map,
    precision_recall_f1,
)
from sfmcli.evaluation.parallel import map_pairs
from sfmcli.pipeline import MatchResult

LABEL_THRESHOLD = 1e-4  # squared symmetric epipolar distance, normalised coordinates (OANet / CLNet)
FAILURE_DEG = 180.0


@dataclass
class PoseOutcome:
    """One method on one pair: `err_R`, `err_t` in degrees, `status` of the run, `time_ms`, and inlier
    `counts` against the ground-truth labels."""

    pair: str
    err_R: float
    err_t: float
    status: str
    time_ms: float
    counts: InlierCounts | None = None

    @property
    def error(self) -> float:
        """max(rotation, translation) error in degrees (180 for a failure)."""
        return max(self.err_R, self.err_t)


@dataclass
class MethodReport:
    """Outcomes per method name (in the order the methods were given), each a list over the pairs; the parts
    shared by the pose and homography reports. Subclasses define `errors(name)` and `summary(name)`."""

    outcomes: dict[str, list] = field(default_factory=dict)

    @property
    def num_pairs(self) -> int:
        return max((len(v) for v in self.outcomes.values()), default=0)

    def timing(self, name: str) -> dict:
        """{"time_ms": mean per pair, "failures": pairs whose status is not ok} of method `name`."""
        outcomes = self.outcomes[name]
        return {"time_ms": float(np.mean([o.time_ms for o in outcomes])) if outcomes else 0.0,
                "failures": int(sum(o.status != "ok" for o in outcomes))}

    def to_json(self) -> dict:
        """{"pairs": n, "methods": {name: summary}}."""
        return {"pairs": self.num_pairs, "methods": {name: self.summary(name) for name in self.outcomes}}

    @classmethod
    def from_pairs(cls, methods: Sequence[Method], per_pair: Iterable[Sequence]) -> MethodReport:
        """The report of per-pair outcome lists, each in the order of `methods`."""
        report = cls({m.name: [] for m in methods})
        for outcomes in per_pair:
            for m, o in zip(methods, outcomes, strict=True):
                report.outcomes[m.name].append(o)
        return report

    def curves(self, xs: Sequence[float]) -> dict[str, list[float]]:
        """Percent of pairs with error <= x for each x of `xs`, per method."""
        return {name: [100 * v for v in accuracy_at(self.errors(name), xs)] for name in self.outcomes}


@dataclass
class PoseReport(MethodReport):
    """Pose outcomes (PoseOutcome) per method."""

    def errors(self, name: str) -> np.ndarray:
        """(P,) pose errors in degrees of method `name`."""
        return np.array([o.error for o in self.outcomes[name]], np.float64)

    def summary(self, name: str) -> dict[str, float]:
        """auc@T, map@T (T = 5, 10, 20), precision, recall, f1 in percent; median_err_deg; time_ms (mean)."""
        errors = self.errors(name)
        out: dict[str, float] = {}
        for t, v in zip(POSE_THRESHOLDS, pose_auc(errors), strict=True):
            out[f"auc@{t}"] = 100 * v
        for t, v in zip(POSE_THRESHOLDS, pose_map(errors), strict=True):
            out[f"map@{t}"] = 100 * v
        out["median_err_deg"] = float(np.median(errors)) if errors.size else float("nan")
        counts = [o.counts for o in self.outcomes[name] if o.counts is not None]
        p, r, f1 = precision_recall_f1(counts)
        out.update(precision=100 * p, recall=100 * r, f1=100 * f1)
        out.update(self.timing(name))
        return out

    def csv_rows(self) -> tuple[list[str], list[list]]:
        """Per-pair rows (header, rows): pair, method, err_R, err_t, error, status, time_ms, tp, predicted, gt."""
        header = ["pair", "method", "err_R_deg", "err_t_deg", "err_deg", "status", "time_ms", "tp",
                  "predicted_inliers", "gt_inliers"]
        rows = []
        for name, outcomes in self.outcomes.items():
            for o in outcomes:
                c = o.counts
                rows.append([o.pair, name, f"{o.err_R:.4f}", f"{o.err_t:.4f}", f"{o.error:.4f}", o.status,
                             f"{o.time_ms:.2f}", *(("", "", "") if c is None else (c.tp, c.predicted, c.positives))])
        return header, rows


def epipolar_labels(res: MatchResult, R_gt: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """Ground-truth inlier labels (M,) bool of a result's matches: squared symmetric epipolar distance under
    E = [t]x R below LABEL_THRESHOLD, in coordinates normalised by the result's K0, K1."""
    m = res.matches
    x0 = geometry.normalize_keypoints(res.keypoints0[m[:, 0]], res.K0)
    x1 = geometry.normalize_keypoints(res.keypoints1[m[:, 1]], res.K1)
    d = geometry.symmetric_epipolar_distance(x0, x1, geometry.essential_from_pose(R_gt, t_gt))
    return d < LABEL_THRESHOLD


def outcome(pair: str, res: MatchResult, R_gt: np.ndarray, t_gt: np.ndarray, labels: np.ndarray,
            time_ms: float) -> PoseOutcome:
    """Score one MatchResult against the ground-truth pose and labels (M,) bool of its matches."""
    if res.R is None or res.t is None:
        err_R = err_t = FAILURE_DEG
    else:
        err_R, err_t = geometry.pose_error(R_gt, t_gt, res.R, res.t)
    status = res.status if res.R is not None or res.status != "ok" else "no pose"
    return PoseOutcome(pair, err_R, err_t, status, time_ms, inlier_counts(res.inliers, labels))


def timed(fn: Callable[..., MatchResult], *args) -> tuple[MatchResult, float]:
    """(fn(*args), wall time in ms)."""
    start = time.perf_counter()
    res = fn(*args)
    return res, (time.perf_counter() - start) * 1000.0


def _image_pair(runner: MethodRunner, cache: FeatureCache, methods: Sequence[Method],
                task: tuple[PairGT, Path]) -> list[PoseOutcome]:
    """The outcomes of `methods` on one pair (PairGT, images folder). A forward that a network method reuses
    from an earlier one counts in its time too."""
    p, images = task
    feat0, feat1 = cache.get(images / p.name0), cache.get(images / p.name1)
    label = f"{p.name0} {p.name1}"
    out = []
    gt_E = geometry.essential_from_pose(p.R, p.t)
    for m in methods:
        res, ms = timed(runner.match, m, feat0, feat1, p.K0, p.K1, gt_E)
        out.append(outcome(label, res, p.R, p.t, epipolar_labels(res, p.R, p.t), ms + runner.reused_ms(m)))
    return out


def evaluate_pairs(pairs_file: str | os.PathLike | Sequence[PairGT], images: str | os.PathLike,
                   methods: Sequence[Method], runner: MethodRunner, cache: FeatureCache, limit: int | None = None,
                   on_pair: Callable[[], None] | None = None, workers: int | None = 1) -> PoseReport:
    """Evaluate `methods` on the (first `limit`) pairs of `pairs_file` (a path, or the PairGT list itself)
    whose images are in folder `images`, with `workers` processes (`parallel.map_pairs`; None: one per CPU).

    Every image is checked to exist before any work starts (InputError naming the first missing one).
    Features come from `cache`; rot0 / rot1 are ignored (SIFT is rotation invariant and the file's K and
    T_0to1 refer to the stored images). `on_pair()` is called after each pair.
    """
    images = Path(images)
    if not images.is_dir():
        raise InputError(f"--images is not a folder: {images}")
    if isinstance(pairs_file, (str, os.PathLike)):
        pairs: list[PairGT] = read_pairs(pairs_file, require_gt=True)[:limit]
    else:
        pairs, pairs_file = list(pairs_file)[:limit], "the pair list"
    for p in pairs:
        for name in (p.name0, p.name1):
            if not (images / name).is_file():
                raise InputError(f"image not found: {images / name} (listed in {pairs_file})")
    per_pair = map_pairs(_image_pair, [(p, images) for p in pairs], len(pairs), runner, cache, methods, workers,
                         on_pair)
    return PoseReport.from_pairs(methods, per_pair)


def count_h5_pairs(path: str | os.PathLike) -> int:
    """Number of pairs in an OANet-layout file (InputError if it is not one)."""
    from sfmcli.datasets.oanet_h5 import OANetH5

    return len(OANetH5(path))


def _h5_pair(runner: MethodRunner, cache: None, methods: Sequence[Method], task: tuple[int, dict]) -> list[PoseOutcome]:
    """The outcomes of `methods` on one correspondence set (index, item of an OANetH5)."""
    i, item = task
    labels = item["ys"] < LABEL_THRESHOLD
    out = []
    gt_E = geometry.essential_from_pose(item["R"], item["t"])
    for m in methods:
        changes = (item["angles"], item["log_scales"]) if "angles" in item else None
        res, ms = timed(runner.match_normalised, m, item["xs"], item["K0"], item["K1"], item["ratios"], gt_E,
                        changes)
        out.append(outcome(str(i), res, item["R"], item["t"], labels, ms + runner.reused_ms(m)))
    return out


def evaluate_h5(path: str | os.PathLike, methods: Sequence[Method], runner: MethodRunner,
                limit: int | None = None, on_pair: Callable[[], None] | None = None,
                workers: int | None = 1) -> PoseReport:
    """Evaluate `methods` on the correspondence sets of an OANet HDF5 dump (the first `limit` pairs), with
    `workers` processes (`parallel.map_pairs`; None: one per CPU).

    Correspondences xs are in normalised coordinates; labels are the stored ys < 1e-4; the stored ratio-test
    values are given to pruners trained with that side information. InputError when a robust estimator is
    requested but the file stores no focal lengths to convert the pixel threshold with.
    """
    from sfmcli.datasets.oanet_h5 import SIDE_GROUPS, OANetH5

    data = OANetH5(path)
    try:
        n = len(data) if limit is None else min(limit, len(data))
        if n and np.array_equal(data[0]["K0"], np.eye(3)) and any(m.estimator != "none" for m in methods):
            raise InputError(f"{path} stores no focal lengths (f1s/f2s, cx1s, ...): cannot convert "
                             "--threshold from pixels for the robust estimators")
        # a dump without keypoint orientations and sizes reads them as zeros: drop them, so that weights which
        # need them stop with an error instead of reading zeros
        drop = () if data.has_keypoint_geometry else SIDE_GROUPS
        items = ((i, {k: v for k, v in data[i].items() if k not in drop}) for i in range(n))
        per_pair = map_pairs(_h5_pair, items, n, runner, None, methods, workers, on_pair)
    finally:
        data.close()
    return PoseReport.from_pairs(methods, per_pair)
