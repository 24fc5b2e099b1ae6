"""The two-view pipeline: SIFT -> NN matching -> SFMambaNet pruning -> robust estimation -> pose.

`match_images` runs everything from two image paths; `match_features` is the step from extracted features
(used with cached features by the evaluation and COLMAP commands). Both return a `MatchResult` whose status
is "ok" or the reason why no model was estimated; user mistakes raise InputError / WeightsError instead.

Coordinates given to the pruner (N,4) are [x0n, y0n, x1n, y1n]: for essential / fundamental geometry the
keypoints normalised by the intrinsics (K^-1 x); for homography the pixels centred on the image centre and
divided by half the longer image side (`geometry.image_size_K`), since no camera model is involved.
"""

from __future__ import annotations

import functools
import threading
import time
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from sfmcli import __version__, geometry
from sfmcli.errors import InputError
from sfmcli.features import (
    SIFT_CONTRAST,
    SIFT_KEEP_DEFAULT,
    SIFT_MAX_SIZE,
    Features,
    check_sift_keep,
    extract_sift,
    load_image,
)
from sfmcli.intrinsics import resolve_intrinsics
from sfmcli.matching import Matches, match_nn
from sfmcli.side_info import keypoint_changes, side_features

GEOMETRIES = ("essential", "fundamental", "homography")
NETWORK_ESTIMATORS = ("none", "irls")  # the network's own model, as it is ("none") or refined without sampling
ESTIMATORS = (*geometry.METHODS, *NETWORK_ESTIMATORS)
MAX_SEED = 2**31 - 1  # OpenCV's RNG takes a C int
MIN_KEYPOINTS = 8
MIN_IMAGE_SIZE = 64  # --max-size below this leaves SIFT next to nothing to detect
MIN_MATCHES = 8
MIN_KEPT = 16  # fewer pruner survivors than this: fall back to the top-k matches by probability
KEEP_PROB = 0.5
REVERIFY_ROUNDS = 4  # re-verification repeats while the verified set grows, at most this often
# PoseLib's minimum of iterations on the pruner's subsets, pruned and re-verified (its default is 1000, kept for
# all matches): those sets are mostly inliers, so its stopping rule (success_prob) ends long before. In the
# re-verification rounds 100 cut PoseLib's time per pair from 98 to 41 ms on 30 lund pairs at 8192 keypoints with
# the same inlier counts; on the pruned fit too, 206 -> 171 ms per pair on sceaux_castle, AUC level over 3 seeds
PRUNED_MIN_ITERS = 100
# The same minimum for the classical fit that competes with the pruned model: its stopping rule ends it after a few
# hundred iterations instead of 1000. PoseLib's time per pair 132 -> 59 ms on fountain-P11 (40 pairs) and 83 -> 69 ms
# on buddha (19 pairs), AUC@5/10/20 level on both over 3 seeds (2026-12-17, docs/performance.md)
RIVAL_MIN_ITERS = 100
UNPRUNED_MARGIN = 1.5  # the model from all matches wins when it accepts 1.5x as many as the pruned one
# the gate (`gate`): the classical fit settles a pair without the pruner from this many inliers. Chosen on the
# validation split, three seeds (benchmarks/experiments/gate.py): the fewest pairs pruned (37 %) with AUC@5 and @10
# within 0.3 of always pruning at ratio 0.8 and with plain NN; a minimum share of inliers on top did not help
GATE_MIN_INLIERS = 40
MIN_INLIERS = 15  # the verdict's minimum of final inliers: COLMAP's TwoViewGeometryOptions.min_num_inliers
# the verdict's minimum parallax: the median angle, in pixels, that the best rotation alone leaves between the two
# cameras' rays of the inliers (`rotation_only`); below it the views have no measurable baseline (the same view, a
# pure rotation, or a very distant scene) and the translation direction is undetermined
MIN_PARALLAX_PX = 1.0
# the verdict's check of support: with fewer than VERDICT_SURE_INLIERS inliers, at least MIN_INLIER_SHARE of the
# ratio-tested matches (ratio <= 0.8) must be inliers. 16 pairs of photos of unrelated collections gave 5-17
# inliers at 11-32 % (the two with 15 or more: 17 at 18 % and 19 %); 50 and 25 % cost 15 of the validation split's
# 202 solved pairs at ratio 0.8 (true pairs with 15-49 inliers at 16-24 %), 30 and 20 % cost 2
# (benchmarks/experiments/verdict.py, docs/history.md)
VERDICT_SURE_INLIERS = 30
MIN_INLIER_SHARE = 0.20
VERDICT_RATIO = 0.8
# the verdict's check of spread (`inlier_spread`): inliers bunched on a line or a spot of either image (the smaller
# standard deviation of their positions under this share of the image's shorter side) do not determine a model.
# Chosen on the validation split and on 16 pairs of photos of unrelated collections (benchmarks/experiments/
# verdict.py, 2026-12-25): solved pairs with 15 inliers or more spread at least 0.043, the unrelated pair that
# passed with plain NN (76-91 inliers on one strip) 0.014-0.023. A share of the longer side cost a KITTI pair
MIN_INLIER_SPREAD = 0.03


