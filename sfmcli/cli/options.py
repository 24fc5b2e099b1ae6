"""Click options shared by every command that runs the network."""

from __future__ import annotations

import click

from sfmcli.precision import PRECISIONS

precision_option = click.option(
    "--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
    help="Network arithmetic: fp32, or bf16 autocast (CPUs with AVX512-BF16 / AMX, CUDA); auto = bf16 only where "
         "it was measured to be as accurate as fp32 (README, Performance), else fp32.")
