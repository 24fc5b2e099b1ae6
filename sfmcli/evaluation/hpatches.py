"""HPatches homography benchmark (SuperPoint protocol) for the methods of `sfmcli.evaluation.methods`.

For every pair (1, k) of every sequence: SIFT features (cached), NN matching, a homography per method, and
the mean distance of image 1's four corners warped by the estimate and by the ground truth. A pair whose
method returns no homography is a failure (infinite error). Accuracy = percent of pairs with error <= T px,
overall and per split (i_* illumination, v_* viewpoint).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from sfmcli import geometry
from sfmcli.datasets.hpatches import HPatchesPair
from sfmcli.evaluation.cache import FeatureCache
from sfmcli.evaluation.methods import Method, MethodRunner
from sfmcli.evaluation.metrics import HOMOGRAPHY_THRESHOLDS, accuracy_at, corner_error
from sfmcli.evaluation.parallel import map_pairs
from sfmcli.evaluation.pose import MethodReport, timed

SPLITS = ("i", "v")


@dataclass
class HomographyOutcome:
    """One method on one pair: mean corner `error` in pixels (inf on failure), `status`, `time_ms`,
    number of matches and inliers."""

    pair: HPatchesPair
    error: float
    status: str
    time_ms: float
    matches: int
    inliers: int


@dataclass
class HPatchesReport(MethodReport):
    """Homography outcomes (HomographyOutcome) per method."""

    def errors(self, name: str, split: str | None = None) -> np.ndarray:
        """(P,) corner errors of method `name`, optionally only of split "i" or "v"."""
        return np.array([o.error for o in self.outcomes[name] if split is None or o.pair.split == split],
                        np.float64)

    def summary(self, name: str) -> dict:
        """{"acc@3", "acc@5", "acc@10" (percent), "i": {...}, "v": {...}, "time_ms"} of method `name`; a split
        without pairs gets null accuracies."""

        def acc(errors: np.ndarray) -> dict[str, float]:
            values = accuracy_at(errors, HOMOGRAPHY_THRESHOLDS) if errors.size else [float("nan")] * 3
            return {f"acc@{t}": 100 * v for t, v in zip(HOMOGRAPHY_THRESHOLDS, values, strict=True)}

        out: dict = acc(self.errors(name))
        for split in SPLITS:
            out[split] = acc(self.errors(name, split))
        out.update(self.timing(name))
        return out

    def csv_rows(self) -> tuple[list[str], list[list]]:
        """Per-pair rows (header, rows): sequence, split, pair, method, error, status, time, matches, inliers."""
        header = ["sequence", "split", "pair", "method", "corner_error_px", "status", "time_ms", "matches",
                  "inliers"]
        rows = [[o.pair.sequence, o.pair.split, f"1-{o.pair.index}", name,
                 "inf" if not np.isfinite(o.error) else f"{o.error:.4f}", o.status, f"{o.time_ms:.2f}",
                 o.matches, o.inliers]
                for name, outcomes in self.outcomes.items() for o in outcomes]
        return header, rows


def _hpatches_pair(runner: MethodRunner, cache: FeatureCache, methods: Sequence[Method],
                   pair: HPatchesPair) -> list[HomographyOutcome]:
    """The outcomes of `methods` on one pair; a forward reused from an earlier method counts in its time too."""
    feat0, feat1 = cache.get(pair.image0), cache.get(pair.image1)
    K0, K1 = geometry.image_size_K(feat0.image_size), geometry.image_size_K(feat1.image_size)
    out = []
    for m in methods:
        res, ms = timed(runner.match, m, feat0, feat1, K0, K1)
        err = corner_error(pair.H, res.H, feat0.image_size)
        status = res.status if res.H is not None or res.status != "ok" else "no homography"
        out.append(HomographyOutcome(pair, err, status, ms + runner.reused_ms(m), len(res.matches),
                                     res.num_inliers))
    return out


def evaluate_hpatches(pairs: Sequence[HPatchesPair], methods: Sequence[Method], runner: MethodRunner,
                      cache: FeatureCache, on_pair: Callable[[], None] | None = None,
                      workers: int | None = 1) -> HPatchesReport:
    """Evaluate `methods` (runner geometry "homography") on `pairs` with `workers` processes
    (`parallel.map_pairs`; None: one per CPU); `on_pair()` is called after each pair."""
    if runner.base.geometry != "homography":
        raise ValueError("the HPatches benchmark needs a runner with geometry='homography'")
    per_pair = map_pairs(_hpatches_pair, pairs, len(pairs), runner, cache, methods, workers, on_pair)
    return HPatchesReport.from_pairs(methods, per_pair)