@dataclass
class MatchConfig:
    """Settings of one two-view run. `threshold_px` is the robust estimator's inlier threshold in pixels
    (converted to normalised units by the mean focal length for the essential matrix); `estimator` is one of
    geometry.METHODS (OpenCV's magsac, gc-ransac, ransac, or poselib), "none", which uses the network's own model
    and verification mask, or "irls", that model refined without sampling; both need `prune`. `reverify`: after a
    robust estimate on the pruned matches, verify all matches against it and estimate again on those it accepts.
    Unless `pruned_only`,
    the best classical model competes with the pruned one: estimated on the matches with ratio <= `rival_ratio`,
    one-to-one when `one_to_one` (see `_robust_model`). Without pruning, `one_to_one` filters the matches; with it,
    the network sees every match (as in training) and only the competing fit is filtered."""

    max_keypoints: int = 2000
    rootsift: bool = False
    ratio: float = 0.8
    mutual: bool = False
    one_to_one: bool = True  # drop a match whose keypoint location an earlier (lower-ratio) match already uses
    rival_ratio: float = 0.8  # the classical fit competing with the pruned model takes matches under this ratio
    max_size: int | None = None
    sift_max_size: int | None = SIFT_MAX_SIZE
    sift_contrast: float = SIFT_CONTRAST
    sift_keep: str = SIFT_KEEP_DEFAULT  # which keypoints max_keypoints keeps: "response" or "scale" (COLMAP's)
    geometry: str = "essential"
    estimator: str = "poselib"
    prune: bool = True
    threshold_px: float = 1.0
    confidence: float = 0.9999
    max_iters: int = 10000
    seed: int = 0
    device: str = "auto"
    weights: str | None = None
    precision: str = "auto"  # of the pruner: auto, fp32 or bf16 (sfmcli.precision)
    reverify: bool = True
    pruned_only: bool = False
    prosac: bool = True  # pruned and re-verified E fits: PoseLib's PROSAC, best probability first (_robust_model)
    min_inliers: int = MIN_INLIERS  # fewer final inliers: the verdict rejects the model (`verdict`)
    gate: bool = True  # with prune: the pruner runs only where the classical fit does not settle the pair (`gate`)

    def validate(self) -> None:
        """Raise InputError (naming the CLI option) for inconsistent or out-of-range settings."""
        if self.geometry not in GEOMETRIES:
            raise InputError(f"--geometry must be one of {', '.join(GEOMETRIES)}, got {self.geometry!r}")
        if self.estimator not in ESTIMATORS:
            raise InputError(f"--estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        if self.estimator in NETWORK_ESTIMATORS and not self.prune:
            raise InputError(f"--estimator {self.estimator} needs the pruner's own model; drop --no-prune")
        if not 0.0 < self.ratio <= 1.0:
            raise InputError(f"--ratio must be in (0, 1], got {self.ratio}")
        if not 0.0 < self.rival_ratio <= 1.0:
            raise InputError(f"--rival-ratio must be in (0, 1], got {self.rival_ratio}")
        if self.threshold_px <= 0:
            raise InputError(f"--threshold must be positive, got {self.threshold_px}")
        if not 0.0 < self.confidence <= 1.0:
            raise InputError(f"--confidence must be in (0, 1], got {self.confidence}")
        if self.max_iters < 1:
            raise InputError(f"--max-iters must be at least 1, got {self.max_iters}")
        if not 0 <= self.seed <= MAX_SEED:
            raise InputError(f"--seed must be in [0, {MAX_SEED}], got {self.seed}")
        if self.min_inliers < 1:
            raise InputError(f"--min-inliers must be at least 1, got {self.min_inliers}")
        if self.max_keypoints < MIN_KEYPOINTS:
            raise InputError(f"--max-keypoints must be at least {MIN_KEYPOINTS}, got {self.max_keypoints}")
        if self.max_size is not None and self.max_size < MIN_IMAGE_SIZE:
            raise InputError(f"--max-size must be at least {MIN_IMAGE_SIZE} (pixels), got {self.max_size}")
        if not self.sift_contrast > 0:
            raise InputError(f"--sift-contrast must be positive, got {self.sift_contrast}")
        check_sift_keep(self.sift_keep)
        if self.sift_max_size is not None and self.sift_max_size <= 0:
            raise InputError(f"--sift-max-size must be positive (or 0 on the command line for no limit), "
                             f"got {self.sift_max_size}")


@dataclass
class MatchResult:
    """Outcome of one pair. Arrays: keypoints0/1 (N0,2)/(N1,2) pixels of the (possibly resized) images,
    matches (M,2) int64 keypoint indices, ratio (M,) ratio-test values, prob (M,) pruner inlier probability
    (None without pruning), pruned (M,) bool kept by the pruner (None without pruning), inliers (M,) bool
    final inliers of the estimated model. R (3,3), t (3,) unit: camera 0 -> camera 1 (None for homography
    or failure). E / F / H (3,3) or None. K0, K1 (3,3) with sources "user" | "exif" | "prior". `model_from`
    says which estimate was kept: "all matches" (no pruning), "classical" (the competing classical model won),
    "pruned", "re-verified" (from the matches verified against the pruned model) or "network" (estimator none or
    irls). `status` is "ok" only when the verdict (`verdict`) accepts the model; a rejected model stays in the
    result (R, E / F / H and inliers, t dropped without a baseline) with the reason as its status."""

    status: str
    config: MatchConfig
    keypoints0: np.ndarray
    keypoints1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    K0_source: str = "user"
    K1_source: str = "user"
    image_sizes: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))
    scales: tuple[float, float] = (1.0, 1.0)
    paths: tuple[str | None, str | None] = (None, None)
    matches: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    ratio: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    prob: np.ndarray | None = None
    pruned: np.ndarray | None = None
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    E: np.ndarray | None = None
    F: np.ndarray | None = None
    H: np.ndarray | None = None
    model_from: str | None = None
    gate: str | None = None  # the gate's decision and why (None where no gate applied)
    # per match: the keypoints' orientation change (degrees) and log size ratio (`side_info.keypoint_changes`),
    # for weights that take them as side information; None where the matches came without the keypoints' geometry
    keypoint_changes: tuple[np.ndarray, np.ndarray] | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def pruner_ran(self) -> bool:
        return self.prob is not None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def baseline(self) -> bool:
        """False when the verdict found no measurable baseline (t is then None)."""
        return not self.status.startswith(NO_BASELINE)

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def num_kept(self) -> int | None:
        """Matches kept by the pruner (None without pruning)."""
        return None if self.pruned is None else int(np.count_nonzero(self.pruned))

    @property
    def rotation_deg(self) -> float | None:
        """Angle of the relative rotation in degrees (None when there is no pose)."""
        return None if self.R is None else geometry.rotation_angle(self.R)

    def to_json(self) -> dict:
        """Plain-JSON dict of the result (matrices as nested lists; matches as [i0, i1, x0, y0, x1, y1])."""
        m = self.matches
        rows = np.concatenate([m.astype(np.float64), self.keypoints0[m[:, 0]], self.keypoints1[m[:, 1]]],
                              axis=1)

        def mat(a: np.ndarray | None):
            return None if a is None else np.asarray(a, dtype=np.float64).tolist()

        return {
            "status": self.status,
            "images": list(self.paths),
            "image_sizes": [list(s) for s in self.image_sizes],
            "scales": list(self.scales),
            "geometry": self.config.geometry,
            "estimator": self.config.estimator,
            "R": mat(self.R),
            "t": mat(self.t),
            "rotation_deg": self.rotation_deg,
            "model_from": self.model_from,
            "pruner_ran": self.pruner_ran,
            "gate": self.gate,
            "E": mat(self.E),
            "F": mat(self.F),
            "H": mat(self.H),
            "K0": mat(self.K0),
            "K1": mat(self.K1),
            "intrinsics_source": [self.K0_source, self.K1_source],
            "num_keypoints": [len(self.keypoints0), len(self.keypoints1)],
            "num_matches": len(m),
            "num_pruned_kept": self.num_kept,
            "num_inliers": self.num_inliers,
            "matches": [[int(r[0]), int(r[1]), *(float(v) for v in r[2:])] for r in rows],
            "ratio": self.ratio.astype(float).tolist(),
            "prob": None if self.prob is None else self.prob.astype(float).tolist(),
            "pruned": None if self.pruned is None else self.pruned.astype(bool).tolist(),
            "inliers": self.inliers.astype(bool).tolist(),
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
            "versions": versions(),
            "config": asdict(self.config),
        }


