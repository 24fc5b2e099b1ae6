"""`sfmcli hpatches-eval`: homography accuracy (mean corner error <= 3/5/10 px) of several methods on an
HPatches-layout folder, overall and per illumination / viewpoint split."""

from __future__ import annotations

import time

import click

from sfmcli.cli.pose_eval import (
    consoles,
    eval_options,
    feature_cache,
    fmt,
    resolve_methods,
    run_with_progress,
    write_outputs,
)


@click.command("hpatches-eval")
@click.argument("root", type=click.Path())
@click.option("--sequences", default=None,
              help="Comma-separated sequence names or prefixes to keep (e.g. i_,v_bird) [default: all].")
@click.option("--max-keypoints", default=4000, show_default=True, help="SIFT keypoints per image.")
@click.option("--ratio", default=1.0, show_default=True, help="Ratio test (1.0 = plain nearest neighbour).")
@click.option("--threshold", default=3.0, show_default=True, help="Robust estimator inlier threshold (px).")
@eval_options
def command(root: str, sequences: str | None, max_keypoints: int, ratio: float, threshold: float,
            sift_max_size: int | None, sift_contrast: float, sift_keep: str, methods: str | None,
            weights_specs: tuple[str, ...], confidence: float, max_iters: int, seed: int, pruned_only: bool,
            reverify: bool, prosac: bool, device: str, precision: str, cache_dir: str | None, use_cache: bool,
            json_path: str | None, csv_path: str | None, plot_path: str | None, workers: int | None) -> None:
    """HPatches homography benchmark on ROOT (hpatches-sequences-release layout: i_*/v_* folders with
    1.ppm..6.ppm and H_1_2..H_1_6).

    For each pair (1, k) and method: a homography from top-k SIFT + NN matches, and the mean distance of
    image 1's four corners warped by it and by the ground truth; no homography counts as a failure.
    """
    from rich.table import Table

    from sfmcli.datasets.hpatches import load_hpatches
    from sfmcli.evaluation.hpatches import evaluate_hpatches
    from sfmcli.evaluation.methods import MethodRunner
    from sfmcli.pipeline import MatchConfig

    console, err = consoles()
    patterns = [s.strip() for s in sequences.split(",") if s.strip()] if sequences else None
    pairs = load_hpatches(root, patterns)
    method_list = resolve_methods(methods, weights_specs, images=True)
    runner = MethodRunner(MatchConfig(max_keypoints=max_keypoints, sift_max_size=sift_max_size,
                                      sift_contrast=sift_contrast, sift_keep=sift_keep, ratio=ratio,
                                      threshold_px=threshold, confidence=confidence, max_iters=max_iters, seed=seed,
                                      device=device, precision=precision, geometry="homography",
                                      pruned_only=pruned_only,
                                      reverify=reverify, prosac=prosac))
    cache = feature_cache(cache_dir, not use_cache, runner.base)
    start = time.perf_counter()
    report = run_with_progress(err, len(pairs), "hpatches-eval",
                               lambda advance: evaluate_hpatches(pairs, method_list, runner, cache, advance,
                                                                 workers))
    elapsed = time.perf_counter() - start

    n_seq = len({p.sequence for p in pairs})
    table = Table(title=f"hpatches-eval: {root} ({n_seq} sequences, {len(pairs)} pairs, "
                        f"{max_keypoints} SIFT, ratio {ratio})")
    columns = ["method", "@3px", "@5px", "@10px", "i @3", "i @5", "i @10", "v @3", "v @5", "v @10", "fail",
               "ms/pair"]
    for col in columns:
        table.add_column(col, justify="left" if col == "method" else "right")
    for m in method_list:
        s = report.summary(m.name)
        cells = [fmt(part[f"acc@{t}"]) for part in (s, s["i"], s["v"]) for t in (3, 5, 10)]
        table.add_row(m.name, *cells, str(s["failures"]), fmt(s["time_ms"]))
    console.print(table)
    console.print(f"{len(pairs)} pairs in {elapsed:.1f} s, features: {cache.hits} cached / {cache.misses} "
                  "extracted (accuracy in %)")
    write_outputs(report, console, json_path, csv_path, plot_path, list(range(1, 11)),
                  "corner error threshold (px)", "accuracy (%)", "HPatches homography estimation", runner.base)
