"""`sfmcli diagnose-sigm`: the paper's SIGM frequency diagnostic on a labelled OANet-layout file."""

from __future__ import annotations

import json

import click

from sfmcli.cli.options import DEVICE_CHOICES


@click.command("diagnose-sigm")
@click.argument("data", type=click.Path(dir_okay=False))
@click.option("--weights", type=click.Path(dir_okay=False), help="Checkpoint (default: the shipped full model).")
@click.option("--pairs", type=click.IntRange(min=1), default=50, show_default=True, help="Pairs of DATA to analyse.")
@click.option("--stage", type=click.IntRange(min=1), default=1, show_default=True, help="Pruning stage (1 or 2).")
@click.option("--device", type=click.Choice(DEVICE_CHOICES), default="auto", show_default=True,
              help="Where to run: auto (CUDA when available), cpu or cuda.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write spectra and band ratios.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), help="Write the three-panel figure (PNG).")
def command(data, weights, pairs, stage, device, json_path, plot_path):
    """Energy spectra of inlier and outlier features along the scan, before and after SIGM (DATA: an HDF5 file
    in the OANet layout with labels, e.g. from `sfmcli synth dataset`)."""
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from sfmcli.datasets.oanet_h5 import OANetH5
    from sfmcli.errors import InputError
    from sfmcli.evaluation.sigm_diagnostic import BANDS, DiagnosticConfig, plot_diagnostic, run_diagnostic
    from sfmcli.io import atomic_write
    from sfmcli.pruner import Pruner

    pruner = Pruner(weights, device)
    if stage > len(pruner.model.stages):
        raise InputError(f"--stage {stage}: the model has {len(pruner.model.stages)} stages")
    dataset = OANetH5(data)
    cfg = DiagnosticConfig(pairs=pairs, stage=stage - 1)
    with Progress() as bar:
        task = bar.add_task("pairs", total=min(pairs, len(dataset)))
        result = run_diagnostic(pruner.model, dataset, cfg, pruner.device, lambda k: bar.update(task, completed=k))
    table = Table(title=f"SIGM band energy (stage {stage}, {result['pairs']} pairs)")
    table.add_column("features")
    for b in BANDS:
        table.add_column(b, justify="right")
    for when in ("before", "after"):
        for cls in ("inlier", "outlier"):
            table.add_row(f"{cls} {when}", *(f"{100 * result['bands'][when][cls][b]:.1f}%" for b in BANDS))
    Console().print(table)
    if json_path:
        with atomic_write(json_path) as tmp:
            tmp.write_text(json.dumps(result, indent=2))
    if plot_path:
        plot_diagnostic(result, plot_path)
