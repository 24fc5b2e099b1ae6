"""`sfmcli match IMG1 IMG2`: two-view matching, pruning and relative pose / homography for one image pair.

Exit codes: 0 = a model was estimated and the verdict accepts it; 1 = the run finished without an answer (too
few keypoints or matches, estimation failed, too few inliers, no baseline; the JSON is still written and its
"status" says why); 2 = user error (bad file, option or weights: one "Error: ..." line).
"""

from __future__ import annotations

import click

from sfmcli.cli.match_pairs import (
    ESTIMATOR_CHOICES,
    MIN_INLIERS_OPTION,
    SIFT_MAX_SIZE_OPTION,
    sift_contrast_option,
    sift_keep_option,
)
from sfmcli.cli.options import (
    DEVICE_CHOICES,
    output_file,
    output_image,
    precision_option,
    prune_options,
    prune_settings,
    shorten_left,
    threads_option,
)

GEOMETRY_CHOICES = ("essential", "fundamental", "homography")
ESTIMATOR_NAMES = {"magsac": "MAGSAC++", "gc-ransac": "GC-RANSAC", "ransac": "RANSAC", "poselib": "PoseLib",
                   "none": "network model", "irls": "network model + IRLS"}


def _fmt_K(K) -> str:
    return f"fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} cx={K[0, 2]:.1f} cy={K[1, 2]:.1f}"


def _summary(result, console) -> None:
    """Print the rich summary table of a MatchResult and its per-stage timings."""
    from rich.table import Table

    cfg = result.config
    table = Table(title="sfmcli match", show_header=False, title_justify="left")
    table.add_column("item", style="bold")
    table.add_column("value")
    width = max(console.width - 30, 20)  # the value column: the console less the item column and borders
    for i, (path, (w, h)) in enumerate(zip(result.paths, result.image_sizes, strict=True)):
        size = f"{w}x{h}  "
        table.add_row(f"image {i}", size + shorten_left(str(path), width - len(size)))
    table.add_row("keypoints", f"image 0: {len(result.keypoints0)}, image 1: {len(result.keypoints1)}"
                  + (" (RootSIFT)" if cfg.rootsift else " (SIFT)"))
    nn = "plain NN" if cfg.ratio >= 1.0 else f"ratio {cfg.ratio:g}"
    table.add_row("matches", f"{len(result.matches)} ({nn}{', mutual' if cfg.mutual else ''})")
    if result.gate:
        table.add_row("gate", result.gate)
    if result.pruned is None:
        table.add_row("kept by the pruner", "not run (--prune never)" if not cfg.prune
                      else "not run (the gate settled the pair)" if result.gate else "-")
    else:
        m = max(len(result.matches), 1)
        table.add_row("kept by the pruner", f"{result.num_kept} ({100.0 * result.num_kept / m:.1f}%)")
    table.add_row("final inliers", str(result.num_inliers))
    source = f", from {result.model_from}" if result.model_from else ""
    table.add_row("model", f"{cfg.geometry} ({ESTIMATOR_NAMES[cfg.estimator]}, {cfg.threshold_px:g} px{source})")
    if result.rotation_deg is not None:
        t = result.t
        table.add_row("rotation angle", f"{result.rotation_deg:.2f} deg")
        table.add_row("translation dir",
                      "none (no baseline)" if t is None else f"[{t[0]:+.3f}, {t[1]:+.3f}, {t[2]:+.3f}]")
    table.add_row("intrinsics", f"image 0: {result.K0_source}, {_fmt_K(result.K0)}\n"
                                f"image 1: {result.K1_source}, {_fmt_K(result.K1)}")
    table.add_row("status", "[green]ok[/green]" if result.ok else f"[red]{result.status}[/red]")
    console.print(table)
    timings = Table(title="timings (ms)", title_justify="left")
    for stage in result.timings_ms:
        timings.add_column(stage, justify="right")
    timings.add_row(*(f"{v:.1f}" for v in result.timings_ms.values()))
    console.print(timings)