def versions() -> dict[str, str | None]:
    """Versions of sfmcli (the running code's) and of its numeric stack (read from package metadata, nothing
    imported)."""
    out: dict[str, str | None] = {"sfmcli": __version__}
    for key, dist in (("torch", "torch"), ("opencv", "opencv-contrib-python-headless"), ("numpy", "numpy"),
                      ("poselib", "poselib")):
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = None
    if out["opencv"] is None:
        import cv2

        out["opencv"] = cv2.__version__
    return out


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1000.0


def load_pruner(config: MatchConfig, warm: bool = False):
    """Build the SFMambaNet pruner for `config` (weights, device, precision); imports torch only when called.
    With `warm`, run it once on a small random set, so that first-call costs (the compiled kernels' loading, about
    0.5 CPU-s; CUDA's start) are paid here rather than by the first real pair; PyTorch alone on the CPU has none."""
    from sfmcli.model import kernels
    from sfmcli.pruner import Pruner

    pruner = Pruner(config.weights, config.device, config.precision)
    if warm and (kernels.available() or pruner.device.type != "cpu"):
        rng = np.random.default_rng(0)
        side = rng.normal(size=(64, pruner.cfg.side_channels)).astype(np.float32) if pruner.cfg.side_channels else None
        pruner.predict(rng.normal(size=(64, 4)).astype(np.float32), geometry="essential", side=side)
    return pruner


def gated_pruner(config: MatchConfig):
    """The pruner for a gated run: a loader called only if the gate opens, so that torch is not imported on the
    pairs the gate settles; loaded at once (its errors raised now) when the user chose the weights or the device."""
    if config.weights is not None or config.device != "auto":
        return load_pruner(config)
    return functools.partial(load_pruner, config)


class PendingPruner(Future):
    """A pruner loading in the background: result() is the Pruner, or raises the loading's error; `load_ms` is
    how long the loading took, once it is done."""

    load_ms: float | None = None


def load_pruner_async(config: MatchConfig) -> PendingPruner:
    """`load_pruner(config, warm=True)` in a background thread, so that image loading and SIFT (which release
    the GIL) overlap the torch import and the warm-up."""
    pending = PendingPruner()

    def run() -> None:
        start = time.perf_counter()
        pruner, error = None, None
        try:
            pruner = load_pruner(config, warm=True)
        except BaseException as exc:  # noqa: BLE001 - re-raised by pending.result() where the pruner is needed
            error = exc
        pending.load_ms = _ms(start)
        if error is None:
            pending.set_result(pruner)
        else:
            pending.set_exception(error)

    threading.Thread(target=run, daemon=True, name="sfmcli-pruner-load").start()
    return pending


