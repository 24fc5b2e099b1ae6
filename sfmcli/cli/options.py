"""Click options and helpers shared by the commands: the network's precision, output checks at parse time,
Ctrl-C handling and the dataset commands' progress bar."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import click

from sfmcli.precision import PRECISIONS

DEVICE_CHOICES = ("auto", "cpu", "cuda")  # auto = CUDA when available
PRUNE_MODES = ("auto", "always", "never")


def prune_options(f):
    """Decorator adding --prune auto|always|never and its old spelling --no-prune (hidden); see `prune_settings`."""
    f = click.option("--no-prune", "no_prune", is_flag=True, hidden=True, help="Old spelling of --prune never.")(f)
    return click.option(
        "--prune", type=click.Choice(PRUNE_MODES), default="auto", show_default=True,
        help="Where SFMambaNet runs: auto (only on pairs the classical fit does not settle: the gate), always, or "
             "never (the estimator on all matches; torch is never imported).")(f)


def prune_settings(prune: str, no_prune: bool) -> tuple[bool, bool]:
    """(MatchConfig.prune, MatchConfig.gate) of --prune MODE, or of the deprecated --no-prune (with its line)."""
    from sfmcli.errors import InputError

    if no_prune:
        if prune != "auto":
            raise InputError(f"give one of --prune {prune} and --no-prune (its old spelling of --prune never)")
        click.echo("DeprecationWarning: --no-prune is deprecated; use --prune never", err=True)
        return False, False
    return prune != "never", prune == "auto"

precision_option = click.option(
    "--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
    help="Network arithmetic: fp32, or bf16 autocast (CPUs with AVX512-BF16 / AMX, CUDA); auto = bf16 only where "
         "it was measured to be as accurate as fp32 (docs/performance.md, bf16), else fp32.")


def _long_name(param: click.Parameter) -> str:
    """How the user named `param`: its long option, or an argument's metavar (OUT)."""
    return param.human_readable_name if isinstance(param, click.Argument) else max(param.opts, key=len)


def output_file(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """Click callback: check at parse time, before any work, that the output file can be written."""
    from sfmcli.io import check_writable

    if value is not None:
        check_writable(value, _long_name(param))
    return value


DRAW_EXTENSIONS = (".png", ".jpg", ".jpeg")


def output_image(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """Click callback: `output_file`, for a picture in one of DRAW_EXTENSIONS."""
    from sfmcli.errors import InputError

    if value is not None and Path(value).suffix.lower() not in DRAW_EXTENSIONS:
        raise InputError(f"{_long_name(param)} {value}: write a .png or .jpg picture")
    return output_file(ctx, param, value)


def output_folder(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """Click callback: check at parse time, before any work, that the output folder can be made there."""
    from sfmcli.io import check_writable

    if value is not None:
        check_writable(value, _long_name(param), folder=True)
    return value


@contextlib.contextmanager
def first_signal_stops() -> Iterator[None]:
    """In the block, the first SIGINT (Ctrl-C) or SIGTERM raises KeyboardInterrupt, and from then on both are
    ignored until the process exits, so that a second one cannot cut short the saving of finished work and
    the report of what was kept. Put the report inside the block."""
    import signal

    fired = False

    def stop(signum, frame) -> None:
        nonlocal fired
        fired = True
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        if not fired:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def shorten_left(text: str, width: int) -> str:
    """`text` cut to `width` characters from the left ("…" + its end), so that paths that differ in their
    file names stay distinguishable in a narrow table."""
    return text if len(text) <= width else "…" + text[len(text) - max(width, 2) + 1:]


threads_option = click.option(
    "--threads", type=click.IntRange(min=1), default=None, show_default="the cores other processes leave free",
    help="torch CPU threads of the work done in this process, at most the cores (sfmcli.threads).")

quiet_option = click.option("--quiet", "-q", is_flag=True, help="No progress bars and no summary (errors as usual).")


def resolve_output(output: str | None, old: str | None, old_name: str) -> str:
    """The output given as -o/--output or by its deprecated spelling `old_name` (value `old`)."""
    from sfmcli.errors import InputError

    if output and old and output != old:
        raise InputError(f"give the output once: -o/--output {output} or {old_name} {old}")
    if not (output or old):
        raise InputError("missing option -o/--output")
    return output or old


@contextlib.contextmanager
def fork_safe_progress(title: str, total: int | None = None, quiet: bool = False) -> Iterator[tuple]:
    """A rich bar on stderr with an `info` field and no refresh thread (call bar.refresh()), so that a worker
    pool can fork safely while it is shown (not shown with `quiet`). Yields (bar, task)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn(f"[bold]{title}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                  TimeRemainingColumn(), console=Console(stderr=True), auto_refresh=False, disable=quiet) as bar:
        yield bar, bar.add_task("pairs", total=total, info="")
