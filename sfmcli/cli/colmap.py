"""`sfmcli colmap`: images -> SIFT + SFMambaNet two-view geometry -> COLMAP database -> pycolmap mapping."""

from __future__ import annotations

import click

from sfmcli.cli.match_pairs import (
    COLMAP_TWO_VIEW,
    config_from_options,
    pop_two_view,
    stage_progress,
    two_view_options,
    write_json,
)
from sfmcli.cli.options import first_signal_stops, output_file, output_folder, quiet_option, threads_option
from sfmcli.colmap import (
    CAMERA_MODELS,
    CAMERA_MODES,
    GEOMETRY_CHOICES,
    MAP_ATTEMPTS,
    MAPPERS,
    VERIFIERS,
    no_model_reason,
)


@click.command("colmap")
@click.argument("images", nargs=-1, required=True, type=click.Path())
@click.option("--output", "-o", required=True, type=click.Path(file_okay=False), callback=output_folder,
              help="Output folder: database.db, sparse/0, 1, ...")
@click.option("--recursive", "-r", is_flag=True, help="Also take images in sub-folders.")
@click.option("--pairs", default="exhaustive", show_default=True,
              help="exhaustive, sequential:K, retrieval:K (each image's K most similar images by a vocabulary "
                   "tree of the images' own SIFT), an hloc pairs file (two image names per line), or a union "
                   "joined by '+', e.g. retrieval:10+sequential:5.")
@click.option("--camera-mode", type=click.Choice(CAMERA_MODES), default="exif", show_default=True,
              help="Which images share a camera: exif (those whose EXIF make, model and focal length agree; "
                   "an image without an EXIF focal length gets its own), single, per-folder or per-image.")
@click.option("--camera-model", type=click.Choice(CAMERA_MODELS), default="SIMPLE_RADIAL", show_default=True,
              help="COLMAP camera model.")
@click.option("--mapper", type=click.Choice(MAPPERS), default="incremental", show_default=True,
              help="incremental (pycolmap's incremental mapper) or global (GLOMAP).")
@click.option("--verify", type=click.Choice(VERIFIERS), default="ours", show_default=True,
              help="ours: write our verified geometries; colmap: write only raw matches (the pruner's "
                   "survivors) and run COLMAP's own geometric verification.")
@click.option("--geometry", type=click.Choice(GEOMETRY_CHOICES), default="auto", show_default=True,
              help="Model verified per pair: essential, fundamental, or auto (COLMAP's rule: essential when both "
                   "focal lengths are known from EXIF, else fundamental).")
@click.option("--map-attempts", type=int, default=MAP_ATTEMPTS, show_default=True,
              help="Incremental mapping runs at most: while the largest model leaves out images that are in a "
                   "verified pair, mapping runs again with the next seed and half the initial triangulation "
                   "angle; the run registering the most images is kept.")
@click.option("--map-seed", type=int, default=0, show_default=True, help="Random seed of the first mapping run.")
@click.option("--map-threads", type=click.IntRange(min=0), default=1, show_default=True,
              help="Incremental mapper threads; 0 = all cores (faster on large collections, but bundle adjustment "
                   "then sums in thread order, so runs may differ slightly).")
@click.option("--reconstruct/--no-reconstruct", default=True, show_default=True,
              help="Map the database into models (--no-reconstruct: stop after writing the database).")
@click.option("--export-txt", is_flag=True, help="Also write each model as text (cameras.txt, images.txt, ...).")
@click.option("--export-ply", is_flag=True, help="Also write each model's points as points3D.ply.")
@click.option("--overwrite", is_flag=True, help="Replace an existing database and models.")
@click.option("--resume", is_flag=True, help="Continue an interrupted run (matched pairs, database, models).")
@click.option("--workers", type=int, default=None, show_default="CPU count, at most 4, one per 16 pairs",
              help="Worker processes for extraction, matching and the scenes of a mixed folder (1 = in this process).")
@click.option("--cache-dir", type=click.Path(file_okay=False), default=None,
              help="SIFT feature cache  [default: OUTPUT/.sfmcli/features]")
@click.option("--gt-cameras", type=click.Path(dir_okay=False), default=None,
              help="GT cameras.txt (name fx fy cx cy R(9) t(3) w h): report errors after a similarity alignment.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, callback=output_file,
              help="Write the summary JSON.")
@threads_option
@quiet_option
@click.option("--verbose", is_flag=True, help="Show COLMAP's own log lines.")
@click.option("--max-pairs", type=int, default=None, hidden=True, help="Test hook: stop after N new pairs.")
@click.option("--matches", type=click.Path(dir_okay=False), default=None,
              help="Build the database from `match-pairs --colmap` output (this matches file and the features file "
                   "beside it) instead of matching here.")