def _normalise(res: MatchResult, kp0: np.ndarray, kp1: np.ndarray):
    """Normalised coordinates (M,2) x2 of matched pixels and the (3,3) matrices used (K, or `image_size_K`
    for homography)."""
    if res.config.geometry == "homography":
        N0, N1 = (geometry.image_size_K(size) for size in res.image_sizes)
    else:
        N0, N1 = res.K0, res.K1
    return geometry.normalize_keypoints(kp0, N0), geometry.normalize_keypoints(kp1, N1), N0, N1


def keep_mask(prob: np.ndarray, verified: np.ndarray) -> np.ndarray:
    """Matches kept after pruning: prob >= 0.5 or verified; the top-16 by prob when fewer survive."""
    keep = (prob >= KEEP_PROB) | verified
    if keep.sum() < MIN_KEPT:
        keep = np.zeros(len(prob), bool)
        keep[np.argsort(-prob, kind="stable")[:MIN_KEPT]] = True
    return keep


def one_to_one_matches(x0: np.ndarray, x1: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """Indices (K,) ascending of the matches x0[i] <-> x1[i] ((M,2) keypoint locations, ratio (M,) their ratio-test
    values) that remain one-to-one in location: in order of ratio (stable), a match is dropped when its location
    in either image occurs in an earlier match."""
    order = np.argsort(ratio, kind="stable")
    return np.sort(order[geometry.one_to_one(x0[order], x1[order])])


def match_features(feat0: Features, feat1: Features, K0: np.ndarray, K1: np.ndarray, config: MatchConfig,
                   pruner=None, matches: Matches | None = None) -> MatchResult:
    """Match two feature sets and estimate their geometry (the whole two-view step after extraction).

    `K0`, `K1` (3,3) are the intrinsics of the images the keypoints come from. `pruner` is a loaded
    `sfmcli.pruner.Pruner`; when None and config.prune it is built first from config.weights /
    config.device (WeightsError / InputError on bad weights or device, timed as "pruner_load"), or with the gate
    as `gated_pruner` says. `matches`: the
    NN matches of feat0 -> feat1 under config.ratio / config.mutual when they are already known (the benchmarks
    share them among methods). Timings (ms) of matching, pruning and estimation are recorded; "total" covers
    this call.
    """
    config.validate()
    t_total = time.perf_counter()
    load_ms = None
    if config.prune and pruner is None and gate_applies(config):  # loaded only if the gate opens
        pruner = gated_pruner(config)
    elif config.prune and pruner is None:  # before anything else, so that bad weights always surface
        pruner = load_pruner(config)
        load_ms = _ms(t_total)
    res = MatchResult(status="ok", config=config, keypoints0=np.asarray(feat0.keypoints, np.float64),
                      keypoints1=np.asarray(feat1.keypoints, np.float64), K0=np.asarray(K0, np.float64),
                      K1=np.asarray(K1, np.float64),
                      image_sizes=(tuple(feat0.image_size), tuple(feat1.image_size)))
    if load_ms is not None:
        res.timings_ms["pruner_load"] = load_ms
    for i, feat in enumerate((feat0, feat1)):
        if len(feat) < MIN_KEYPOINTS:
            res.status = f"too few keypoints in image {i} ({len(feat)} < {MIN_KEYPOINTS})"
            res.timings_ms["total"] = _ms(t_total)
            return res

    t = time.perf_counter()
    nn = match_nn(feat0.descriptors, feat1.descriptors, ratio=config.ratio, mutual=config.mutual) \
        if matches is None else matches
    if config.one_to_one and not config.prune:  # the pruner sees every match, as in training (see _robust_model)
        nn = nn.select(one_to_one_matches(res.keypoints0[nn.idx0], res.keypoints1[nn.idx1], nn.ratio))
    res.matches, res.ratio = nn.pairs, nn.ratio
    res.keypoint_changes = keypoint_changes(feat0.angles, feat0.sizes, feat1.angles, feat1.sizes, nn.idx0, nn.idx1)
    res.inliers = np.zeros(len(nn), bool)
    res.timings_ms["matching"] = _ms(t)
    if len(nn) < MIN_MATCHES:
        res.status = f"too few matches ({len(nn)} < {MIN_MATCHES})"
        res.timings_ms["total"] = _ms(t_total)
        return res

    prune_and_estimate(res, pruner)
    res.timings_ms["total"] = _ms(t_total)
    return res


NO_BASELINE = "no baseline"


def rotation_only(res: MatchResult) -> tuple[np.ndarray, float]:
    """The rotation (3,3) that best maps camera 0's rays of the final inliers onto camera 1's (Kabsch, no
    translation) and the median angle it leaves between them, in pixels (radians times the mean focal length): the
    parallax that only a baseline makes. (identity, 0) without inliers."""
    if not res.inliers.any():
        return np.eye(3), 0.0
    m = res.matches[res.inliers]
    rays = []
    for kp, K, idx in ((res.keypoints0, res.K0, m[:, 0]), (res.keypoints1, res.K1, m[:, 1])):
        x = geometry.normalize_keypoints(kp[idx], K)
        b = np.concatenate([x, np.ones((len(x), 1))], axis=1)
        rays.append(b / np.linalg.norm(b, axis=1, keepdims=True))
    u, _, vt = np.linalg.svd(rays[1].T @ rays[0])
    R = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    cos = np.sum((rays[0] @ R.T) * rays[1], axis=1)
    return R, float(np.median(np.arccos(np.clip(cos, -1.0, 1.0))) * geometry.mean_focal(res.K0, res.K1))


def ratio_tested_share(res: MatchResult) -> float:
    """The share of the ratio-tested matches (ratio <= VERDICT_RATIO) that are final inliers (0 without any)."""
    tested = res.ratio <= VERDICT_RATIO + 1e-7
    return float(np.count_nonzero(res.inliers & tested) / max(np.count_nonzero(tested), 1))


def inlier_spread(res: MatchResult) -> float:
    """How far the final inliers spread over both images: the smaller standard deviation of their positions (the
    square root of their covariance's smaller eigenvalue) as a share of the image's shorter side, the lesser of the
    two images'. Without image sizes (correspondences given as such) the extent of all of an image's matched
    keypoints stands for its sides. 0 with fewer than 3 inliers."""
    m = res.matches[res.inliers]
    if len(m) < 3:
        return 0.0
    spreads = []
    for kp, idx, size, every in ((res.keypoints0, m[:, 0], res.image_sizes[0], res.matches[:, 0]),
                                 (res.keypoints1, m[:, 1], res.image_sizes[1], res.matches[:, 1])):
        side = min(size) if min(size) > 0 else float(np.ptp(kp[every], axis=0).min())
        smallest = np.linalg.eigvalsh(np.cov(kp[idx].T))[0]
        spreads.append(np.sqrt(max(smallest, 0.0)) / max(side, 1e-9))
    return float(min(spreads))


def verdict(res: MatchResult) -> str:
    """Whether an estimated model is an answer: "ok", or why not. Fewer than config.min_inliers final inliers
    (COLMAP's minimum of verified inliers, 15) reject it; so does weak support (fewer than VERDICT_SURE_INLIERS
    inliers that are less than MIN_INLIER_SHARE of the ratio-tested matches), inliers bunched on a line or a spot
    (`inlier_spread` under MIN_INLIER_SPREAD), and a relative pose without a measurable baseline:
    a rotation alone explains the inliers to within MIN_PARALLAX_PX (`rotation_only`; the same view, a pure
    rotation, a very distant scene), where the translation direction is undetermined and E's decomposition is not
    to be trusted, so R becomes that rotation and t is dropped."""
    n, need = res.num_inliers, res.config.min_inliers
    if n < need:
        return f"too few inliers ({n} < {need}, --min-inliers)"
    share = ratio_tested_share(res)
    if n < VERDICT_SURE_INLIERS and share < MIN_INLIER_SHARE:
        return (f"weak support ({n} inliers, {100 * share:.0f} % of the ratio-tested matches < "
                f"{100 * MIN_INLIER_SHARE:.0f} %)")
    spread = inlier_spread(res)
    if spread < MIN_INLIER_SPREAD:
        return (f"bunched inliers (spread {100 * spread:.1f} % of the image < {100 * MIN_INLIER_SPREAD:g} %): on a "
                "line or a spot, they do not determine the model")
    if res.R is not None and res.config.geometry != "homography":
        R, parallax = rotation_only(res)
        if parallax < MIN_PARALLAX_PX:
            res.R, res.t = R, None
            return (f"{NO_BASELINE} (median parallax {parallax:.2f} px < {MIN_PARALLAX_PX:g}): the same view or a "
                    "pure rotation; rotation only")
    return "ok"


def gate_applies(config: MatchConfig) -> bool:
    """Whether the gate decides if the pruner runs: config.prune and config.gate, a robust estimator and a rival."""
    return config.prune and config.gate and config.estimator not in NETWORK_ESTIMATORS and not config.pruned_only


def gate(rival: Fit | None) -> tuple[bool, str]:
    """(settled, why): the rival's fit settles the pair, and the pruner need not run, when it has at least
    GATE_MIN_INLIERS inliers."""
    if rival is None or rival.model is None:
        return False, "open: no classical model"
    n, m = rival.num_inliers, len(rival.idx)
    if n < GATE_MIN_INLIERS:
        return False, f"open: classical fit {n} inliers of {m} (< {GATE_MIN_INLIERS})"
    return True, f"settled: classical fit {n} inliers of {m} (>= {GATE_MIN_INLIERS})"


def prune_and_estimate(res: MatchResult, pruner) -> MatchResult:
    """The step after matching, in place on `res` (which holds config, keypoints, K0/K1, image_sizes,
    matches (M,2) and ratio (M,)): prune with `pruner` when res.config.prune (it must then be given: a Pruner, or
    a callable that loads one, called only when the pruner runs), run the robust estimator or take the network's
    model, recover the pose. With the gate (`gate_applies`) the rival's classical fit runs first and, when it
    settles the pair (`gate`), is the answer without the pruner. Fills prob, pruned, inliers, E/F/H, R, t, gate,
    status (the `verdict` on the model) and the "gate" / "pruning" / "estimation" timings. Returns `res`.
    """
    config = res.config
    kp0, kp1 = res.keypoints0[res.matches[:, 0]], res.keypoints1[res.matches[:, 1]]
    x0n, x1n, N0, N1 = _normalise(res, kp0, kp1)
    res.inliers = np.zeros(len(res.matches), bool)
    subset = np.ones(len(res.matches), bool)
    out = rival = None
    fitter = Fitter(res) if config.estimator not in NETWORK_ESTIMATORS else None  # one for the gate and the fits
    if gate_applies(config):
        t = time.perf_counter()
        rival = fitter.rival()
        settled, res.gate = gate(rival)
        res.timings_ms["gate"] = _ms(t)
        if settled:
            _write_fit(res, rival, x0n, x1n)
            if res.ok:
                res.status = verdict(res)
            return res
    if config.prune:
        if not hasattr(pruner, "predict"):  # a loader: the pruner is loaded (torch imported) only now
            t = time.perf_counter()
            pruner = pruner()
            res.timings_ms["pruner_load"] = _ms(t)
        t = time.perf_counter()
        # weights trained with side information take it per match (M, channels)
        side = side_features(getattr(pruner.cfg, "side_info", ""), res.ratio, *(res.keypoint_changes or (None, None)))
        net_geometry = "homography" if config.geometry == "homography" else "essential"
        out = pruner.predict(np.concatenate([x0n, x1n], axis=1).astype(np.float32), geometry=net_geometry,
                             side=side)
        res.timings_ms["pruning"] = _ms(t)
        res.prob = np.asarray(out.prob, np.float32).reshape(-1)
        subset = keep_mask(res.prob, np.asarray(out.verified, bool).reshape(-1))
        res.pruned = subset

    t = time.perf_counter()
    if config.estimator in NETWORK_ESTIMATORS:
        _network_model(res, out, x0n, x1n, N0, N1)
    else:
        _robust_model(fitter, subset, rival)
    if res.ok:
        res.status = verdict(res)
    res.timings_ms["estimation"] = _ms(t)
    return res


@dataclass
class Fit:
    """One robust estimate: `model` (3,3) or None, `idx` (K,) the matches it was fitted on, `mask` (K,) its inliers
    among them, `accepted` (M,) the matches (of all M) it accepts, `source` (see MatchResult.model_from)."""

    model: np.ndarray | None
    idx: np.ndarray
    mask: np.ndarray
    accepted: np.ndarray
    source: str

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.mask)) if self.model is not None else 0


