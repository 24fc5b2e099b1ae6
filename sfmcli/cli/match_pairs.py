"""`sfmcli match-pairs`: batch matching of an hloc pairs file into hloc-style HDF5 files, with parallel
workers, resume, shards and shard merging. Also holds the two-view options and the progress display shared
with `sfmcli colmap`."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator

import click

from sfmcli.cli.options import (
    DEVICE_CHOICES,
    first_signal_stops,
    output_file,
    precision_option,
    prune_options,
    prune_settings,
    quiet_option,
    threads_option,
)
from sfmcli.features import COLMAP_CONTRAST, SIFT_CONTRAST, SIFT_KEEP, SIFT_KEEP_DEFAULT, SIFT_MAX_SIZE

# = pipeline.ESTIMATORS, spelled out so that --help does not import the pipeline (tests check they agree)
ESTIMATOR_CHOICES = ("magsac", "gc-ransac", "ransac", "poselib", "none", "irls")
SIFT_MAX_SIZE_OPTION = click.option(
    "--sift-max-size", type=click.IntRange(min=0), default=SIFT_MAX_SIZE, show_default=True,
    callback=lambda ctx, param, value: value or None,  # 0 -> None: MatchConfig's "no limit"
    help="Detect SIFT on a copy downscaled so its longer side is at most this; keypoints stay in full-size "
         "pixels (COLMAP's max_image_size). 0 = full size.")


def sift_contrast_option(default: float = SIFT_CONTRAST):
    return click.option("--sift-contrast", type=float, default=default, show_default=True,
                        help="OpenCV SIFT contrastThreshold (0.02 = COLMAP's peak threshold; lower finds more "
                             "low-contrast features).")


def sift_keep_option(default: str = SIFT_KEEP_DEFAULT):
    return click.option("--sift-keep", type=click.Choice(SIFT_KEEP), default=default, show_default=True,
                        help="Which keypoints --max-keypoints keeps: the strongest responses, or the largest "
                             "scales (COLMAP's rule; better across viewpoint and scale changes).")


MIN_INLIERS_OPTION = click.option(
    "--min-inliers", type=click.IntRange(min=1), default=15, show_default=True,
    help="Fewer final inliers reject a pair's model (COLMAP's minimum of verified inliers).")


# `sfmcli colmap`'s two-view defaults (COLMAP's extraction, cross-check and verification threshold), shared with
# `match-pairs --colmap`
COLMAP_TWO_VIEW = {"max_keypoints": 8192, "rootsift": True, "sift_contrast": COLMAP_CONTRAST, "sift_keep": "scale",
                   "mutual": True, "threshold_px": 4.0}


def two_view_options(max_keypoints: int = 2000, rootsift: bool = False, sift_contrast: float = SIFT_CONTRAST,
                     sift_keep: str = SIFT_KEEP_DEFAULT, mutual: bool = False, threshold: float = 1.0):
    """Decorator adding the click options that fill sfmcli.pipeline.MatchConfig (see `config_from_options`),
    with the command's defaults for the keypoint budget, RootSIFT, the detector, the mutual check and the
    inlier threshold."""
    options = [
        click.option("--max-keypoints", type=int, default=max_keypoints, show_default=True,
                     help="SIFT keypoints per image."),
        click.option("--rootsift/--no-rootsift", default=rootsift, show_default=True,
                     help="RootSIFT descriptors (COLMAP's default normalisation)."),
        SIFT_MAX_SIZE_OPTION,
        sift_contrast_option(sift_contrast),
        sift_keep_option(sift_keep),
        click.option("--ratio", type=float, default=0.8, show_default=True,
                     help="Lowe ratio test (1.0 keeps every nearest neighbour)."),
        click.option("--mutual/--no-mutual", default=mutual, show_default=True,
                     help="Keep mutual nearest neighbours only (COLMAP's cross-check)."),
        click.option("--estimator", type=click.Choice(ESTIMATOR_CHOICES), default="poselib", show_default=True,
                     help="Robust estimator after pruning (none: the network's own model; irls: that model and fits "
                          "of the most probable matches, refined without sampling)."),
        click.option("--threshold", "threshold_px", type=float, default=threshold, show_default=True,
                     help="Inlier threshold in pixels."),
        MIN_INLIERS_OPTION,
        click.option("--weights", type=click.Path(dir_okay=False), default=None,
                     help="Pruner weights (default: the shipped weights)."),
        click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True,
                     help="Pruner device: auto (CUDA when available), cpu or cuda."),
        precision_option,
        click.option("--seed", type=int, default=0, show_default=True,
                     help="Seed of the robust estimator (PoseLib's seed; MAGSAC++ and GC-RANSAC get their input "
                          "shuffled when it is non-zero)."),
    ]

    def decorate(f):
        for option in reversed(options):
            f = option(f)
        return prune_options(f)

    return decorate


def config_from_options(max_keypoints: int, rootsift: bool, sift_max_size: int | None, sift_contrast: float,
                        sift_keep: str, ratio: float, mutual: bool, estimator: str, threshold_px: float,
                        prune: str, no_prune: bool, min_inliers: int, weights: str | None, device: str,
                        precision: str, seed: int, geometry: str = "essential"):
    """MatchConfig from the values of `two_view_options` (validated)."""
    from sfmcli.pipeline import MatchConfig

    prune, gate = prune_settings(prune, no_prune)
    config = MatchConfig(max_keypoints=max_keypoints, rootsift=rootsift, sift_max_size=sift_max_size,
                         sift_contrast=sift_contrast, sift_keep=sift_keep, ratio=ratio, mutual=mutual,
                         geometry=geometry, estimator=estimator, prune=prune, threshold_px=threshold_px,
                         seed=seed, device=device, precision=precision, weights=weights, min_inliers=min_inliers,
                         gate=gate)
    config.validate()
    return config


TWO_VIEW_KEYS = ("max_keypoints", "rootsift", "sift_max_size", "sift_contrast", "sift_keep", "ratio", "mutual",
                 "estimator", "threshold_px", "prune", "no_prune", "min_inliers", "weights", "device", "precision",
                 "seed")


def pop_two_view(kwargs: dict) -> dict:
    """Remove and return the `two_view_options` values from a command's kwargs."""
    return {k: kwargs.pop(k) for k in TWO_VIEW_KEYS}


