"""`sfmcli synth`: rendered scenes with known cameras, HPatches-style sets, OANet-layout training data."""

from __future__ import annotations

import time

import click

from sfmcli.cli.match_pairs import sift_keep_option
from sfmcli.cli.options import output_file, output_folder, quiet_option, resolve_output
from sfmcli.errors import InputError


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """'WxH' -> (w, h); InputError naming `option` when malformed or too small."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"{option} must look like WIDTHxHEIGHT (e.g. 640x480), got {text!r}") from None
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise InputError(f"{option} must be between 16x16 and 8192x8192, got {text!r}")
    return w, h


@click.group()
def command() -> None:
    """Synthetic data: rendered scenes, HPatches-layout sets and training pairs."""


@command.command()
@click.argument("out", required=False, type=click.Path(file_okay=False), callback=output_folder,
                deprecated="give it as -o/--output")
@click.option("--output", "-o", type=click.Path(file_okay=False), callback=output_folder,
              help="Output folder (images/, cameras.txt, pairs_with_gt.txt).")
@click.option("--views", default=5, show_default=True, help="Number of cameras.")
@click.option("--seed", default=0, show_default=True, help="Random seed (the scene is deterministic in it).")
@click.option("--size", "size_text", default="640x480", show_default=True, help="Image size WxH.")
@click.option("--layout", type=click.Choice(["auto", "indoor", "outdoor"]), default="auto", show_default=True,
              help="Scene kind: indoor, outdoor, or auto (drawn from the seed).")
@click.option("--max-rotation", default=30.0, show_default=True,
              help="Angle in degrees spanned by the camera arc (first to last view).")
@click.option("--textures", type=click.Path(), default=None,
              help="Folder of texture photos (default: scikit-image's sample photos).")
def scene(out: str | None, output: str | None, views: int, seed: int, size_text: str, layout: str,
          max_rotation: float, textures: str | None) -> None:
    """Render a textured piecewise-planar scene into the folder OUTPUT (images/, cameras.txt, pairs_with_gt.txt)."""
    from rich.console import Console

    from sfmcli.synth.render import render_scene, write_scene

    out = resolve_output(output, out, "OUT")
    size = parse_size(size_text)
    if not 0 <= max_rotation <= 120:
        raise InputError(f"--max-rotation must be within 0-120 degrees, got {max_rotation}")
    result = render_scene(seed, views, size, layout=layout, max_rotation_deg=max_rotation, textures=textures)
    path = write_scene(result, out)
    Console().print(f"Wrote {views} {result.layout} views ({size[0]}x{size[1]}) to {path}: images/, "
                    f"cameras.txt, pairs_with_gt.txt ({views * (views - 1) // 2} pairs)", soft_wrap=True)


@command.command()
@click.argument("out", required=False, type=click.Path(file_okay=False), callback=output_folder,
                deprecated="give it as -o/--output")
@click.option("--output", "-o", type=click.Path(file_okay=False), callback=output_folder,
              help="Output folder (i_*/ and v_*/ sequences).")
@click.option("--sequences", default=4, show_default=True,
              help="Sequences per kind (as many i_* illumination as v_* viewpoint sequences).")
@click.option("--seed", default=0, show_default=True, help="Random seed (the set is deterministic in it).")
@click.option("--size", "size_text", default="640x480", show_default=True, help="Image size WxH.")
@click.option("--textures", type=click.Path(), default=None,
              help="Folder of texture photos (default: scikit-image's sample photos).")
def hpatches(out: str | None, output: str | None, sequences: int, seed: int, size_text: str,
             textures: str | None) -> None:
    """Write a small HPatches-layout set (i_*/v_* folders with 1.ppm..6.ppm and H_1_2..H_1_6) into OUTPUT."""
    from rich.console import Console

    from sfmcli.synth.hpatches import write_hpatches

    out = resolve_output(output, out, "OUT")
    folders = write_hpatches(out, sequences, seed, parse_size(size_text), textures)
    Console().print(f"Wrote {len(folders)} sequences to {out}", soft_wrap=True)


@command.command()
@click.argument("out", required=False, type=click.Path(dir_okay=False), callback=output_file,
                deprecated="give it as -o/--output")
@click.option("--output", "-o", type=click.Path(dir_okay=False), callback=output_file,
              help="OANet-layout HDF5 file to write (a rerun continues it).")
@click.option("--pairs", "num_pairs", default=1000, show_default=True,
              help="Number of pairs the file should hold (a rerun continues up to it).")
@click.option("--seed", default=0, show_default=True, help="Random seed (the data is deterministic in it).")
@click.option("--workers", default=2, show_default=True, help="Rendering processes.")
@click.option("--textures", type=click.Path(), default=None,
              help="Folder of texture photos (default: scikit-image's sample photos).")
@click.option("--min-matches", default=15, show_default=True,
              help="Skip pairs with fewer ground-truth inliers (symmetric epipolar distance < 1e-4).")
@click.option("--max-keypoints", default=2000, show_default=True, help="SIFT keypoints per image.")
@sift_keep_option()
@click.option("--widths", "widths_text", default="480-1024", show_default=True,
              help="Range MIN-MAX of image widths in pixels (heights follow from random aspect ratios).")
@quiet_option
def dataset(out: str | None, output: str | None, num_pairs: int, seed: int, workers: int, textures: str | None,
            min_matches: int, max_keypoints: int, sift_keep: str, widths_text: str, quiet: bool) -> None:
    """Generate OANet-layout training pairs (rendered scenes, SIFT, plain NN matches) into the HDF5 file OUTPUT."""
    from rich.console import Console

    from sfmcli.cli.options import fork_safe_progress
    from sfmcli.lock import output_lock
    from sfmcli.synth.dataset import generate_dataset

    out = resolve_output(output, out, "OUT")
    try:
        widths = tuple(int(v) for v in widths_text.split("-"))
    except ValueError:
        widths = ()
    if len(widths) != 2 or not 64 <= widths[0] <= widths[1] <= 4096:
        raise InputError(f"--widths must look like MIN-MAX with 64 <= MIN <= MAX <= 4096, got {widths_text!r}")
    start = time.monotonic()
    with output_lock(out, folder=False), fork_safe_progress("synth dataset", num_pairs, quiet) as (bar, task):

        def update(done: int, attempts: int, skipped: int) -> None:
            rate = attempts / max(time.monotonic() - start, 1e-9) * 60
            bar.update(task, completed=min(done, num_pairs),
                       info=f"attempts {attempts}, skipped {skipped}, {rate:.0f} attempts/min")
            bar.refresh()

        stats = generate_dataset(out, num_pairs, seed=seed, workers=workers, textures=textures,
                                 min_matches=min_matches, max_keypoints=max_keypoints, width_range=widths,
                                 sift_keep=sift_keep, progress=update)
    minutes = (time.monotonic() - start) / 60
    if stats.attempts == 0:
        Console().print(f"{out} already holds {stats.total} pairs (--pairs {num_pairs}); nothing to do",
                        soft_wrap=True)
        return
    failed = f", {stats.failed} of them failed" if stats.failed else ""
    Console().print(f"{out}: {stats.total} pairs ({stats.written} new, {stats.skipped} attempts skipped{failed}); "
                    f"mean inlier ratio {stats.mean_inlier_ratio:.2f}; "
                    f"{stats.written / max(minutes, 1e-9):.1f} pairs/min", soft_wrap=True)