class Fitter:
    """The robust estimator of `res.config` on `res`'s matches: fits on subsets (`estimate`), the best classical
    pipeline's fit (`rival`), the fit of the pruner's kept matches with re-verification (`pruned`), and the
    `choice` between the last two. Essential matrices are fitted on pixels with K and judged on normalised
    coordinates; F and H on pixels."""

    def __init__(self, res: MatchResult):
        c = self.config = res.config
        self.res = res
        self.homography = c.geometry == "homography"
        kp0, kp1 = res.keypoints0[res.matches[:, 0]], res.keypoints1[res.matches[:, 1]]
        self.kp0, self.kp1 = kp0, kp1
        self.x0n, self.x1n, _, _ = _normalise(res, kp0, kp1)
        if c.geometry == "essential":
            self.a, self.b, self.thr = self.x0n, self.x1n, c.threshold_px / geometry.mean_focal(res.K0, res.K1)
        else:
            self.a, self.b, self.thr = kp0, kp1, c.threshold_px

    def _fit(self, idx: np.ndarray, min_iters: int | None, progressive: bool):
        c, res = self.config, self.res
        settings = (c.estimator, c.threshold_px, c.confidence, c.max_iters, c.seed)
        if c.geometry == "essential":
            return geometry.estimate_relative_pose(self.kp0[idx], self.kp1[idx], res.K0, res.K1, *settings,
                                                   min_iters, progressive=progressive)
        robust = geometry.estimate_homography if self.homography else geometry.estimate_fundamental
        return robust(self.kp0[idx], self.kp1[idx], *settings, min_iters, progressive=progressive)

    def estimate(self, idx: np.ndarray, source: str, min_iters: int | None = None, progressive: bool = False) -> Fit:
        """The estimator on the matches `idx` (in that order for PROSAC)."""
        M, mask = self._fit(idx, min_iters, progressive)
        if M is None or not mask.any():
            return Fit(None, idx, mask, np.zeros(len(self.a), bool), source)
        return Fit(M, idx, mask, geometry.accepts(M, self.a, self.b, self.thr, homography=self.homography), source)

    def rival_matches(self) -> np.ndarray:
        """The matches the best classical pipeline fits: ratio <= config.rival_ratio, one-to-one when
        config.one_to_one."""
        c, res = self.config, self.res
        every = np.flatnonzero(res.ratio <= c.rival_ratio + 1e-7)
        if c.one_to_one:
            every = every[one_to_one_matches(self.kp0[every], self.kp1[every], res.ratio[every])]
        return every

    def rival(self, min_iters: int | None = RIVAL_MIN_ITERS) -> Fit | None:
        """The best classical pipeline's fit (`rival_matches`), None with fewer than MIN_MATCHES of them."""
        every = self.rival_matches()
        return self.estimate(every, "classical", min_iters) if len(every) >= MIN_MATCHES else None

    def pruned(self, subset: np.ndarray) -> Fit:
        """The fit of the matches `subset` (M,) (all, or the pruner's kept ones); for a strict subset the
        re-verification rounds (config.reverify) and PROSAC in the pruner's order (config.prosac, PoseLib, E)."""
        c, res = self.config, self.res
        idx = np.flatnonzero(subset)
        strict = len(idx) < len(subset)
        # PROSAC measured for E only (the validation split); F and H keep uniform sampling
        prosac = c.prosac and strict and c.estimator == geometry.POSELIB and c.geometry == "essential"

        def ranked(sel: np.ndarray) -> np.ndarray:
            """`sel` best probability first for PROSAC (as given otherwise)."""
            return sel[np.argsort(-res.prob[sel], kind="stable")] if prosac else sel

        fit = self.estimate(ranked(idx), "pruned" if strict else "all matches", PRUNED_MIN_ITERS if strict else None,
                            prosac)
        for _ in range(REVERIFY_ROUNDS if fit.model is not None and c.reverify and strict else 0):
            idx2 = ranked(np.flatnonzero(fit.accepted))
            if len(idx2) <= fit.mask.sum():
                break
            fit2 = self.estimate(idx2, "re-verified", PRUNED_MIN_ITERS, prosac)
            if fit2.model is None or fit2.mask.sum() < fit.mask.sum():
                break
            fit = fit2
        return fit

    def score(self, fit: Fit) -> float:
        """The choice's score of a fit: its MSAC score over all matches, unweighted, so that both models are judged
        on the same matches by the same rule. (Weighted by the pruner's probabilities, the rule until
        2026-12-21, it let the pruned model win pairs its rival fits better: on the validation split, three seeds,
        the pipeline was 0.64 AUC@5 below its rival alone at ratio 0.8; unweighted it is 0.08 above, and level with
        plain NN; benchmarks/experiments/gate.py.)"""
        return geometry.msac_score(fit.model, self.a, self.b, self.thr, self.homography)

    def choice(self, pruned: Fit, rival: Fit | None) -> Fit:
        """The rival replaces the pruned fit when it has a model and the pruned one has none, scores higher
        (`score`), or accepts more than UNPRUNED_MARGIN times as many matches (the pruner missed the scene's
        structure)."""
        if rival is None or rival.model is None:
            return pruned
        if (pruned.model is None or self.score(rival) > self.score(pruned)
                or rival.accepted.sum() > UNPRUNED_MARGIN * pruned.accepted.sum()):
            return rival
        return pruned