STAGE_LABELS = {"extract": "SIFT extraction", "match": "Matching pairs", "database": "Writing database",
                "map": "Mapping (registered images)", "vocabulary": "Retrieval vocabulary",
                "index": "Retrieval index", "retrieval": "Retrieval queries"}


@contextlib.contextmanager
def stage_progress(quiet: bool = False) -> Iterator:
    """A rich progress display on stderr; yields the (stage, done, total) callback used by sfmcli.batch."""
    if quiet:
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    tasks: dict[str, int] = {}
    bar = Progress(TextColumn("{task.description:<28}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   console=Console(stderr=True), transient=False)

    def update(stage: str, done: int, total: int) -> None:
        if not tasks:  # shown from the first stage on, so that an early error stays one line
            bar.start()
        if stage not in tasks:
            tasks[stage] = bar.add_task(STAGE_LABELS.get(stage, stage), total=total)
        bar.update(tasks[stage], completed=done, total=total)

    try:
        yield update
    finally:
        if tasks:
            bar.stop()


def write_json(path: str, data: dict) -> None:
    """Write `data` as indented JSON (atomically)."""
    from sfmcli.io import atomic_write

    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")


@click.command("match-pairs")
@click.argument("shards", nargs=-1, type=click.Path(dir_okay=False))
@click.option("--pairs", "pairs_file", type=click.Path(dir_okay=False),
              help="hloc pairs file: two image names per line, relative to --images.")
@click.option("--images", "images_dir", type=click.Path(file_okay=False), help="Folder of the images.")
@click.option("--output", "-o", required=True, type=click.Path(dir_okay=False), callback=output_file,
              help="Matches file (HDF5, hloc layout).")
@click.option("--features", type=click.Path(dir_okay=False), default=None, callback=output_file,
              help="Features file (HDF5, hloc layout)  [default: <output>-features.h5]")
@click.option("--workers", type=int, default=None, show_default="CPU count, at most 4, one per 16 pairs",
              help="Worker processes (1 = in this process).")
@click.option("--shard", default=None, help="Match only block i of n of the pairs, e.g. 0/4.")
@click.option("--merge", is_flag=True, help="Merge the shard matches files given as arguments into --output "
              "(and their features files into --features).")
@click.option("--cache-dir", type=click.Path(file_okay=False), default="~/.cache/sfmcli/features",
              show_default=True, help="SIFT feature cache (shared by shards and runs).")
@click.option("--overwrite", is_flag=True, help="Start again instead of resuming into an existing --output.")
@click.option("--geometry", type=click.Choice(("essential", "fundamental", "homography")), default="essential",
              show_default=True, help="Model verified for each pair.")
@click.option("--colmap", "for_colmap", is_flag=True,
              help="Match as `sfmcli colmap` does (its SIFT, matching and verification defaults for the options "
                   "not given, its EXIF cameras and per-pair geometry), for `sfmcli colmap --matches`.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, callback=output_file,
              help="Write a JSON summary.")
@threads_option
@quiet_option
@click.option("--max-pairs", type=int, default=None, hidden=True, help="Test hook: stop after N new pairs.")
@two_view_options()
def command(shards, pairs_file, images_dir, output, features, workers, shard, merge, cache_dir, overwrite,
            geometry, for_colmap, json_path, threads, quiet, max_pairs, **kwargs):
    """Match the image pairs of an hloc pairs file with SIFT + SFMambaNet + a robust estimator.

    Writes hloc's HDF5 layout: --features with /<image>/keypoints, descriptors and --output with
    /<image0>/<image1>/matches0 (-1 = unmatched), matching_scores0, holding each pair's final inliers.
    Pairs already in --output are skipped, so an interrupted run continues where it stopped. Split a large
    job with --shard i/n and combine the pieces with --merge.
    """
    from rich.console import Console

    from sfmcli import batch
    from sfmcli.errors import InputError
    from sfmcli.lock import output_lock
    from sfmcli.threads import set_threads

    console = Console()
    two_view = pop_two_view(kwargs)
    features = features or str(batch.features_path_for(output))
    if merge:
        if not shards:
            raise InputError("--merge needs the shard matches files as arguments")
        with output_lock(output, folder=False):
            pairs, images = batch.merge_shards(shards, output, features)
        console.print(f"Merged {pairs} pairs into {output} and {images} images into {features}")
        return
    if shards:
        raise InputError(f"unexpected argument {shards[0]!r} (shard files are only taken with --merge)")
    if not pairs_file or not images_dir:
        raise InputError("--pairs and --images are required (or --merge with shard files)")
    cameras = None
    if for_colmap:
        from sfmcli.colmap.cameras import camera_rule

        ctx = click.get_current_context()
        given = {k for k in two_view if ctx.get_parameter_source(k) != click.core.ParameterSource.DEFAULT}
        two_view.update({k: v for k, v in COLMAP_TWO_VIEW.items() if k not in given})
        cameras = camera_rule("exif", "auto")
    config = config_from_options(geometry=geometry, **two_view)
    set_threads(threads)
    with first_signal_stops():  # the report of what was kept is printed inside
        try:
            with output_lock(output, folder=False), stage_progress(quiet) as progress:
                summary = batch.run_match_pairs(pairs_file, images_dir, output, config, workers, shard, features,
                                                cache_dir, overwrite, progress, max_pairs, cameras)
        except batch.StopRequested as exc:
            raise click.exceptions.Exit(_stopped(console, exc)) from None
        except batch.Interrupted as exc:
            console.print(f"[yellow]Interrupted: {exc}; rerun the same command to continue[/]", highlight=False)
            raise click.exceptions.Exit(130) from None
        except KeyboardInterrupt:
            console.print("[yellow]Interrupted: rerun the same command to continue (cached features are kept)[/]",
                          highlight=False)
            raise click.exceptions.Exit(130) from None
    console.quiet = quiet
    for item in summary["skipped"]:
        console.print(f"[yellow]skipped[/] {item['name']}: {item['reason']}")
    console.print(f"{summary['num_pairs']} pairs: {summary['matched']} matched now, {summary['resumed']} resumed, "
                  f"{summary['already_done']} already in {output}, {summary['pairs_skipped']} skipped; "
                  f"{summary['ok']} verified, {summary['failed']} without geometry "
                  f"({summary['timings_s']['total']:.1f} s)")
    console.print(f"Matches: {summary['matches']}\nFeatures: {summary['features']}")
    if json_path:
        write_json(json_path, summary)


def _stopped(console, exc: Exception) -> int:
    """Report a --max-pairs stop; exit code 3."""
    console.print(f"[yellow]{exc}[/]; rerun to continue", highlight=False)
    return 3
