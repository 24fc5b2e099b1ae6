"""`sfmcli pairs`: image pairs files for `match-pairs`, `colmap --pairs FILE` and hloc."""

from __future__ import annotations

import click

from sfmcli.cli.options import output_file, quiet_option
from sfmcli.features import COLMAP_CONTRAST

FEATURE_CHOICES = ("colmap", "match-pairs")


@click.group("pairs")
def command() -> None:
    """Write an hloc pairs file (two image names a line) for a set of images."""


@command.command("retrieval")
@click.argument("images", nargs=-1, required=True, type=click.Path())
@click.option("--output", "-o", required=True, type=click.Path(dir_okay=False), callback=output_file,
              help="Pairs file to write.")
@click.option("--k", "k", type=int, default=10, show_default=True,
              help="Most similar images paired with each image (K >= number of images - 1: every pair).")
@click.option("--recursive", "-r", is_flag=True, help="Also take images in sub-folders.")
@click.option("--features", type=click.Choice(FEATURE_CHOICES), default="colmap", show_default=True,
              help="SIFT settings: those of `sfmcli colmap` (8192 RootSIFT keypoints, the same pairs as its "
                   "--pairs retrieval:K) or the defaults of `sfmcli match-pairs` (its feature cache is reused).")
@click.option("--cache-dir", type=click.Path(file_okay=False), default="~/.cache/sfmcli/features",
              show_default=True, help="SIFT feature cache (shared with match-pairs).")
@click.option("--work-dir", type=click.Path(file_okay=False), default="~/.cache/sfmcli/retrieval",
              show_default=True, help="Retrieval cache: vocabulary and each image's neighbours (resumable).")
@click.option("--workers", type=int, default=None, show_default="CPU count, at most 4",
              help="Worker processes for extraction (1 = in this process).")
@quiet_option
def retrieval_command(images, output, k, recursive, features, cache_dir, work_dir, workers, quiet) -> None:
    """Pair each of IMAGES (folders or files) with its K most similar images.

    Similarity: COLMAP's vocabulary-tree retrieval (pycolmap VisualIndex) with a vocabulary built from
    the images' own SIFT descriptors. Image names are relative to their folder, as `sfmcli colmap` and
    `match-pairs --images FOLDER` take them.
    """
    from rich.console import Console

    from sfmcli.cli.match_pairs import stage_progress
    from sfmcli.pipeline import MatchConfig
    from sfmcli.retrieval import check_k, run_pairs

    check_k(k)  # before the progress display
    config = (MatchConfig(max_keypoints=8192, rootsift=True, sift_contrast=COLMAP_CONTRAST, sift_keep="scale")
              if features == "colmap" else MatchConfig())
    with stage_progress(quiet) as progress:
        summary = run_pairs(images, output, config, k, recursive, cache_dir, work_dir, workers, progress)
    console = Console(quiet=quiet)
    for item in summary["skipped"]:
        console.print(f"[yellow]skipped[/] {item['name']}: {item['reason']}", highlight=False)
    console.print(f"{summary['num_pairs']} pairs for {summary['num_images']} images (K = {k}) -> {output}",
                  highlight=False)
