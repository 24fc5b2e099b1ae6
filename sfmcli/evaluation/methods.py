"""The methods both benchmarks compare, and how each one runs on a pair.

Names (`--methods a,b,c`):
  `ransac`, `magsac` (MAGSAC++), `gc-ransac` (OpenCV USAC_ACCURATE), `poselib` (PoseLib's LO-RANSAC with
  refinement): robust estimation on all NN matches;
  `gms+magsac`: GMS motion-statistics filtering (cv2.xfeatures2d.matchGMS) of the NN matches, then MAGSAC++;
  `sfmamba`: the shipped SFMambaNet pruner with its own weighted eight-point / DLT model and full-size
  verification (pipeline estimator "none"); `sfmamba+magsac`, `sfmamba+gc-ransac`, `sfmamba+ransac`,
  `sfmamba+poselib`: robust estimation on the pruner's kept matches; `sfmamba+irls`: the network's model and
  fits of its most probable matches, refined by reweighted and robust non-linear least squares (deterministic, no
  sampling); any other variant `NAME` / `NAME+ESTIMATOR` with weights `weights/NAME.pt` (e.g. the ablation
  configs `baseline`, `sigm`, `lsga`) or given by `--weights NAME=PATH`;
  `auto`: the product's default pipeline (`sfmcli match`'s): the gate, and the shipped pruner + PoseLib on the
  pairs it opens (the `sfmamba+...` methods run the pruner on every pair);
  `oracle`: a ceiling, not a method: PoseLib on the matches within ORACLE_PX pixels (Sampson) of the
  ground-truth epipolar geometry, i.e. what a perfect pruner would give on the same matches (only with ground
  truth).

Every method maps onto `sfmcli.pipeline.MatchConfig` (prune, estimator, weights) and runs through
`match_features` (given correspondences: `prune_and_estimate`); one Pruner is loaded per variant and reused
for every pair.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sfmcli.errors import InputError, SfmcliError
from sfmcli.features import Features
from sfmcli.matching import Matches, match_nn
from sfmcli.pipeline import MIN_MATCHES, MatchConfig, MatchResult, match_features, prune_and_estimate

CLASSICAL = ("ransac", "magsac", "gc-ransac", "poselib")  # the robust estimators (geometry.METHODS) alone
GMS = "gms+magsac"
NETWORK = "sfmamba"  # the shipped final model (variant "full")
IRLS = "irls"  # the network's model refined without sampling (`NAME+irls`)
ORACLE = "oracle"  # PoseLib on the ground truth's inliers: the ceiling of a perfect pruner on the same matches
AUTO = "auto"  # the default pipeline: the gate, then the shipped pruner + PoseLib where it opens
ORACLE_PX = 2.0  # the oracle's inliers: Sampson distance to the ground-truth epipolar geometry below this, in pixels


@dataclass(frozen=True)
class Method:
    """One row of a benchmark table: `name` as the user wrote it, robust `estimator` ("none" = the
    network's own model), network `variant` (None for classical methods), `weights` (checkpoint path, None
    for classical methods) and whether GMS filters the matches first."""

    name: str
    estimator: str
    variant: str | None = None
    weights: Path | None = None
    gms: bool = False
    oracle: bool = False
    gate: bool = False

    @property
    def is_network(self) -> bool:
        return self.variant is not None


def parse_weights(specs: Sequence[str]) -> dict[str, Path]:
    """`--weights NAME=PATH` values -> {NAME: PATH}; InputError for a malformed value or a missing file."""
    out: dict[str, Path] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        name, path = name.strip(), path.strip()
        if not sep or not name or not path:
            raise InputError(f"--weights expects NAME=PATH (e.g. sfmamba=ckpt.pt), got {spec!r}")
        if not Path(path).expanduser().is_file():
            raise InputError(f"--weights {name}={path}: file not found")
        out[name] = Path(path).expanduser()
    return out


def _shipped_variants() -> list[str]:
    """Variant names that have a checkpoint in one of the pruner's weights folders (no torch import)."""
    from sfmcli.pruner import weights_dirs

    return sorted({p.stem for d in weights_dirs() if d.is_dir() for p in d.glob("*.pt")})