@two_view_options(**{("threshold" if k == "threshold_px" else k): v for k, v in COLMAP_TWO_VIEW.items()})
def command(images, output, recursive, pairs, camera_mode, camera_model, mapper, verify, geometry, map_attempts,
            map_seed, map_threads, reconstruct, export_txt, export_ply, overwrite, resume, workers, cache_dir,
            gt_cameras, json_path, threads, quiet, verbose, max_pairs, matches, **kwargs):
    """Reconstruct IMAGES (folders or files; jpg, png, ppm) with COLMAP from our matches.

    Extracts SIFT once per image (cached), matches and prunes each pair with SFMambaNet, verifies its
    geometry, writes OUTPUT/database.db (pycolmap) and maps it into OUTPUT/sparse/<i>/ (binary).
    """
    from rich.console import Console

    from sfmcli import batch
    from sfmcli.colmap import ColmapOptions, run_colmap
    from sfmcli.lock import output_lock
    from sfmcli.threads import set_threads

    console = Console()
    config = config_from_options(**pop_two_view(kwargs))
    options = ColmapOptions(pairs=pairs, camera_mode=camera_mode, camera_model=camera_model, mapper=mapper,
                            verify=verify, geometry=geometry, reconstruct=reconstruct, export_txt=export_txt,
                            export_ply=export_ply, overwrite=overwrite, resume=resume, recursive=recursive,
                            workers=workers, cache_dir=cache_dir, gt_cameras=gt_cameras, map_attempts=map_attempts,
                            map_seed=map_seed, map_threads=map_threads, max_pairs=max_pairs, verbose=verbose,
                            matches=matches)
    options.validate()  # before the output folder is made
    set_threads(threads)
    import pycolmap  # noqa: F401 - its import installs glog's SIGTERM handler (an abort): import it before ours
    with first_signal_stops():  # the report of what was kept is printed inside
        try:
            with output_lock(output), stage_progress(quiet) as progress:
                summary = run_colmap(images, output, config, options, progress,
                                     log=lambda msg: console.print(f"[cyan]note[/] {msg}", highlight=False))
        except batch.StopRequested as exc:
            console.print(f"[yellow]{exc}[/]; rerun with --resume to continue", highlight=False)
            raise click.exceptions.Exit(3) from None
        except batch.Interrupted as exc:
            console.print(f"[yellow]Interrupted: {exc}; rerun with --resume to continue[/]", highlight=False)
            raise click.exceptions.Exit(130) from None
        except KeyboardInterrupt:
            console.print("[yellow]Interrupted: rerun with --resume to continue (cached features, matched pairs and "
                          "a finished database are kept)[/]", highlight=False)
            raise click.exceptions.Exit(130) from None
    console.quiet = quiet
    _print_summary(console, summary)
    if json_path:
        write_json(json_path, summary)
    if options.reconstruct and not summary["models"]:
        click.echo(f"Error: no model was made: {no_model_reason(summary)}", err=True)
        raise click.exceptions.Exit(1)


def _print_summary(console, s: dict) -> None:
    """A rich table of the run."""
    from rich.table import Table

    for item in s["skipped"]:
        console.print(f"[yellow]skipped[/] {item['name']}: {item['reason']}", highlight=False)
    table = Table(title="sfmcli colmap", show_header=False)
    table.add_column(style="bold")
    table.add_column()
    rows = [("database", s["database"]), ("images", str(s["num_images"]))]
    if "num_pairs" in s:
        rows.append(("pairs (verified / total)", f"{s['verified_pairs']} / {s['num_pairs']}"))
    if "models" in s and "registered_images" in s:
        rows.append(("registered", f"{s['registered_images_total']} of {s['num_images']} in {len(s['models'])} "
                                   f"model{'' if len(s['models']) == 1 else 's'}"))
    if s.get("models"):
        rows += [("largest model", f"{s['registered_images']} images"),
                 ("3D points", str(s["num_points3d"])), ("mean track length", f"{s['mean_track_length']:.2f}"),
                 ("mean reprojection error", f"{s['mean_reprojection_error']:.3f} px"),
                 ("models (registered images)", ", ".join(
                     f"{path} ({m['registered_images']})" for path, m in zip(s["models"], s["models_detail"],
                                                                              strict=True)))]
    gt = s.get("gt_alignment")
    if gt:
        rows += [("GT rotation error (median / max)",
                  f"{gt['rotation_error_deg']['median']:.3f} / {gt['rotation_error_deg']['max']:.3f} deg"),
                 ("GT centre error (median / max)",
                  f"{gt['center_error']['median']:.4f} / {gt['center_error']['max']:.4f}")]
    rows.append(("time", ", ".join(f"{k} {v:.1f} s" for k, v in s["timings_s"].items())))
    for key, value in rows:
        table.add_row(key, value)
    console.print(table)
