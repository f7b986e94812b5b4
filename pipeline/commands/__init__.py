"""The ``falls`` command line: one typer app (:mod:`pipeline.commands.common`), one module per
command or close group of commands, each registering its commands on the app when imported.

Exit codes: 0 success, 1 a run failed or a regression check found a change, 2 bad input
(scene file, --set path or value, missing file, work over the limits, a busy run folder), 130
interrupted (Ctrl-C), 143 terminated (SIGTERM).

Importing this package loads typer and the command modules only (see
:mod:`pipeline.commands.common`): ``falls --help`` and shell completion stay light.
"""

from __future__ import annotations

import importlib
from typing import Annotated

import typer

from pipeline import interrupts
from pipeline.commands.common import app

__all__ = ["app", "main"]

#: The command modules, in the order ``falls --help`` lists their commands.
MODULES = ("run", "many", "check", "view", "folders")
for _name in MODULES:
    importlib.import_module(f"{__name__}.{_name}")


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"falls {version('falls')}")
        raise typer.Exit()


@app.callback()
def falls(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Headless simulator of waterfalls, fountains and falling water (Howes & Forrest).

    Every run writes a Rerun recording, an MCAP file, a WAV of the impact sound and its event
    statistics. Exit codes: 0 ok, 1 run failed or regression found, 2 bad input, 130 interrupted,
    143 terminated.
    """


def main() -> None:
    """The CLI (``falls`` itself starts in :mod:`pipeline.entry`, which handles signals first)."""
    interrupts.install_terminate()
    app()
