"""`sfmcli pose-eval`: relative-pose benchmark (AUC, mAP, median error, inlier P/R/F1) of several methods on
image pairs with ground truth or on an OANet HDF5 dump. Also holds the options and output helpers that
`sfmcli hpatches-eval` shares."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import click

from sfmcli.cli.match_pairs import SIFT_MAX_SIZE_OPTION, sift_contrast_option, sift_keep_option
from sfmcli.cli.options import DEVICE_CHOICES, output_file, precision_option
from sfmcli.errors import InputError

CLASSICAL_DEFAULT = "ransac,magsac,gc-ransac,poselib"
NETWORK_DEFAULT = "sfmamba,sfmamba+magsac,sfmamba+gc-ransac,sfmamba+poselib"


def eval_options(fn: Callable) -> Callable:
    """Options common to both benchmarks: methods, weights, estimator settings, cache and outputs."""
    options = [
        SIFT_MAX_SIZE_OPTION,
        sift_contrast_option(),
        sift_keep_option(),
        click.option("--methods", default=None,
                     help="Comma-separated methods: ransac, magsac, gc-ransac, poselib, gms+magsac, oracle (a ceiling: "
                          "PoseLib on the ground truth's inliers), sfmamba, "
                          "sfmamba+magsac, sfmamba+gc-ransac, sfmamba+poselib, or VARIANT[+ESTIMATOR] with weights "
                          f"[default: {CLASSICAL_DEFAULT}, plus gms+magsac for images and "
                          f"{NETWORK_DEFAULT} when shipped weights are installed]"),
        click.option("--weights", "weights_specs", multiple=True, metavar="NAME=PATH",
                     help="Checkpoint for network variant NAME (repeatable), e.g. sfmamba=my.pt."),
        click.option("--confidence", default=0.99999, show_default=True,
                     help="Robust estimator confidence (SuperGlue's evaluation value)."),
        click.option("--max-iters", default=10000, show_default=True, help="Robust estimator iterations."),
        click.option("--seed", default=0, show_default=True,
                     help="Seed of the robust estimators (PoseLib's seed; MAGSAC++ and GC-RANSAC get their input "
                          "shuffled when it is non-zero)."),
        click.option("--pruned-only", is_flag=True,
                     help="Network+estimator methods keep only the models from the pruned matches (as papers "
                          "evaluate); default: the pipeline of match, where the model from all matches competes."),
        click.option("--reverify/--no-reverify", default=True, show_default=True,
                     help="Network+estimator methods re-verify all matches against their model (as match does)."),
        click.option("--prosac/--no-prosac", default=True, show_default=True,
                     help="Network+PoseLib methods sample their essential-matrix fits by PROSAC, best pruner "
                          "probability first, as match does (--no-prosac: uniform samples)."),
        click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True,
                     help="Pruner device: auto (CUDA when available), cpu or cuda."),
        precision_option,
        click.option("--cache-dir", type=click.Path(file_okay=False), default=None,
                     help="Feature cache folder [default: ~/.cache/sfmcli/features]."),
        click.option("--cache/--no-cache", "use_cache", default=True, show_default=True,
                     help="Read and write cached features."),
        click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, callback=output_file,
                     help="Write the summary as JSON."),
        click.option("--csv", "csv_path", type=click.Path(dir_okay=False), default=None, callback=output_file,
                     help="Write per-pair results as CSV."),
        click.option("--plot", "plot_path", type=click.Path(dir_okay=False), default=None, callback=output_file,
                     help="Write a PNG of the cumulative curves."),
        click.option("--workers", type=int, default=None, show_default="the CPUs this process may use",
                     help="Pairs evaluated in parallel, in single-threaded worker processes; the figures do not "
                          "depend on it."),
    ]
    for option in reversed(options):
        fn = option(fn)
    return fn


def resolve_methods(text: str | None, weights_specs: tuple[str, ...], images: bool):
    """Parse --methods / --weights; the default is the classical methods (+ GMS with images) and the
    shipped network methods when their weights are installed."""
    from sfmcli.evaluation.methods import GMS, NETWORK, known_methods, parse_methods, parse_weights

    weights = parse_weights(weights_specs)
    if text is None:
        text = CLASSICAL_DEFAULT + (f",{GMS}" if images else "")
        if NETWORK in known_methods() or NETWORK in weights:
            text += "," + NETWORK_DEFAULT
    return parse_methods(text, weights)


def feature_cache(cache_dir: str | None, no_cache: bool, config):
    """The FeatureCache the options ask for, extracting as MatchConfig `config` says."""
    from sfmcli.evaluation.cache import DEFAULT_CACHE_DIR, FeatureCache

    if no_cache and cache_dir is not None:
        raise InputError("--no-cache and --cache-dir exclude each other")
    return FeatureCache.for_config(None if no_cache else (cache_dir or DEFAULT_CACHE_DIR), config)


def run_with_progress(console, total: int, description: str, fn: Callable):
    """Call fn(advance) under a rich progress bar of `total` steps; returns fn's result."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=True) as progress:
        task = progress.add_task(description, total=total)
        return fn(lambda: progress.advance(task))


