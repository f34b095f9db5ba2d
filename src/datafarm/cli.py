"""The one command-line interface: `datafarm <verb>`.

Each verb is a thin wrapper: it parses options and calls a function of its pipeline
stage. Errors that a user caused (`DatafarmError`) become a one-line message on stderr
and exit code 2; nothing half-written is left behind (writers rename temporary files).
"""

from __future__ import annotations

import sys

import typer

from datafarm import __version__
from datafarm.errors import DatafarmError

app = typer.Typer(
    name="datafarm",
    help="Distribution-aligned TAMP demonstrations for fine-tuning VLA models.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"datafarm {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """datafarm: generate, align, record and score robot demonstrations."""


def run() -> None:
    """Console-script entry point: run the app, turning DatafarmError into one line and exit 2."""
    try:
        app()
    except DatafarmError as exc:
        print(f"datafarm: error: {exc}", file=sys.stderr)
        sys.exit(2)