def _robust_model(fitter: Fitter, subset: np.ndarray, rival: Fit | None = None) -> None:
    """The robust estimator (config.estimator: OpenCV USAC or PoseLib) of `fitter` on the `subset` (M,) of its
    result's matches; fills res.E/F/H, R, t, inliers and status.

    With config.reverify and a strict subset (the pruner's), every match is then checked against the model
    (the full-size verification of the paper, with the robust model) and the estimator runs once more on the
    matches it accepts, so that inliers the pruner dropped count again; this repeats while the verified set grows (at
    most REVERIFY_ROUNDS times) and a new estimate is kept when it has at least as many inliers. With
    config.prosac, PoseLib and an essential matrix, these fits sample by PROSAC, their matches ordered best pruner
    probability first, so the first samples come from the matches the network trusts most. Unless
    config.pruned_only, the estimator also runs as the best classical pipeline would (`Fitter.rival`, or the given
    `rival` fit when the gate already ran it), and `Fitter.choice` keeps one of the two.
    """
    res, c = fitter.res, fitter.config
    fit = fitter.pruned(subset)
    if fit.source != "all matches" and not c.pruned_only:
        fit = fitter.choice(fit, rival if rival is not None else fitter.rival())
    _write_fit(res, fit, fitter.x0n, fitter.x1n)