@click.command("match")
@click.argument("image0", type=click.Path(dir_okay=True, path_type=str))
@click.argument("image1", type=click.Path(dir_okay=True, path_type=str))
@click.option("--max-keypoints", type=int, default=2000, show_default=True, help="SIFT keypoints per image.")
@click.option("--rootsift/--no-rootsift", default=False, show_default=True, help="RootSIFT descriptors.")
@SIFT_MAX_SIZE_OPTION
@sift_contrast_option()
@sift_keep_option()
@click.option("--ratio", type=float, default=0.8, show_default=True,
              help="Lowe ratio-test threshold; 1.0 keeps every nearest neighbour (plain NN).")
@click.option("--mutual/--no-mutual", default=False, show_default=True, help="Keep only mutual nearest neighbours.")
@click.option("--one-to-one/--no-one-to-one", default=True, show_default=True,
              help="One match per keypoint location (SIFT repeats a location per orientation), the lower ratio "
                   "winning: filters the matches with --prune never, else the classical fit that competes with the "
                   "pruned one.")
@click.option("--rival-ratio", type=click.FloatRange(0, 1, min_open=True), default=0.8, show_default=True,
              help="Ratio test of the classical fit that competes with the pruned model (so plain NN input still "
                   "has the ratio-tested model as a rival).")
@click.option("--intrinsics0", "k0", metavar="FX,FY,CX,CY",
              help="Intrinsics of image 0 (IMAGE0) in pixels (else EXIF, else prior).")
@click.option("--intrinsics1", "k1", metavar="FX,FY,CX,CY",
              help="Intrinsics of image 1 (IMAGE1) in pixels (else EXIF, else prior).")
@click.option("--K1", "old_k0", metavar="FX,FY,CX,CY", hidden=True, help="Old spelling of --intrinsics0.")
@click.option("--K2", "old_k1", metavar="FX,FY,CX,CY", hidden=True, help="Old spelling of --intrinsics1.")
@click.option("--max-size", type=int, default=None,
              help="Downscale the images themselves so the longer side is at most this: everything, drawing "
                   "and pixel threshold included, works at that size (K is scaled to match). --sift-max-size "
                   "only detects on a smaller copy and keeps full-size pixels.")
@click.option("--geometry", type=click.Choice(GEOMETRY_CHOICES), default="essential", show_default=True,
              help="Model to estimate: relative pose (essential, needs intrinsics), fundamental matrix or "
                   "homography.")
@click.option("--estimator", type=click.Choice(ESTIMATOR_CHOICES), default="poselib", show_default=True,
              help="Robust estimator: OpenCV USAC (magsac, gc-ransac, ransac) or PoseLib; 'none' = the network's "
                   "own model and verification; 'irls' = that model and fits of the most probable matches, refined by "
                   "reweighted least squares and robust non-linear least squares (no sampling).")
@prune_options
@click.option("--reverify/--no-reverify", default=True, show_default=True,
              help="Verify all matches against the estimate from the pruned matches and estimate again on those "
                   "it accepts (--no-reverify: keep the estimate from the pruned matches).")
@click.option("--prosac/--no-prosac", default=True, show_default=True,
              help="PoseLib's essential-matrix fits on the pruned and re-verified matches sample by PROSAC, best "
                   "pruner probability first (--no-prosac: uniform samples).")
@MIN_INLIERS_OPTION
@click.option("--pruned-only", is_flag=True,
              help="Use only models estimated from the pruned matches (default: a model from all matches "
                   "competes, and the higher MSAC score on all matches wins).")
@click.option("--weights", type=click.Path(dir_okay=False, path_type=str), default=None,
              help="SFMambaNet weights (default: the shipped weights).")
@click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True,
              help="Pruner device: auto (CUDA when available), cpu or cuda.")
@precision_option
@click.option("--draw", "draw_path", type=click.Path(dir_okay=False, path_type=str), default=None,
              callback=output_image,
              help="Write a picture of the matches (inliers green, outliers red), e.g. matches.png.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=str), default=None, callback=output_file,
              help="Write the full result as JSON (also when no model was found).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the robust estimator (PoseLib's seed; MAGSAC++ and GC-RANSAC get their input shuffled "
                   "when it is non-zero).")