def _variant_weights(variant: str, method: str, weights: dict[str, Path]) -> Path:
    """Checkpoint of network `variant`: --weights override, else the shipped weights/<variant>.pt."""
    from sfmcli.model.config import VARIANTS
    from sfmcli.pruner import DEFAULT_VARIANT, default_weights

    if variant in weights:
        return weights[variant]
    shipped = DEFAULT_VARIANT if variant == NETWORK else variant
    try:
        return default_weights(shipped)
    except SfmcliError:
        if variant != NETWORK and variant not in VARIANTS:
            raise InputError(f"unknown method {method!r}: choose from {', '.join(known_methods())} or give "
                             f"weights with --weights {variant}=PATH") from None
        raise InputError(f"method {method!r} needs weights: no shipped {shipped}.pt found; pass "
                         f"--weights {variant}=PATH") from None


def known_methods() -> list[str]:
    """Method names usable without --weights (classical ones, GMS, and networks with shipped weights)."""
    shipped = _shipped_variants()
    nets = [NETWORK] * ("full" in shipped) + [v for v in shipped if v != "full"]
    return [*CLASSICAL, GMS, ORACLE, *([AUTO] if NETWORK in nets else []), *nets,
            *(f"{n}+{e}" for n in nets for e in ("magsac", "gc-ransac", "poselib", IRLS))]


def parse_method(name: str, weights: dict[str, Path] | None = None) -> Method:
    """One method name -> Method (resolving network weights); InputError for unknown names."""
    name = name.strip()
    if name in CLASSICAL:
        return Method(name, name)
    if name == GMS:
        return Method(name, "magsac", gms=True)
    if name == ORACLE:
        return Method(name, "poselib", oracle=True)
    if name == AUTO:
        return Method(name, "poselib", NETWORK, _variant_weights(NETWORK, name, weights or {}), gate=True)
    variant, estimator = name, "none"
    for est in (*CLASSICAL, IRLS):
        if name.endswith(f"+{est}") and len(name) > len(est) + 1:
            variant, estimator = name[: -len(est) - 1], est
            break
    if variant.startswith("gms") or variant in CLASSICAL:
        raise InputError(f"unknown method {name!r}: choose from {', '.join(known_methods())}")
    return Method(name, estimator, variant, _variant_weights(variant, name, weights or {}))


def parse_methods(text: str, weights: dict[str, Path] | None = None) -> list[Method]:
    """`--methods a,b,c` -> list of Method, in order, without duplicates; InputError when empty or unknown."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise InputError("--methods is empty; give a comma-separated list such as magsac,sfmamba")
    methods = [parse_method(n, weights) for n in dict.fromkeys(names)]
    unused = sorted(set(weights or {}) - {m.variant for m in methods})
    if unused:
        raise InputError(f"--weights {unused[0]}=...: no method in --methods uses variant {unused[0]!r}")
    return methods


def gms_filter(feat0: Features, feat1: Features, idx0: np.ndarray, idx1: np.ndarray) -> np.ndarray:
    """GMS (cv2.xfeatures2d.matchGMS, no rotation/scale grids) verdict (M,) bool on matches idx0 -> idx1."""
    import cv2

    def keypoints(f: Features) -> list:
        return [cv2.KeyPoint(float(x), float(y), float(s), float(a))
                for (x, y), s, a in zip(f.keypoints, f.sizes, f.angles, strict=True)]

    matches = [cv2.DMatch(int(i), int(j), 0.0) for i, j in zip(idx0, idx1, strict=True)]
    if not matches:
        return np.zeros(0, bool)
    kept = cv2.xfeatures2d.matchGMS(tuple(feat0.image_size), tuple(feat1.image_size), keypoints(feat0),
                                    keypoints(feat1), matches, withRotation=False, withScale=False)
    keep = {(m.queryIdx, m.trainIdx) for m in kept}
    return np.array([(int(i), int(j)) in keep for i, j in zip(idx0, idx1, strict=True)], bool)


def oracle_inliers(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Matches kp0[i] <-> kp1[i] ((M,2) pixels) within ORACLE_PX pixels (Sampson distance, in normalised units times
    the mean focal length) of the ground-truth essential matrix E (3,3): (M,) bool."""
    from sfmcli import geometry

    x0, x1 = geometry.normalize_keypoints(kp0, K0), geometry.normalize_keypoints(kp1, K1)
    return np.sqrt(geometry.sampson_distance(x0, x1, E)) * geometry.mean_focal(K0, K1) < ORACLE_PX


