"""`sfmcli dataset`: OANet-layout training pairs from real photos."""

from __future__ import annotations

import time

import click

from sfmcli.cli.match_pairs import sift_keep_option
from sfmcli.cli.options import output_file, quiet_option


@click.group()
def command() -> None:
    """Training data from real photos: pairs labelled by a reconstruction."""


@command.command("from-model")
@click.argument("model", type=click.Path())
@click.option("--images", "images", required=True, type=click.Path(),
              help="Folder holding the model's images (their names in the model are relative to it).")
@click.option("--output", "-o", "output", required=True, type=click.Path(dir_okay=False), callback=output_file,
              help="OANet-layout HDF5 file to write (a rerun with the same options continues it).")
@click.option("--min-covisible", default=50, show_default=True, help="Shared 3D points a pair needs.")
@click.option("--min-rotation", default=0.0, show_default=True, help="Smallest relative rotation (deg).")
@click.option("--max-rotation", default=90.0, show_default=True, help="Largest relative rotation (deg).")
@click.option("--min-triangulation", default=1.0, show_default=True,
              help="Smallest median triangulation angle of the shared points (deg); drops pure rotations.")
@click.option("--max-pairs-per-image", default=20, show_default=True,
              help="Cap of pairs per image (a seeded random choice among the valid pairs).")
@click.option("--max-keypoints", default=2000, show_default=True, help="SIFT keypoints per image.")
@sift_keep_option()
@click.option("--min-matches", default=15, show_default=True,
              help="Skip pairs with fewer labelled inliers (symmetric epipolar distance < 1e-4).")
@click.option("--image-scale", type=click.FloatRange(0, 1, min_open=True), default=1.0, show_default=True,
              help="Extract SIFT on the images downscaled by this factor (more pairs with the same labels).")
@click.option("--seed", default=0, show_default=True, help="Seed of the per-image cap's random choice.")
@click.option("--workers", default=2, show_default=True, help="Feature extraction processes.")
@quiet_option
def from_model(model: str, images: str, output: str, min_covisible: int, min_rotation: float, max_rotation: float,
               min_triangulation: float, max_pairs_per_image: int, max_keypoints: int, sift_keep: str, min_matches: int,
               image_scale: float, seed: int, workers: int, quiet: bool) -> None:
    """Build training pairs from the COLMAP model MODEL (binary or text; or a sparse/ folder of numbered
    models, whose largest is used): covisible pairs, SIFT and plain NN matches as `synth dataset`, labels
    from the model's cameras."""
    from rich.console import Console

    from sfmcli.cli.options import fork_safe_progress
    from sfmcli.datasets.from_model import PairOptions, build_pairs_from_model
    from sfmcli.lock import output_lock

    options = PairOptions(min_covisible=min_covisible, min_rotation_deg=min_rotation, max_rotation_deg=max_rotation,
                          min_triangulation_deg=min_triangulation, max_pairs_per_image=max_pairs_per_image,
                          max_keypoints=max_keypoints, min_matches=min_matches, seed=seed,
                          sift_keep=sift_keep, image_scale=image_scale)
    start = time.monotonic()
    with output_lock(output, folder=False), fork_safe_progress("dataset from-model", quiet=quiet) as (bar, task):

        def update(done: int, selected: int, skipped: int) -> None:
            bar.update(task, completed=done, total=selected, info=f"skipped {skipped}")
            bar.refresh()

        stats = build_pairs_from_model(model, images, output, options, workers=workers, progress=update)
    seconds = time.monotonic() - start
    left_out = (f"; {stats.implausible_images} registered images with implausible cameras left out"
                if stats.implausible_images else "")
    Console().print(f"{output}: {stats.total} pairs ({stats.written} new, {stats.skipped} skipped with fewer than "
                    f"{min_matches} inliers) of {stats.selected} selected{left_out}; mean inlier ratio "
                    f"{stats.mean_inlier_ratio:.2f}; {seconds:.0f} s", soft_wrap=True)
