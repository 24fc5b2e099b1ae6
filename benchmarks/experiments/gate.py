"""The pipeline's two choices that decide between the network and the classical fit, measured on the validation
split: the gate (`sfmcli.pipeline.gate`: when the classical fit settles a pair and the pruner need not run) and
the choice between the pruned and the classical model (`Fitter.choice`).

    python -m benchmarks.experiments.gate run --sets data/val_images --seeds 0,1,2 --ratios 0.8,1.0 --out G.json
        [--weights W]
    python -m benchmarks.experiments.gate report G.json [--rule msac] [--gate 15,0.5]

`run` records, per validation pair, ratio and seed (cached features, one thread, the pruner always run): the
classical fit's inliers and its share of its matches, and the pose errors of the classical fit, of the pruned fit
(before the choice) and of the pipeline; and, for each choice rule of RULES, which model it keeps. `report` prints
the gate's curve (share of pairs pruned against AUC@5 / @10, means over the seeds) for each threshold pair, the
thresholds that keep both AUCs within 0.3 of always pruning at every ratio while pruning the fewest pairs, and the
choice rules' AUC@5 per collection beside the classical fit's (with runs that recorded the MSAC scores, also the
rules "msac+M" where the pruned model needs M more score than the classical one).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
from pathlib import Path

MIN_INLIERS = (15, 25, 40, 60, 80, 100, 150, 200, 300)
MIN_RATIOS = (0.0, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
RULES = ("weighted-msac", "msac")
MARGINS = (0.05, 0.1, 0.2, 0.4)  # "msac+M": the pruned model must beat the classical one's MSAC score by M


def _choices(fitter, pruned, rival) -> dict[str, str]:
    """Which model each rule of RULES keeps ("pruned" or "classical"): MSAC over all matches weighted by the
    pruner's probabilities, and unweighted (each or 1.5x the accepted matches). Unweighted MSAC over the union of the
    two models' inliers is the same rule: outside both inlier sets every MSAC term is zero."""
    from sfmcli import geometry
    from sfmcli.pipeline import UNPRUNED_MARGIN

    if rival is None or rival.model is None:
        return dict.fromkeys(RULES, "pruned")
    if pruned.model is None:
        return dict.fromkeys(RULES, "classical")
    a, b, thr, h = fitter.a, fitter.b, fitter.thr, fitter.homography
    w = fitter.res.prob.astype(float)
    wins = {"weighted-msac": (geometry.msac_score(rival.model, a, b, thr, h, w)
                              > geometry.msac_score(pruned.model, a, b, thr, h, w)),
            "msac": geometry.msac_score(rival.model, a, b, thr, h) > geometry.msac_score(pruned.model, a, b, thr, h)}
    margin = rival.accepted.sum() > UNPRUNED_MARGIN * pruned.accepted.sum()
    return {rule: "classical" if win or margin else "pruned" for rule, win in wins.items()}


def _scores(fitter, pruned, rival) -> dict[str, float]:
    """Unweighted MSAC scores and accepted-match counts of both models (None without one), so that `report` can
    try choice rules with a margin."""
    from sfmcli import geometry

    out = {}
    for name, fit in (("rival", rival), ("pruned", pruned)):
        ok = fit is not None and fit.model is not None
        out[f"{name}_msac"] = (geometry.msac_score(fit.model, fitter.a, fitter.b, fitter.thr, fitter.homography)
                               if ok else None)
        out[f"{name}_accepted"] = int(fit.accepted.sum()) if ok else None
    return out


def _margin_choice(r: dict, margin: float) -> str:
    """The choice with the pruned model needing `margin` more MSAC score than the classical one ("pruned" or
    "classical"), the accepted-count rule of `_choices` on top."""
    from sfmcli.pipeline import UNPRUNED_MARGIN

    if r.get("rival_msac") is None:
        return "pruned"
    if r.get("pruned_msac") is None:
        return "classical"
    win = r["rival_msac"] * (1.0 + margin) > r["pruned_msac"]
    return "classical" if win or r["rival_accepted"] > UNPRUNED_MARGIN * r["pruned_accepted"] else "pruned"


def model_error(fitter, model, R_gt, t_gt) -> float:
    """Pose error (deg) of an essential matrix: recover_pose on the matches it accepts; 180 without one."""
    from sfmcli import geometry

    if model is None:
        return 180.0
    R, t, _ = geometry.recover_pose(model, fitter.x0n, fitter.x1n,
                                    geometry.accepts(model, fitter.a, fitter.b, fitter.thr))
    return max(geometry.pose_error(R_gt, t_gt, R, t))