def _write_fit(res: MatchResult, fit: Fit, x0n: np.ndarray, x1n: np.ndarray) -> None:
    """Fill res (model, inliers, pose, status "estimation failed" without a model) from `fit`."""
    if fit.model is None or not fit.mask.any():
        res.status = "estimation failed"
        return
    res.model_from = fit.source
    if res.config.geometry == "homography":
        res.H = fit.model
    elif res.config.geometry == "fundamental":
        res.F, res.E = fit.model, res.K1.T @ fit.model @ res.K0
    else:
        res.E = fit.model
    res.inliers[fit.idx[fit.mask]] = True
    if res.E is not None:
        res.R, res.t, _ = geometry.recover_pose(res.E, x0n[fit.idx], x1n[fit.idx], fit.mask)


def _network_model(res: MatchResult, out, x0n: np.ndarray, x1n: np.ndarray, N0: np.ndarray,
                   N1: np.ndarray) -> None:
    """Estimator "none": the pruner's model (E or H, normalised coordinates) and its verification mask; "irls":
    that model refined by `irls_refine` on the network's probabilities, its inliers those within the threshold."""
    verified = np.asarray(out.verified, bool).reshape(-1)
    if out.model is None or not verified.any():
        res.status = "estimation failed"
        return
    model = np.asarray(out.model, np.float64).reshape(3, 3)
    res.inliers = verified.copy()
    if res.config.estimator == "irls":
        model, res.inliers = _irls_model(res, model, x0n, x1n, N0, N1)
        if not res.inliers.any():
            res.status = "estimation failed"
            return
    res.model_from = "network"
    if res.config.geometry == "homography":
        H = N1 @ model @ np.linalg.inv(N0)  # normalised -> pixel coordinates
        res.H = H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H
        return
    res.E = model
    if res.config.geometry == "fundamental":
        res.F = np.linalg.inv(res.K1).T @ model @ np.linalg.inv(res.K0)
    res.R, res.t, _ = geometry.recover_pose(model, x0n, x1n, res.inliers)


# besides the network's model: unweighted fits on its k most probable matches, k from 8 to 512 in steps of 2^(1/4)
IRLS_STARTS = (8, 10, 12, 14, 16, 19, 23, 27, 32, 38, 45, 54, 64, 76, 91, 108, 128, 152, 181, 215, 256, 304, 362,
               431, 512)


