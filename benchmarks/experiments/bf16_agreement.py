"""bf16 against fp32 inference of a pruner: on every pair, the share of matches whose kept / dropped decision
(`sfmcli.pipeline.keep_mask`: probability >= 0.5 or verified) is the same in both precisions, and of its two
parts (probability >= 0.5; verified against the network's E), the largest probability difference, the angle
between the two networks' essential matrices, and both forward times.

    python -m benchmarks.experiments.bf16_agreement --pairs ../shared/data/fountain-P11/pairs_with_gt.txt --ratio 0.8
    python -m benchmarks.experiments.bf16_agreement --hdf5 val.h5    # OANet-layout pairs, all their correspondences
    python -m benchmarks.experiments.bf16_agreement --hdf5 val.h5 --noise 1e-6

--noise EPS compares fp32 with fp32 on inputs scaled by (1 + EPS N(0, 1)) instead of bf16: how far any change
of the arithmetic, however small, moves the decisions of the fp32 network itself. Real pairs: SIFT
(--max-keypoints) and nearest-neighbour matches at --ratio, as `sfmcli match` makes them. Prints the summary;
--json writes it with the per-pair figures.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator

import numpy as np

from benchmarks.pair_args import add_pair_args, load_pairs
from sfmcli import geometry
from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache
from sfmcli.matching import match_nn
from sfmcli.pipeline import keep_mask
from sfmcli.pruner import Pruner, default_weights


def real_pairs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Iterator[tuple[str, np.ndarray]]:
    """(name, x (M, 4) normalised matches) of the --pairs / --cameras pairs."""
    pairs, images = load_pairs(parser, args)
    cache = FeatureCache(DEFAULT_CACHE_DIR, args.max_keypoints)
    for p in pairs:
        f0, f1 = cache.get(images / p.name0), cache.get(images / p.name1)
        m = match_nn(f0.descriptors, f1.descriptors, ratio=args.ratio).pairs
        x0 = geometry.normalize_keypoints(np.asarray(f0.keypoints)[m[:, 0]], p.K0)
        x1 = geometry.normalize_keypoints(np.asarray(f1.keypoints)[m[:, 1]], p.K1)
        yield f"{p.name0} {p.name1}", np.concatenate([x0, x1], 1).astype(np.float32)


def h5_pairs(path: str) -> Iterator[tuple[str, np.ndarray]]:
    """(index, xs (N, 4)) of an OANet-layout file."""
    from sfmcli.datasets.oanet_h5 import OANetH5

    ds = OANetH5(path)
    for i in range(len(ds)):
        yield str(i), ds[i]["xs"]


def e_angle_deg(E0: np.ndarray | None, E1: np.ndarray | None) -> float:
    """Angle between two essential matrices as unit 9-vectors, sign-free (180 when either is missing)."""
    if E0 is None or E1 is None:
        return 180.0
    a, b = E0.ravel() / np.linalg.norm(E0), E1.ravel() / np.linalg.norm(E1)
    return float(np.degrees(np.arccos(min(1.0, abs(float(a @ b))))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_pair_args(parser, ratio=0.8)
    parser.add_argument("--hdf5", help="OANet-layout pairs instead of --pairs / --cameras.")
    parser.add_argument("--variant", default="full", help="Shipped weights of this variant (or --weights).")
    parser.add_argument("--weights")
    parser.add_argument("--noise", type=float, help="Compare with fp32 on noisy inputs instead of bf16.")
    parser.add_argument("--json", dest="json_path")
    args = parser.parse_args()
    weights = args.weights or default_weights(args.variant)
    pruners = {"fp32": Pruner(weights, "cpu", "fp32"),
               "bf16": Pruner(weights, "cpu", "fp32" if args.noise else "bf16")}
    rng = np.random.default_rng(0)
    rows, same, total = [], 0, 0
    for name, x in (h5_pairs(args.hdf5) if args.hdf5 else real_pairs(parser, args)):
        if len(x) < 8:
            continue
        inputs = {"fp32": x, "bf16": x * (1 + args.noise * rng.standard_normal(x.shape)).astype(np.float32)
                  if args.noise else x}
        out, ms = {}, {}
        for p, pruner in pruners.items():
            t0 = time.perf_counter()
            out[p] = pruner.predict(inputs[p])
            ms[p] = (time.perf_counter() - t0) * 1e3
        keep = {p: keep_mask(o.prob, o.verified) for p, o in out.items()}
        agree = int((keep["fp32"] == keep["bf16"]).sum())
        same, total = same + agree, total + len(x)
        rows.append({"pair": name, "matches": len(x), "agree": agree,
                     "agree_prob": int(((out["fp32"].prob >= 0.5) == (out["bf16"].prob >= 0.5)).sum()),
                     "agree_verified": int((out["fp32"].verified == out["bf16"].verified).sum()),
                     "max_prob_diff": float(np.abs(out["fp32"].prob - out["bf16"].prob).max()),
                     "E_angle_deg": e_angle_deg(out["fp32"].model, out["bf16"].model),
                     "kept_fp32": int(keep["fp32"].sum()), "kept_bf16": int(keep["bf16"].sum()),
                     "ms_fp32": ms["fp32"], "ms_bf16": ms["bf16"]})
    angles = np.array([r["E_angle_deg"] for r in rows])
    summary = {"source": args.hdf5 or args.pairs or args.cameras, "ratio": None if args.hdf5 else args.ratio,
               "against": f"fp32, input noise {args.noise:g}" if args.noise else "bf16",
               "weights": str(weights), "pairs": len(rows), "matches": total, "agreement_pct": 100 * same / total,
               "prob_agreement_pct": 100 * sum(r["agree_prob"] for r in rows) / total,
               "verified_agreement_pct": 100 * sum(r["agree_verified"] for r in rows) / total,
               "worst_pair_agreement_pct": min(100 * r["agree"] / r["matches"] for r in rows),
               "max_prob_diff": max(r["max_prob_diff"] for r in rows),
               "median_E_angle_deg": float(np.median(angles)), "max_E_angle_deg": float(angles.max()),
               "median_ms": {p: float(np.median([r[f"ms_{p}"] for r in rows])) for p in pruners}}
    for k, v in summary.items():
        print(f"{k:26s} {v:.4g}" if isinstance(v, float) else f"{k:26s} {v}")
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump({**summary, "per_pair": rows}, f, indent=2)


if __name__ == "__main__":
    main()