def run(args: argparse.Namespace) -> None:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    import dataclasses

    import torch

    from benchmarks.reproduce.targets import validation_collections
    from sfmcli import geometry, pipeline
    from sfmcli.datasets.pairs import read_pairs
    from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache

    torch.set_num_threads(1)
    base = pipeline.MatchConfig(gate=False, weights=args.weights)
    cache = FeatureCache.for_config(DEFAULT_CACHE_DIR, base)
    pruner = pipeline.load_pruner(base, warm=True)
    rows = []
    for name in validation_collections():
        folder = Path(args.sets) / name
        for pair in read_pairs(folder / "pairs_with_gt.txt"):
            f0, f1 = cache.get(folder / "images" / pair.name0), cache.get(folder / "images" / pair.name1)
            R_gt, t_gt = pair.T_0to1[:3, :3], pair.T_0to1[:3, 3]
            for ratio, seed in itertools.product((float(r) for r in args.ratios.split(",")),
                                                 (int(s) for s in args.seeds.split(","))):
                config = dataclasses.replace(base, ratio=ratio, seed=seed)
                res = pipeline.match_features(f0, f1, pair.K0, pair.K1, config, pruner=pruner)

                row = {"collection": name, "pair": f"{pair.name0} {pair.name1}", "ratio": ratio, "seed": seed}
                if res.prob is None:  # too few matches
                    rows.append({**row, "rival_inliers": 0, "rival_share": 0.0, "rival_err": 180.0,
                                 "pruned_err": 180.0, "pipeline_err": 180.0, "choice": {}})
                    continue
                fitter = pipeline.Fitter(res)
                rival = fitter.rival()
                pruned = fitter.pruned(res.pruned)
                pipe = 180.0 if res.R is None or res.t is None else max(geometry.pose_error(R_gt, t_gt, res.R,
                                                                                           res.t))
                rows.append({**row, "rival_inliers": 0 if rival is None else rival.num_inliers,
                             "rival_share": 0.0 if rival is None else rival.num_inliers / max(len(rival.idx), 1),
                             "rival_err": model_error(fitter, None if rival is None else rival.model, R_gt, t_gt),
                             "pruned_err": model_error(fitter, pruned.model, R_gt, t_gt), "pipeline_err": pipe,
                             "choice": _choices(fitter, pruned, rival), **_scores(fitter, pruned, rival)})
        print(name, len(rows), flush=True)
    Path(args.out).write_text(json.dumps(rows) + "\n")


def _auc(errors, threshold: float) -> float:
    from sfmcli.evaluation.metrics import pose_auc

    return 100.0 * pose_auc(errors, [threshold])[0]