def _irls_model(res: MatchResult, model: np.ndarray, x0n: np.ndarray, x1n: np.ndarray, N0: np.ndarray,
                N1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Estimator "irls", deterministic and without sampling: the `irls_choice` among `irls_candidates`. Returns it
    in normalised coordinates with its inlier mask (M,)."""
    candidates, a, b, thr = irls_candidates(res, model, x0n, x1n, N0, N1)
    best = candidates[irls_choice(res, candidates, a, b, thr)]
    homography = res.config.geometry == "homography"
    inliers = geometry.accepts(best, a, b, thr, homography=homography)
    return (np.linalg.inv(N1) @ best @ N0 if homography else best), inliers


def irls_choice(res: MatchResult, candidates: list[np.ndarray], a: np.ndarray, b: np.ndarray, thr: float) -> int:
    """The index of the candidate (as `irls_candidates` returns them, with their points and threshold) with the
    highest MSAC score weighted by the pruner's probabilities; the first on ties, never a non-finite one."""
    homography = res.config.geometry == "homography"
    w = res.prob.astype(np.float64)
    scores = np.array([geometry.msac_score(M, a, b, thr, homography, w) if np.isfinite(M).all() else -np.inf
                       for M in candidates])
    return int(np.argmax(np.nan_to_num(scores, nan=-np.inf)))


def irls_candidates(res: MatchResult, model: np.ndarray, x0n: np.ndarray, x1n: np.ndarray, N0: np.ndarray,
                    N1: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, float]:
    """The models estimator "irls" chooses from: the network's model (3,3) and the Hartley-normalised eight-point
    (DLT) fit of its k most probable matches for each k of IRLS_STARTS, each as it is and refined by IRLS on the
    network's probabilities (E on normalised points with the pixel threshold over the mean focal length; H on pixels);
    for E also each of these refined by `geometry.refine_essential` on the pruner's kept matches. Returns them
    with the points (M,2) x2 and the threshold they are judged in."""
    import torch

    from sfmcli.model.eight_point import irls_refine, normalised_fit

    homography = res.config.geometry == "homography"
    if homography:  # pixels, so that the threshold is the estimators' one-way transfer error in pixels
        a, b = res.keypoints0[res.matches[:, 0]], res.keypoints1[res.matches[:, 1]]
        thr = res.config.threshold_px
        starts = [N1 @ model @ np.linalg.inv(N0)]
    else:
        a, b, thr, starts = x0n, x1n, res.config.threshold_px / geometry.mean_focal(res.K0, res.K1), [model.copy()]
    x = torch.from_numpy(np.concatenate([a, b], axis=1))
    w = res.prob.astype(np.float64)
    order = torch.from_numpy(np.argsort(-w, kind="stable"))
    for k in (k for k in IRLS_STARTS if k <= len(w)):
        starts.append(normalised_fit(x[order[:k]], torch.ones(k, dtype=torch.float64), homography).numpy())
    candidates = [M for start in starts
                  for M in (start, irls_refine(x, torch.from_numpy(w), torch.from_numpy(start), thr,
                                               homography=homography).numpy())]
    kept = res.pruned
    if not homography and kept.sum() >= 5:
        candidates += [geometry.refine_essential(M, a[kept], b[kept], thr) for M in candidates if np.isfinite(M).all()]
    return candidates, a, b, thr


def match_images(path0: str | Path, path1: str | Path, config: MatchConfig, K0: np.ndarray | None = None,
                 K1: np.ndarray | None = None, pruner=None) -> MatchResult:
    """Load two images, extract SIFT, resolve intrinsics and run `match_features`.

    `K0`, `K1` (3,3) refer to the original images (scaled with config.max_size); when None they come from
    EXIF or the prior. InputError for unreadable images; timings add "load" and "features", and "total"
    covers the whole call. Without a given `pruner`, it loads in the background during loading and extraction
    ("pruner_load" is its own duration, overlapping those two); with the gate (`gate_applies`) it loads only when
    the gate opens.
    """
    config.validate()
    t_total = time.perf_counter()
    # with the gate the pruner loads only if the gate opens; without it, in the background during SIFT
    pending = load_pruner_async(config) if config.prune and pruner is None and not gate_applies(config) else None
    t = time.perf_counter()
    images = [load_image(p, max_size=config.max_size) for p in (path0, path1)]
    t_load = _ms(t)
    t = time.perf_counter()
    feats = [extract_sift(im.image, max_keypoints=config.max_keypoints, rootsift=config.rootsift,
                          max_size=config.sift_max_size, contrast=config.sift_contrast, keep=config.sift_keep)
             for im in images]
    t_features = _ms(t)
    Ks = [resolve_intrinsics(im.path, f.image_size, K=K, scale=im.scale)
          for im, f, K in zip(images, feats, (K0, K1), strict=True)]
    pruner_ms = {}
    if pending is not None:
        pruner = pending.result()  # raises the loading's WeightsError / InputError
        pruner_ms["pruner_load"] = pending.load_ms
    elif config.prune and pruner is None:
        pruner = gated_pruner(config)
    res = match_features(feats[0], feats[1], Ks[0][0], Ks[1][0], config, pruner=pruner)
    res.K0_source, res.K1_source = Ks[0][1], Ks[1][1]
    res.paths = (str(path0), str(path1))
    res.scales = (images[0].scale, images[1].scale)
    res.timings_ms = {**pruner_ms, "load": t_load, "features": t_features, **res.timings_ms,
                      "total": _ms(t_total)}
    return res
