"""The `sfmcli` command group. Each subcommand lives in its own module of this package and only
parses options, calls the library and prints; usage errors (Click's), library errors (SfmcliError), and OS errors
that mean an output cannot be written there (full disk, no permission, a file in the way), become one `Error:` line
on stderr and exit code 2."""

from __future__ import annotations

import importlib
import os
import signal
import sys

import click

from sfmcli import __version__
from sfmcli.errors import SfmcliError

# command name -> module in sfmcli.cli that defines a click command called `command`
COMMANDS = {
    "match": "match",
    "synth": "synth",
    "train": "train",
    "bench": "bench",
    "pose-eval": "pose_eval",
    "hpatches-eval": "hpatches_eval",
    "diagnose-sigm": "diagnose",
    "colmap": "colmap",
    "match-pairs": "match_pairs",
    "dataset": "dataset",
    "pairs": "pairs",
}


class LazyGroup(click.Group):
    """Imports a subcommand's module only when it is used, so `sfmcli --help` stays fast."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(name for name in COMMANDS if self._module(name) is not None)

    def _module(self, name: str):
        try:
            return importlib.import_module(f"sfmcli.cli.{COMMANDS[name]}")
        except ModuleNotFoundError as exc:
            if exc.name == f"sfmcli.cli.{COMMANDS[name]}":
                return None
            raise

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module = self._module(name)
        return None if module is None else module.command

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except SfmcliError as exc:
            click.echo(f"Error: {exc}", err=True)
            ctx.exit(2)
        except OSError as exc:
            from sfmcli.io import OUTPUT_ERRNOS

            if exc.errno not in OUTPUT_ERRNOS or exc.filename is None:
                raise
            click.echo(f"Error: cannot use {exc.filename}: {exc.strerror}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:
            click.echo("Interrupted.", err=True)
            ctx.exit(130)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="sfmcli")
def cli() -> None:
    """Two-view matching with SFMambaNet: SIFT, learned pruning, robust geometry, COLMAP."""


def run(args: list[str] | None = None) -> int:
    """Run the command line `args` (default: sys.argv[1:]) and return its exit code. A usage mistake is one line,
    `Error: ... (see 'sfmcli CMD --help')`, and exit code 2, as every other user error."""
    try:
        code = cli.main(args, prog_name="sfmcli", standalone_mode=False)
    except click.UsageError as exc:
        hint = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
        click.echo(f"Error: {exc.format_message()}{hint}", err=True)
        return 2
    except click.ClickException as exc:
        click.echo(f"Error: {exc.format_message()}", err=True)
        return 2
    except click.Abort:
        click.echo("Interrupted.", err=True)
        return 130
    except SystemExit as exc:
        code = exc.code
        if code is not None and not isinstance(code, int):
            print(code, file=sys.stderr)
            return 1
    return code if isinstance(code, int) else 0


def main() -> None:
    """Run the command. Once it has finished (its files are closed, its pools joined), a process that
    imported torch exits without the interpreter's teardown, which takes about 0.5 s for torch alone."""
    code = run()
    # the work is done: a late Ctrl-C must not kill the interpreter's teardown (which restores SIGINT's default
    # action, so that a second Ctrl-C there ended the process with -2 instead of its exit code)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    if "torch" not in sys.modules:
        sys.exit(code)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
