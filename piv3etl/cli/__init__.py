"""The ``piv3etl`` command line: one typer app; each module of this package declares one group of its commands.

Conventions every command keeps (tests/cli/test_cli_conventions.py checks them): the store is the first positional
argument (``--store`` still works where it existed, hidden); camera pairs are ``--pair FROM:TO``; rows are printed
by ``cli/output.py`` as ``--format table|csv|json|jsonl``; a repeatable option also takes several values; every
argument and option has help and every command's help ends with examples; ``--verbose`` works on every command.
Exit codes are listed in ``HELP``.
"""

from __future__ import annotations

import typer

from piv3etl import __version__
from piv3etl.cli import analysis, export, ingest, store, view
from piv3etl.cli.common import CommandsGroup, out, reflowed
from piv3etl.cli.nvs import nvs_app

HELP = reflowed("""piv3etl: raw multi-camera captures (Canon, Huawei P20, ZED) → Zarr v3 arrays + Delta Lake manifest
tables.

Every command takes the store, a folder or s3://bucket/prefix, as its first argument. A repeatable option also
takes several values: --pair p20:canon zed:canon. `piv3etl COMMAND --help` shows a command's options and examples.

Exit codes: 0 success · 1 a store, configuration or internal error (one line, no traceback; --verbose shows it) ·
2 a usage error · 3 ingest finished but some inputs failed (see the failures table) · 4 the store is locked by
another run.

Start with: piv3etl sample demo/capture, then piv3etl ingest demo/store demo/capture --no-clip-limits.
""")

app = typer.Typer(add_completion=False, no_args_is_help=True, help=HELP, rich_markup_mode="rich", cls=CommandsGroup)
app.add_typer(nvs_app, name="nvs")


def _version(value: bool) -> None:
    if value:
        out.print(f"piv3etl {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    pass


for group in (ingest, export, analysis, store, view):
    group.commands.register(app)