class SharedForward:
    """A Pruner whose last forward is reused when the same correspondences come again, so the network methods of
    one pair (the same matches and weights) run the network once. Its outputs are read-only. `reused_ms` is the
    duration of the forward that the last `predict` reused (0 when it ran the network); `forwards` counts runs."""

    def __init__(self, pruner):
        self.pruner = pruner
        self.cfg = pruner.cfg
        self.forwards = 0
        self.reused_ms = 0.0
        self._last: tuple | None = None  # (x, geometry, side, verify_threshold, output, ms)

    def predict(self, x: np.ndarray, geometry: str = "essential", side: np.ndarray | None = None,
                verify_threshold: float | None = None):
        """`Pruner.predict`, or its previous output when called again with equal arguments."""
        last = self._last
        if (last is not None and last[1] == geometry and last[3] == verify_threshold
                and np.array_equal(last[0], x) and (side is None) == (last[2] is None)
                and (side is None or np.array_equal(last[2], side))):
            self.reused_ms = last[5]
            return last[4]
        start = time.perf_counter()
        out = self.pruner.predict(x, geometry=geometry, side=side, verify_threshold=verify_threshold)
        ms = (time.perf_counter() - start) * 1000.0
        for a in (out.prob, out.model, out.verified, out.kept, out.residual):
            if a is not None:
                a.flags.writeable = False
        self._last = (np.array(x), geometry, None if side is None else np.array(side), verify_threshold, out, ms)
        self.forwards += 1
        self.reused_ms = 0.0
        return out


class MethodRunner:
    """Runs methods on pairs with shared settings `base` (a MatchConfig: keypoints, ratio, threshold, seed,
    geometry, device, precision). Pruners are loaded lazily, once per checkpoint. The methods of a pair share its
    NN matches (`nn_matches`) and, per checkpoint, the network's forward (`SharedForward`)."""

    def __init__(self, base: MatchConfig):
        base.validate()
        self.base = base
        self._pruners: dict[Path, SharedForward] = {}
        self._nn: tuple | None = None  # (feat0, feat1, Matches, ms) of the last pair
        self._nn_reused_ms = 0.0

    def nn_matches(self, feat0: Features, feat1: Features) -> Matches:
        """The NN matches of feat0 -> feat1 (the base ratio / mutual), read-only, computed once for the methods of
        a pair (the same two Features objects)."""
        last = self._nn
        if last is not None and last[0] is feat0 and last[1] is feat1:
            self._nn_reused_ms = last[3]
            return last[2]
        start = time.perf_counter()
        nn = match_nn(feat0.descriptors, feat1.descriptors, ratio=self.base.ratio, mutual=self.base.mutual)
        for a in (nn.idx0, nn.idx1, nn.ratio, nn.mutual):
            a.flags.writeable = False
        self._nn = (feat0, feat1, nn, (time.perf_counter() - start) * 1000.0)
        self._nn_reused_ms = 0.0
        return nn

    def config(self, method: Method) -> MatchConfig:
        """The MatchConfig of `method`: base settings with its prune / gate / estimator / weights."""
        return dataclasses.replace(self.base, estimator=method.estimator, prune=method.is_network, gate=method.gate,
                                   weights=None if method.weights is None else str(method.weights))

    def pruner(self, method: Method) -> SharedForward | None:
        """The loaded pruner of a network method (None for classical methods), for one run: its `reused_ms`
        starts at 0."""
        if method.weights is None:
            return None
        if method.weights not in self._pruners:
            from sfmcli.pruner import Pruner

            self._pruners[method.weights] = SharedForward(Pruner(method.weights, self.base.device,
                                                                 self.base.precision))
        pruner = self._pruners[method.weights]
        pruner.reused_ms = 0.0
        return pruner

    def reused_ms(self, method: Method) -> float:
        """How long the work took that `method`'s last `match` reused from an earlier method of the pair (the NN
        matches, the forward; 0 if none), so that its time can be counted as if it had run alone."""
        pruner = self._pruners.get(method.weights) if method.weights is not None else None
        return self._nn_reused_ms + (0.0 if pruner is None else pruner.reused_ms)

    def match(self, method: Method, feat0: Features, feat1: Features, K0: np.ndarray,
              K1: np.ndarray, gt_E: np.ndarray | None = None) -> MatchResult:
        """Run `method` on two feature sets (K0, K1 (3,3): intrinsics, or `geometry.image_size_K` for
        homographies; `gt_E` (3,3) the ground-truth essential matrix, which the oracle needs). For GMS and the
        oracle the result lists all NN matches with only the filter's survivors eligible as inliers, so inlier
        recall is measured against the same putative set as the other methods."""
        config = self.config(method)
        nn = self.nn_matches(feat0, feat1)
        if not (method.gms or method.oracle):
            return match_features(feat0, feat1, K0, K1, config, pruner=self.pruner(method), matches=nn)
        if method.oracle:
            if gt_E is None:
                raise InputError("method oracle needs ground-truth poses (pose-eval)")
            keep = oracle_inliers(feat0.keypoints[nn.idx0], feat1.keypoints[nn.idx1], K0, K1, gt_E)
        else:
            keep = gms_filter(feat0, feat1, nn.idx0, nn.idx1)
        res = match_correspondences(feat0.keypoints[nn.idx0[keep]], feat1.keypoints[nn.idx1[keep]], K0, K1,
                                    config, ratio=nn.ratio[keep],
                                    image_sizes=(tuple(feat0.image_size), tuple(feat1.image_size)))
        inliers = np.zeros(len(nn), bool)
        inliers[np.flatnonzero(keep)[res.inliers]] = True
        res.keypoints0, res.keypoints1 = np.asarray(feat0.keypoints, np.float64), np.asarray(feat1.keypoints,
                                                                                           np.float64)
        res.matches, res.ratio, res.inliers = nn.pairs, nn.ratio, inliers
        return res

    def match_normalised(self, method: Method, x: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                         ratio: np.ndarray | None = None, gt_E: np.ndarray | None = None,
                         keypoint_changes: tuple[np.ndarray, np.ndarray] | None = None) -> MatchResult:
        """Run `method` on given correspondences x (N,4) in normalised coordinates [x0n, y0n, x1n, y1n] of
        cameras K0, K1 (an OANet dump) with their ratio-test values `ratio` (N,) and, where the dump has them,
        orientation changes and log size ratios (`keypoint_changes`); the pixel threshold is converted with the
        stored focal lengths. The oracle needs `gt_E` (3,3)."""
        if method.gms:
            raise InputError(f"{method.name} needs keypoint sizes and images; it cannot run on --hdf5 "
                             "correspondences")
        self._nn_reused_ms = 0.0
        x = np.asarray(x, np.float64).reshape(-1, 4)
        kp0 = x[:, :2] * np.diag(K0)[:2] + K0[:2, 2]
        kp1 = x[:, 2:] * np.diag(K1)[:2] + K1[:2, 2]
        if not method.oracle:
            return match_correspondences(kp0, kp1, K0, K1, self.config(method), pruner=self.pruner(method),
                                         ratio=ratio, keypoint_changes=keypoint_changes)
        keep = oracle_inliers(kp0, kp1, K0, K1, gt_E)
        res = match_correspondences(kp0[keep], kp1[keep], K0, K1, self.config(method))
        inliers = np.zeros(len(x), bool)
        inliers[np.flatnonzero(keep)[res.inliers]] = True
        m = len(x)
        res.keypoints0, res.keypoints1, res.inliers = kp0, kp1, inliers
        res.matches = np.stack([np.arange(m), np.arange(m)], axis=1)
        res.ratio = np.ones(m, np.float32) if ratio is None else np.asarray(ratio, np.float32).reshape(m)
        return res