@click.option("--threshold", type=float, default=1.0, show_default=True, help="Inlier threshold in pixels.")
@threads_option
@click.option("--quiet", "-q", is_flag=True, help="No summary table (errors, --json and --draw as usual).")
def command(image0, image1, max_keypoints, rootsift, sift_max_size, sift_contrast, sift_keep, ratio, mutual,
            one_to_one, rival_ratio, k0, k1, old_k0, old_k1, max_size, geometry, estimator, prune, no_prune, reverify,
            prosac, min_inliers, pruned_only, weights, device, precision, draw_path, json_path, seed, threshold,
            threads, quiet) -> None:
    """Match IMAGE0 and IMAGE1 and estimate their relative pose (or homography).

    Exit code 0 when a model was estimated and passes the verdict (enough inliers, a baseline), 1 when the run
    finished without an answer (the JSON's "status" says why), 2 on a user error.
    """
    from rich.console import Console

    from sfmcli.errors import InputError
    from sfmcli.evaluation import write_json
    from sfmcli.pipeline import MatchConfig, match_images
    from sfmcli.threads import set_threads

    K0, K1 = (intrinsics(new, old, name, old_name) for new, old, name, old_name in
              ((k0, old_k0, "--intrinsics0", "--K1"), (k1, old_k1, "--intrinsics1", "--K2")))
    prune, gate = prune_settings(prune, no_prune)
    config = MatchConfig(max_keypoints=max_keypoints, rootsift=rootsift, sift_max_size=sift_max_size,
                         sift_contrast=sift_contrast, sift_keep=sift_keep, ratio=ratio, mutual=mutual,
                         one_to_one=one_to_one, rival_ratio=rival_ratio,
                         max_size=max_size, geometry=geometry, estimator=estimator, prune=prune,
                         threshold_px=threshold, seed=seed, device=device, weights=weights, precision=precision,
                         reverify=reverify, pruned_only=pruned_only, prosac=prosac, min_inliers=min_inliers,
                         gate=gate)
    config.validate()
    if prune:  # threads are torch's (and the pruner's kernels'); --prune never never imports torch
        set_threads(threads)
    result = match_images(image0, image1, config, K0=K0, K1=K1)
    if not quiet:
        _summary(result, Console())
    if json_path is not None:
        try:
            write_json(json_path, result.to_json())
        except OSError as exc:
            raise InputError(f"cannot write --json {json_path}: {exc.strerror or exc}") from None
    if draw_path is not None:
        _draw(result, draw_path)
    if not result.ok:
        click.echo(f"Error: {result.status}", err=True)
        raise SystemExit(1)


def intrinsics(value: str | None, old: str | None, name: str, old_name: str):
    """K (3,3) from the option `name` or its old spelling `old_name` (None when neither is given)."""
    from sfmcli.errors import InputError
    from sfmcli.intrinsics import parse_K

    if value is not None and old is not None:
        raise InputError(f"give the intrinsics once: {name} (or its old spelling {old_name})")
    if old is not None:
        click.echo(f"DeprecationWarning: {old_name} is deprecated; use {name}", err=True)
    given = value if value is not None else old
    return None if given is None else parse_K(given, name if value is not None else old_name)


def _draw(result, path: str) -> None:
    """Draw the matches of `result` on its (colour, equally resized) images."""
    from sfmcli.draw import draw_matches
    from sfmcli.features import load_image

    cfg = result.config
    imgs = [load_image(p, max_size=cfg.max_size, grayscale=False).image for p in result.paths]
    title = [f"{cfg.geometry} / {ESTIMATOR_NAMES[cfg.estimator]}"
             + ("" if cfg.prune else " (no pruning)") + f": {result.status}"]
    if result.rotation_deg is not None:
        title.append(f"rotation {result.rotation_deg:.1f} deg")
    draw_matches(imgs[0], imgs[1], result.keypoints0, result.keypoints1, result.matches, result.inliers, path,
                 title_lines=title)
