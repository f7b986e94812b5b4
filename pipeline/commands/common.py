"""The ``falls`` typer app, and what its commands share: one-line errors, options, tables.

Nothing here, and nothing a command module imports at its top, loads more than typer and the
standard library: ``falls --help``, ``--version``, a command's ``--help`` and shell completion
import the command modules only. A command imports the simulation, the recorders and the
runner (numpy, scipy, numba, rerun-sdk: seconds of CPU) inside its function, when it runs.
"""

from __future__ import annotations

import os
import sys
import tempfile
import urllib.parse
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
import typer.core

from pipeline import interrupts, viewer
from pipeline.defaults import DEFAULT_SINKS, SinkName

if TYPE_CHECKING:
    from rich.console import Console, JustifyMethod
    from typer._click import exceptions as click_errors

    from pipeline import batch, scenes
else:
    try:  # typer >= 0.17 carries its own copy of click, whose exceptions it raises
        from typer._click import exceptions as click_errors
    except ImportError:  # pragma: no cover - older typer on the real click
        from click import exceptions as click_errors


class OneLineErrors(typer.core.TyperGroup):
    """The command group, with usage errors (a bad option value, an unknown option or
    command) as one line on stderr, exit 2, like every other error of the CLI; ``--help``
    keeps its rich layout. A command that ends after a signal came (:mod:`pipeline.interrupts`
    only remembers it) exits with the signal's code, saying so if the command did not."""

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(
                args, prog_name, complete_var, standalone_mode=False, windows_expand_args=windows_expand_args, **extra
            )
        try:
            try:
                code = super().main(
                    args,
                    prog_name,
                    complete_var,
                    standalone_mode=False,
                    windows_expand_args=windows_expand_args,
                    **extra,
                )
            except Exception:
                # A signal while a command imports its libraries comes out of an extension
                # module as "ImportError: initialization failed": it is the signal's.
                interrupts.stop_if_received()
                raise
        except click_errors.NoArgsIsHelpError as error:  # `falls` alone: its help is already printed
            sys.exit(error.exit_code)
        except click_errors.UsageError as error:
            command = error.ctx.command_path if error.ctx is not None else "falls"
            message = " ".join(error.format_message().split())
            typer.echo(f"falls: {command}: {message} (see `{command} --help`)", err=True)
            sys.exit(error.exit_code)
        except click_errors.ClickException as error:
            typer.echo(f"falls: {' '.join(error.format_message().split())}", err=True)
            sys.exit(error.exit_code)
        except typer.Abort:
            typer.echo("falls: interrupted", err=True)
            sys.exit(130)
        except interrupts.Interrupted as stop:  # a signal outside a run (loading a scene, a sweep)
            typer.echo("falls: interrupted", err=True)
            interrupts.ignore_further()
            sys.exit(stop.exit_code)
        code = code if isinstance(code, int) else 0  # typer returns an Exit's code here
        if interrupts.received is not None:  # one that came as the command ended
            if not code:
                typer.echo("falls: interrupted", err=True)
            code = 128 + interrupts.received
            interrupts.ignore_further()
        sys.exit(code)


app = typer.Typer(
    name="falls",
    cls=OneLineErrors,
    help="Headless simulator of waterfalls and fountains (Howes & Forrest), recorded to Rerun, MCAP and WAV.",
    no_args_is_help=True,
    add_completion=True,
    rich_markup_mode="markdown",
    pretty_exceptions_enable=False,
)


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print one line to stderr and return the Exit to raise."""
    typer.echo(f"falls: {message}", err=True)
    return typer.Exit(code)


def console() -> Console:
    """Tables go to stdout: the terminal's width, or wide enough not to truncate in logs."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=220)


def interactive() -> bool:
    """Progress bars only for a person at a terminal, never in CI."""
    return sys.stderr.isatty() and not os.environ.get("CI")


def load_scene(path: Path, overrides: list[str] | None, limits: scenes.Limits | None = None) -> scenes.RunSpec:
    """The scene file at ``path`` with ``overrides``, its terrain read within the memory of
    ``limits``; one line and exit 2 if it cannot be used."""
    from pipeline import scenes

    try:
        return scenes.load(path, tuple(overrides or ()), limits)
    except scenes.SceneError as error:
        raise fail(str(error)) from None


SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a scene field, PATH=VALUE (repeatable), e.g. `winds.0.speed=12`."),
]
SeedOption = Annotated[int | None, typer.Option(help="Random seed (default: the scene's `seed`).", min=0)]
JobsOption = Annotated[int, typer.Option("--jobs", "-j", min=1, help="Parallel worker processes.")]
ThreadsOption = Annotated[
    int | None,
    typer.Option(min=1, max=1024, help="Step threads per member (default: the cores shared out among the members)."),
]
SinkOption = Annotated[
    list[SinkName] | None,
    typer.Option(help="Recorder to write (repeatable; default rerun, mcap and audio; usd and ply on request)."),
]
StatsOnlyOption = Annotated[bool, typer.Option("--stats-only", help="Write only stats.json and manifest.json.")]
BindOption = Annotated[
    str,
    typer.Option(
        help="Address the web viewer and its gRPC server listen on (0.0.0.0: every interface, reachable from "
        "other machines).",
    ),
]
STATUS_STYLE = {"completed": "green", "interrupted": "yellow", "failed": "red", "invalid": "red"}


def chosen_sinks(sink: list[SinkName] | None, stats_only: bool) -> tuple[str, ...]:
    if stats_only:
        return ()
    return tuple(s.value for s in sink) if sink else DEFAULT_SINKS


def writable(folder: Path) -> Path:
    """``folder``, made if missing, once a file can be written in it; else one line, exit 2."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".falls-probe-"):
            pass
    except OSError as error:
        raise fail(f"{folder}: cannot write there: {error.strerror or error}") from None
    return folder


def stamped(prefix: str) -> Path:
    return Path("outputs") / f"{prefix}-{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}"


def show_table(rows: list[dict], title: str, columns: list[str]) -> None:
    from rich.table import Table

    table = Table(title=title)
    for column in columns:
        justify: JustifyMethod = "left" if column in ("label", "scene", "status", "error") else "right"
        table.add_column(column, justify=justify, min_width=len(column))
    for row in rows:
        cells = []
        for column in columns:
            value = row.get(column, "")
            text = f"{value:.2f}" if isinstance(value, float) else str(value)
            if column == "status":
                text = f"[{STATUS_STYLE.get(value, 'white')}]{text}[/]"
            cells.append(text)
        table.add_row(*cells)
    console().print(table)


def address_port(address: str) -> tuple[urllib.parse.SplitResult, int | None]:
    """``address`` split into its parts, and its port (None if missing or not a number)."""
    try:
        parsed = urllib.parse.urlsplit(address)
    except ValueError:  # a malformed host ("tcp://[::1"): no parts, so the caller's check fails
        return urllib.parse.SplitResult("", "", "", "", ""), None
    try:
        return parsed, parsed.port
    except ValueError:
        return parsed, None


def run_members(members: list[batch.Member], jobs: int, scheduler: str | None, label: str) -> list[dict]:
    """Run ``members`` (:func:`pipeline.batch.execute`), with a progress bar at a terminal."""
    from rich.console import Console

    from pipeline import batch

    bar = None
    if interactive():
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(
            TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=Console(stderr=True)
        )
        bar.start()
        task = bar.add_task(label, total=len(members))
    try:
        return batch.execute(
            members, jobs=jobs, scheduler=scheduler, on_done=(lambda _: bar.advance(task)) if bar else None
        )
    except batch.SchedulerError as error:
        raise fail(str(error)) from None
    finally:
        if bar is not None:
            bar.stop()


def report_failures(rows: list[dict]) -> None:
    """A line on stderr per member that did not complete, and exit 1 if there was one."""
    failed = [row for row in rows if row["status"] != "completed"]
    for row in failed:
        typer.echo(f"falls: {row['label']}: {row['status']}: {row['error']}", err=True)
    if failed:
        raise typer.Exit(1)


def web_serve(bind: str, web_port: int, grpc_port: int) -> viewer.WebServe:
    """Where ``--bind``, ``--web-port`` and ``--grpc-port`` say to serve the web viewer (exit 2
    for an address that is not one)."""
    try:
        return viewer.WebServe(viewer.bind_address(bind), web_port, grpc_port)
    except ValueError as error:
        raise fail(str(error)) from None
