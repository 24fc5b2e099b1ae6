"""Click options shared by every command that runs the network, and the dataset commands' progress bar."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import click

from sfmcli.precision import PRECISIONS

precision_option = click.option(
    "--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
    help="Network arithmetic: fp32, or bf16 autocast (CPUs with AVX512-BF16 / AMX, CUDA); auto = bf16 only where "
         "it was measured to be as accurate as fp32 (README, Performance), else fp32.")


@contextlib.contextmanager
def fork_safe_progress(title: str, total: int | None = None) -> Iterator[tuple]:
    """A rich bar on stderr with an `info` field and no refresh thread (call bar.refresh()), so that a worker
    pool can fork safely while it is shown. Yields (bar, task)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn(f"[bold]{title}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                  TimeRemainingColumn(), console=Console(stderr=True), auto_refresh=False) as bar:
        yield bar, bar.add_task("pairs", total=total, info="")