SETTINGS = ("geometry", "max_keypoints", "sift_max_size", "sift_contrast", "sift_keep", "ratio", "threshold_px",
            "confidence", "max_iters", "seed",
            "reverify", "pruned_only", "prosac", "precision")


def write_outputs(report, console, json_path: str | None, csv_path: str | None, plot_path: str | None,
                  plot_xs: list[float], xlabel: str, ylabel: str, title: str, config) -> None:
    """Write the report's JSON summary (with the SETTINGS of the runs' MatchConfig `config`), per-pair CSV and
    curve plot where asked, and say where."""
    from sfmcli.evaluation import plot_curves, write_csv, write_json

    if json_path:
        write_json(json_path, {**report.to_json(), "settings": {k: getattr(config, k) for k in SETTINGS}})
        console.print(f"Wrote {json_path}")
    if csv_path:
        write_csv(csv_path, *report.csv_rows())
        console.print(f"Wrote {csv_path}")
    if plot_path:
        plot_curves(plot_path, plot_xs, report.curves(plot_xs), xlabel, ylabel, title)
        console.print(f"Wrote {plot_path}")


def consoles():
    """(stdout console for tables, at least 132 columns when not a terminal; stderr console for progress)."""
    from rich.console import Console

    out = Console()
    if not out.is_terminal:
        out = Console(width=max(out.width, 132))
    return out, Console(stderr=True)


def fmt(value: float, digits: int = 1) -> str:
    """A table cell: fixed digits, '-' for nan / None."""
    return "-" if value is None or value != value else f"{value:.{digits}f}"


@click.command("pose-eval")
@click.option("--pairs", "pairs_file", type=click.Path(dir_okay=False), default=None,
              help="pairs_with_gt.txt (SuperGlue/LoFTR format: name0 name1 rot0 rot1 K0 K1 T_0to1).")
@click.option("--images", type=click.Path(file_okay=False), default=None,
              help="Folder of the images named in --pairs [default: images/ beside the pairs file, else its "
                   "folder].")
@click.option("--cameras", "cameras_file", type=click.Path(dir_okay=False), default=None,
              help="cameras.txt with ground-truth cameras (instead of --pairs): evaluate every pair of its images "
                   "whose index gap is within --min-gap/--max-gap.")
@click.option("--min-gap", default=1, show_default=True, help="With --cameras: smallest index gap of a pair.")
@click.option("--max-gap", type=int, default=None, help="With --cameras: largest index gap [default: any].")
@click.option("--hdf5", "hdf5_file", type=click.Path(dir_okay=False), default=None,
              help="OANet-layout HDF5 dump of correspondences (instead of --pairs).")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Evaluate only the first N pairs.")
@click.option("--max-keypoints", default=2000, show_default=True, help="SIFT keypoints per image.")
@click.option("--ratio", default=0.8, show_default=True, help="Ratio test (1.0 = plain nearest neighbour).")
@click.option("--mutual/--no-mutual", default=False, show_default=True,
              help="Keep mutual nearest neighbours only (COLMAP's cross-check).")
@click.option("--one-to-one/--no-one-to-one", default=True, show_default=True,
              help="Drop a match whose keypoint location a lower-ratio match already uses, in either image (SIFT "
                   "repeats a location per orientation); images only, not --hdf5.")
@click.option("--rival-ratio", type=click.FloatRange(0, 1, min_open=True), default=0.8, show_default=True,
              help="Ratio test of the classical fit that competes with the pruned model in the network methods.")
@click.option("--threshold", default=1.0, show_default=True,
              help="Inlier threshold in pixels (divided by the mean focal length for E).")