def match_correspondences(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                          config: MatchConfig, pruner=None, ratio: np.ndarray | None = None,
                          image_sizes: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0)),
                          keypoint_changes: tuple[np.ndarray, np.ndarray] | None = None) -> MatchResult:
    """Prune (if config.prune) and estimate on given correspondences kp0[i] <-> kp1[i] ((M,2) pixels) with
    `pipeline.prune_and_estimate`. `ratio` (M,) ratio-test values for pruners trained with that side
    information (ones when None), `keypoint_changes` their orientation changes and log size ratios for pruners
    trained with those. Returns a MatchResult whose `matches` are (i, i).
    """
    kp0, kp1 = np.asarray(kp0, np.float64).reshape(-1, 2), np.asarray(kp1, np.float64).reshape(-1, 2)
    m = len(kp0)
    res = MatchResult(status="ok", config=config, keypoints0=kp0, keypoints1=kp1, K0=np.asarray(K0, np.float64),
                      K1=np.asarray(K1, np.float64), image_sizes=image_sizes,
                      matches=np.stack([np.arange(m), np.arange(m)], axis=1),
                      ratio=np.ones(m, np.float32) if ratio is None else np.asarray(ratio, np.float32).reshape(m),
                      inliers=np.zeros(m, bool), keypoint_changes=keypoint_changes)
    if m < MIN_MATCHES:
        res.status = f"too few matches ({m} < {MIN_MATCHES})"
        return res
    return prune_and_estimate(res, pruner)
