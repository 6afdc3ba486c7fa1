"""The ``fsbench`` command line: one click group, one module per command family.

``fsbench variants ...`` (variants.py), ``fsbench data ...`` (data.py), ``fsbench methods ...``
(methods.py), ``fsbench run`` (run.py), ``fsbench leaderboard`` (leaderboard.py), ``fsbench report``
(report.py), ``fsbench compare`` (compare.py), ``fsbench merge`` (merge.py). Every
:class:`~fsbench.errors.FsbenchError` is printed as a one-line error (exit code 2), without a traceback.
"""

from __future__ import annotations

import importlib
import sys

import click

from fsbench import __version__
from fsbench.errors import FsbenchError

_COMMANDS = {
    "variants": "fsbench.cli.variants:variants",
    "data": "fsbench.cli.data:data",
    "methods": "fsbench.cli.methods:methods",
    "run": "fsbench.cli.run:run",
    "leaderboard": "fsbench.cli.leaderboard:leaderboard",
    "gate": "fsbench.cli.gate:gate",
    "report": "fsbench.cli.report:report",
    "compare": "fsbench.cli.compare:compare",
    "merge": "fsbench.cli.merge:merge",
}


class _LazyGroup(click.Group):
    """Imports a command's module only when that command runs (keeps ``fsbench --help`` fast)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(_COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in _COMMANDS:
            return None
        module, _, attr = _COMMANDS[name].partition(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except ModuleNotFoundError as exc:  # a command family not written yet
            if exc.name == module:
                return None
            raise


@click.group(cls=_LazyGroup)
@click.version_option(__version__, prog_name="fsbench")
def cli() -> None:
    """fsbench: few-shot policy imitation on the iMuJoCo variants of Hopper, HalfCheetah and Walker2d."""


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the CLI, turning fsbench errors into one-line messages."""
    try:
        code = cli.main(args=argv, standalone_mode=False)
        if isinstance(code, int) and code:  # ctx.exit(n) returns n when standalone_mode is off
            sys.exit(code)
    except click.exceptions.Abort:
        click.echo("Aborted.", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except FsbenchError as exc:
        click.echo(f"Error: {exc}", err=True)
        sys.exit(2)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