def report(args: argparse.Namespace) -> None:
    import numpy as np

    rows = json.loads(Path(args.results).read_text())
    margins = MARGINS if any("rival_msac" in r for r in rows) else ()  # runs that recorded the MSAC scores
    for m in margins:
        for r in rows:
            r["choice"][f"msac+{m:g}"] = _margin_choice(r, m)
    for r in rows:  # the pipeline as if it chose by args.rule ("pipeline": as it ran)
        if args.rule != "pipeline":
            pick = r["choice"].get(args.rule, "pruned")
            r["pipeline_err"] = r["rival_err"] if pick == "classical" else r["pruned_err"]
    ratios = sorted({r["ratio"] for r in rows})
    seeds = sorted({r["seed"] for r in rows})

    def mean_auc(sel, errs, th):
        return float(np.mean([_auc([errs(r) for r in sel if r["seed"] == s], th) for s in seeds]))

    print("## the gate: share of pairs pruned and AUC@5 / @10 (means over seeds), per ratio\n")
    always = {q: [mean_auc([r for r in rows if r["ratio"] == q], lambda r: r["pipeline_err"], th) for th in (5, 10)]
              for q in ratios}
    classical = {q: [mean_auc([r for r in rows if r["ratio"] == q], lambda r: r["rival_err"], th) for th in (5, 10)]
                 for q in ratios}
    for q in ratios:
        print(f"ratio {q:g}: always {always[q][0]:.2f} / {always[q][1]:.2f}, classical fit alone "
              f"{classical[q][0]:.2f} / {classical[q][1]:.2f}")
    print("\n| min inliers | min share | " + " | ".join(f"ratio {q:g}: pruned % / AUC@5 / AUC@10" for q in ratios)
          + " |")
    print("| --- | --- | " + " | ".join("---" for _ in ratios) + " |")
    best = None
    for n_min, share_min in itertools.product(MIN_INLIERS, MIN_RATIOS):
        cells, ok, pruned_share = [], True, []
        for q in ratios:
            sel = [r for r in rows if r["ratio"] == q]
            opened = [not (r["rival_inliers"] >= n_min and r["rival_share"] >= share_min) for r in sel]

            def gated(r, o):
                return r["pipeline_err"] if o else r["rival_err"]

            a5 = float(np.mean([_auc([gated(r, o) for r, o in zip(sel, opened, strict=True) if r["seed"] == s], 5)
                                for s in seeds]))
            a10 = float(np.mean([_auc([gated(r, o) for r, o in zip(sel, opened, strict=True) if r["seed"] == s],
                                      10) for s in seeds]))
            share = 100.0 * float(np.mean(opened))
            pruned_share.append(share)
            ok &= a5 >= always[q][0] - 0.3 and a10 >= always[q][1] - 0.3
            cells.append(f"{share:.0f} / {a5:.2f} / {a10:.2f}")
        print(f"| {n_min} | {share_min:g} | " + " | ".join(cells) + " |")
        if ok and (best is None or np.mean(pruned_share) < best[0]):
            best = (float(np.mean(pruned_share)), n_min, share_min)
    print("\nfewest pairs pruned within 0.3 of always pruning at every ratio:",
          "none" if best is None else f"min inliers {best[1]}, min share {best[2]:g} ({best[0]:.1f} % pruned)")
    n_min, share_min = (args.gate or f"{best[1]},{best[2]}").split(",") if (args.gate or best) else (None, None)
    if n_min is not None:
        n_min, share_min = int(n_min), float(share_min)
        print(f"\n## the gated pipeline (min inliers {n_min}, min share {share_min:g}) against the classical fit, "
              "AUC@5 / @10 per collection\n")
        print("| collection | " + " | ".join(f"ratio {q:g}: classical / always / gated" for q in ratios) + " |")
        print("| --- | " + " | ".join("---" for _ in ratios) + " |")
        for name in [*dict.fromkeys(r["collection"] for r in rows), "all"]:
            cells = []
            for q in ratios:
                sel = [r for r in rows if r["ratio"] == q and (name == "all" or r["collection"] == name)]

                def gated(r):
                    settled = r["rival_inliers"] >= n_min and r["rival_share"] >= share_min
                    return r["rival_err"] if settled else r["pipeline_err"]

                vals = [mean_auc(sel, f, th) for th in (5, 10)
                        for f in (lambda r: r["rival_err"], lambda r: r["pipeline_err"], gated)]
                cells.append(" / ".join(f"{v:.2f}" for v in vals[:3]) + "; " + " / ".join(f"{v:.2f}" for v in vals[3:]))
            print(f"| {name} | " + " | ".join(cells) + " |")

    print("\n## the choice between the pruned and the classical model: AUC@5 per collection (means over seeds)\n")
    names = list(dict.fromkeys(r["collection"] for r in rows))
    rules = [*RULES, *(f"msac+{m:g}" for m in margins)]
    for q in ratios:
        print(f"ratio {q:g}\n")
        print("| collection | classical fit | " + " | ".join(rules) + " |")
        print("| --- | --- | " + " | ".join("---" for _ in rules) + " |")
        for name in [*names, "all"]:
            sel = [r for r in rows if r["ratio"] == q and (name == "all" or r["collection"] == name)]

            def chosen(r, rule):
                pick = r["choice"].get(rule, "pruned")
                return r["rival_err"] if pick == "classical" else r["pruned_err"]

            cells = [f"{mean_auc(sel, lambda r: r['rival_err'], 5):.2f}"]
            cells += [f"{mean_auc(sel, lambda r, rule=rule: chosen(r, rule), 5):.2f}" for rule in rules]
            print(f"| {name} | " + " | ".join(cells) + " |")
        print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--sets", required=True)
    r.add_argument("--seeds", default="0,1,2")
    r.add_argument("--ratios", default="0.8,1.0")
    r.add_argument("--out", required=True)
    r.add_argument("--weights", default=None, help="The pruner's weights (default: match's).")
    p = sub.add_parser("report")
    p.add_argument("results")
    p.add_argument("--rule", default="pipeline", choices=("pipeline", *RULES, *(f"msac+{m:g}" for m in MARGINS)),
                   help="The choice rule of the pipeline's errors (pipeline: as the run's pipeline chose).")
    p.add_argument("--gate", help="MIN_INLIERS,MIN_SHARE of the per-collection table (default: the curve's pick).")
    args = parser.parse_args()
    run(args) if args.cmd == "run" else report(args)


if __name__ == "__main__":
    main()