@eval_options
def command(pairs_file: str | None, images: str | None, cameras_file: str | None, min_gap: int,
            max_gap: int | None, hdf5_file: str | None, limit: int | None,
            max_keypoints: int, ratio: float, mutual: bool, one_to_one: bool, rival_ratio: float, threshold: float,
            sift_max_size: int | None, sift_contrast: float,
            sift_keep: str, methods: str | None,
            weights_specs: tuple[str, ...], confidence: float, max_iters: int, seed: int, pruned_only: bool,
            reverify: bool, prosac: bool, device: str, precision: str, cache_dir: str | None, use_cache: bool,
            json_path: str | None, csv_path: str | None, plot_path: str | None, workers: int | None) -> None:
    """Relative-pose benchmark of several methods on --pairs + --images, --cameras + --images or --hdf5.

    Pose error = max(rotation, translation-direction) angle in degrees (180 on failure). Reports AUC@5/10/20
    (SuperGlue), mAP@5/10/20 (OANet), the median error, and mean inlier precision / recall / F1 against
    labels from the ground truth (symmetric epipolar distance < 1e-4).
    """
    from sfmcli.evaluation.methods import MethodRunner
    from sfmcli.evaluation.pose import count_h5_pairs, evaluate_h5, evaluate_pairs
    from sfmcli.pipeline import MatchConfig

    if sum(x is not None for x in (pairs_file, cameras_file, hdf5_file)) != 1:
        raise InputError("give exactly one of --pairs, --cameras (each with --images) or --hdf5")
    if hdf5_file is not None and images is not None:
        raise InputError("--images goes with --pairs or --cameras, not with --hdf5")
    console, err = consoles()
    method_list = resolve_methods(methods, weights_specs, images=hdf5_file is None)
    runner = MethodRunner(MatchConfig(max_keypoints=max_keypoints, sift_max_size=sift_max_size,
                                      sift_contrast=sift_contrast, sift_keep=sift_keep, ratio=ratio, mutual=mutual,
                                      one_to_one=one_to_one, rival_ratio=rival_ratio, threshold_px=threshold,
                                      confidence=confidence, max_iters=max_iters, seed=seed,
                                      device=device, precision=precision, geometry="essential",
                                      pruned_only=pruned_only, reverify=reverify, prosac=prosac))
    start = time.perf_counter()
    if hdf5_file is not None:
        total = count_h5_pairs(hdf5_file) if limit is None else min(limit, count_h5_pairs(hdf5_file))
        report = run_with_progress(err, total, "pose-eval", lambda advance: evaluate_h5(
            hdf5_file, method_list, runner, limit=limit, on_pair=advance, workers=workers))
        source, cache_note = hdf5_file, ""
    else:
        from sfmcli.datasets.cameras import pairs_from_cameras, read_cameras
        from sfmcli.datasets.pairs import read_pairs

        source = pairs_file or cameras_file
        if images is None:
            beside = Path(source).parent / "images"
            images = str(beside if beside.is_dir() else Path(source).parent)
        if cameras_file is not None:
            pairs = pairs_from_cameras(read_cameras(cameras_file), min_gap, max_gap)
            source = f"{cameras_file} (gaps {min_gap}-{max_gap or 'any'})"
        else:
            pairs = read_pairs(pairs_file)
        cache = feature_cache(cache_dir, not use_cache, runner.base)
        report = run_with_progress(err, len(pairs[:limit]), "pose-eval", lambda advance: evaluate_pairs(
            pairs, images, method_list, runner, cache, limit=limit, on_pair=advance, workers=workers))
        cache_note = f", features: {cache.hits} cached / {cache.misses} extracted"
    elapsed = time.perf_counter() - start

    from rich.table import Table

    table = Table(title=f"pose-eval: {source} ({report.num_pairs} pairs, ratio {ratio}, {threshold} px)")
    for col in ("method", "AUC@5", "AUC@10", "AUC@20", "mAP@5", "mAP@10", "mAP@20", "med °", "P %", "R %",
                "F1 %", "ms/pair"):
        table.add_column(col, justify="left" if col == "method" else "right")
    for m in method_list:
        s = report.summary(m.name)
        table.add_row(f"{m.name} (ceiling)" if m.oracle else m.name,
                      *(fmt(s[k]) for k in ("auc@5", "auc@10", "auc@20", "map@5", "map@10", "map@20")),
                      fmt(s["median_err_deg"], 2), fmt(s["precision"]), fmt(s["recall"]), fmt(s["f1"]),
                      fmt(s["time_ms"]))
    console.print(table)
    console.print(f"{report.num_pairs} pairs in {elapsed:.1f} s{cache_note}")
    if any(m.oracle for m in method_list):
        console.print("oracle: PoseLib on the matches within 2 px of the ground-truth epipolar geometry, what a "
                      "perfect pruner would give on the same matches (a ceiling, not a method)")
    write_outputs(report, console, json_path, csv_path, plot_path, [0.25 * i for i in range(121)],
                  "pose error threshold (degrees)", "pairs with error <= threshold (%)", "Cumulative pose error",
                  runner.base)
