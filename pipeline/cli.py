"""``falls``: run scenes, batches and sweeps, check event statistics, view recordings.

Exit codes: 0 success, 1 a run failed or a regression check found a change, 2 bad input
(scene file, --set path or value, missing file, work over the limits, a busy run folder), 130
interrupted (Ctrl-C), 143 terminated (SIGTERM).
"""

from __future__ import annotations

import enum
import os
import shutil
import sys
import tempfile
import urllib.parse
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated

import typer
import typer.core
from rich.console import Console
from rich.table import Table

import sim
from pipeline import batch, files, frames, interrupts, regress, runner, scenes, sweep, viewer
from pipeline.defaults import DEFAULT_SINKS, MAX_STEPS, SinkName
from pipeline.manifest import Manifest, ManifestError

try:  # typer >= 0.17 carries its own copy of click, whose exceptions it raises
    from typer._click import exceptions as click_errors
except ImportError:  # pragma: no cover - older typer on the real click
    from click import exceptions as click_errors


class OneLineErrors(typer.core.TyperGroup):
    """The command group, with usage errors (a bad option value, an unknown option or
    command) as one line on stderr, exit 2, like every other error of the CLI; ``--help``
    keeps its rich layout."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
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
        except interrupts.Interrupted as stop:  # SIGTERM outside a run (loading a scene, a sweep)
            typer.echo("falls: interrupted", err=True)
            sys.exit(stop.exit_code)
        sys.exit(code if isinstance(code, int) else 0)  # typer returns an Exit's code here


app = typer.Typer(
    name="falls",
    cls=OneLineErrors,
    help="Headless simulator of waterfalls and fountains (Howes & Forrest), recorded to Rerun, MCAP and WAV.",
    no_args_is_help=True,
    add_completion=True,
    rich_markup_mode="markdown",
    pretty_exceptions_enable=False,
)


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


class ReportFormat(enum.StrEnum):
    junit = "junit"
    json = "json"


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print one line to stderr and return the Exit to raise."""
    typer.echo(f"falls: {message}", err=True)
    return typer.Exit(code)


def console() -> Console:
    """Tables go to stdout: the terminal's width, or wide enough not to truncate in logs."""
    return Console() if sys.stdout.isatty() else Console(width=220)


def interactive() -> bool:
    """Progress bars only for a person at a terminal, never in CI."""
    return sys.stderr.isatty() and not os.environ.get("CI")


#: A run whose recordings can pass this many bytes says so before it starts.
LARGE_RECORDING = 2e9


def load_scene(path: Path, overrides: list[str] | None) -> scenes.RunSpec:
    try:
        return scenes.load(path, tuple(overrides or ()))
    except scenes.SceneError as error:
        raise fail(str(error)) from None


SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a scene field, PATH=VALUE (repeatable), e.g. `winds.0.speed=12`."),
]
SeedOption = Annotated[int | None, typer.Option(help="Random seed (default: the scene's `seed`).", min=0)]
BindOption = Annotated[
    str,
    typer.Option(
        help="Address the web viewer and its gRPC server listen on (0.0.0.0: every interface, reachable from "
        "other machines).",
    ),
]


@app.command("run")
def run_command(
    scene: Annotated[Path, typer.Argument(help="Scene file (.toml).")],
    set_: SetOption = None,
    seed: SeedOption = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default: `outputs/SCENE/TIME-seedSEED`).")] = None,
    sink: Annotated[
        list[SinkName] | None,
        typer.Option(
            help="Recorder to write (repeatable; default rerun, mcap, audio; also usd, ply). stats.json always."
        ),
    ] = None,
    fps: Annotated[
        float | None,
        typer.Option(
            min=0.001,
            help="Recorded frames per second of simulated time (overrides `recording.fps`; >= 1/dt: every step).",
        ),
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            min=1,
            max=1024,
            help="Threads for the step (default: the cores available); results are identical for any count.",
        ),
    ] = None,
    spawn: Annotated[bool, typer.Option("--spawn", help="Also stream to a native Rerun viewer started now.")] = False,
    connect: Annotated[
        str | None,
        typer.Option(
            "--connect",
            help="Also stream to a running Rerun viewer or server (`rerun+http://HOST:PORT/proxy`, or `default`).",
        ),
    ] = None,
    serve: Annotated[
        bool, typer.Option("--serve", help="Also serve the run live to a browser (Rerun web viewer on --web-port).")
    ] = False,
    web_port: Annotated[int, typer.Option(min=1, max=65535, help="Web viewer port for --serve.")] = viewer.WEB_PORT,
    grpc_port: Annotated[
        int, typer.Option(min=1, max=65535, help="gRPC port for --serve and --spawn.")
    ] = viewer.GRPC_PORT,
    bind: BindOption = viewer.DEFAULT_BIND,
    max_steps: Annotated[int, typer.Option(min=1, help="Refuse a run of more steps than this (duration / dt).")] = (
        MAX_STEPS
    ),
    max_memory: Annotated[
        float | None,
        typer.Option(min=0.001, help="Refuse a run that may need more GB than this (default: 80 % of the RAM)."),
    ] = None,
) -> None:
    """Simulate one scene and record it: `recording.rrd`, `recording.mcap`, `impacts.wav`, `stats.json`.

    `--spawn`, `--connect` and `--serve` stream the run to a viewer while it goes, as well as
    writing the files. `--serve` listens on 127.0.0.1 (this machine only) unless `--bind`
    names another address.

    Examples:

        falls run scenes/fountain.toml

        falls run scenes/horseshoe.toml --set winds.0.speed=6 --seed 3 --out outputs/windy

        falls run scenes/veil.toml --sink rerun --fps 250

        falls run scenes/horseshoe.toml --serve

        falls run scenes/horseshoe.toml --serve --bind 0.0.0.0
    """
    live = live_view(spawn, connect, serve, web_port, grpc_port, bind)
    overrides = list(set_ or [])
    if fps is not None:
        overrides.append(f"recording.fps={fps}")
    run_spec = load_scene(scene, overrides)
    limits = scenes.Limits(steps=max_steps, memory=1e9 * max_memory if max_memory else 0.0)
    try:
        scenes.check_work(run_spec, limits)
    except scenes.SceneError as error:
        raise fail(str(error)) from None
    seed = run_spec.scene.seed if seed is None else seed
    out_dir = out if out is not None else runner.default_run_dir(run_spec, seed)
    chosen = [s.value for s in sink] if sink else list(DEFAULT_SINKS)
    if live is not None and "rerun" not in chosen:
        raise fail("--spawn, --connect and --serve stream the Rerun recording: keep the rerun sink")
    largest = frames.largest_recording(run_spec.recording, run_spec.scene, tuple(chosen))
    if largest > LARGE_RECORDING:
        typer.echo(
            f"falls: note: the recordings may reach {largest / 1e9:.1f} GB (every frame full to max_particles); "
            "lower recording.fps / recording.mist_fps or record a subset (recording.stride, recording.fraction)",
            err=True,
        )
    try:
        threads = runner.available_cores() if threads is None else threads
        result = runner.run(
            run_spec,
            out_dir,
            seed=seed,
            sinks=chosen,
            progress=interactive(),
            threads=threads,
            live=live,
            limits=limits,
            hold_signals=True,
        )
    except OSError as error:  # the output folder cannot be made or written
        raise fail(f"{out_dir}: cannot write the run there: {error.strerror or error}") from None
    except runner.FolderBusy as error:
        raise fail(str(error)) from None
    except interrupts.Interrupted as stop:  # before the run began
        raise fail("interrupted", stop.exit_code) from None
    totals, manifest = result.stats["totals"], result.manifest
    mist = sum(totals[f"mist_{cause.name.lower()}"] for cause in sim.MistCause)
    typer.echo(
        f"{result.status}: {run_spec.scene.name} seed {seed}, {manifest.steps_done} steps in "
        f"{manifest.wall_time:.1f} s; impacts {totals['impacts']}, splits {totals['splits']}, "
        f"coalescences {totals['coalescences']}, mist {mist}"
    )
    typer.echo(f"  -> {result.out_dir}")
    if result.status == "interrupted" or manifest.signal:
        code = interrupts.exit_code(manifest.signal)
        kept = "its files were complete first" if result.status == "completed" else "partial files kept as *.partial"
        raise fail(f"interrupted ({manifest.signal or 'SIGINT'}); {kept}", code)
    if result.status == "failed":
        raise fail(f"run failed: {result.error}", 1)


def live_view(
    spawn: bool, connect: str | None, serve: bool, web_port: int, grpc_port: int, bind: str = viewer.DEFAULT_BIND
) -> viewer.Live | None:
    """The live view asked for on the command line (at most one), or None."""
    asked = [name for name, on in (("--spawn", spawn), ("--connect", connect is not None), ("--serve", serve)) if on]
    if len(asked) > 1:
        raise fail(f"choose one of {', '.join(asked)}")
    if spawn:
        if not viewer.has_display():
            raise fail("--spawn needs a display; use --serve (a browser) or --connect (a viewer elsewhere)")
        return viewer.Live(viewer.LiveMode.SPAWN, grpc_port=grpc_port)
    if connect is not None:
        address = viewer.DEFAULT_GRPC if connect == "default" else connect
        parsed, port = address_port(address)
        if parsed.scheme not in ("rerun", "rerun+http", "rerun+https") or not parsed.hostname or port is None:
            raise fail(f"--connect: expected rerun+http://HOST:PORT/proxy (or `default`), got {connect!r}")
        return viewer.Live(viewer.LiveMode.CONNECT, address=address)
    if serve:
        if web_port == grpc_port:
            raise fail("--web-port and --grpc-port must differ")
        return viewer.Live(viewer.LiveMode.SERVE, serve=web_serve(bind, web_port, grpc_port))
    return None


def web_serve(bind: str, web_port: int, grpc_port: int) -> viewer.WebServe:
    """Where ``--bind``, ``--web-port`` and ``--grpc-port`` say to serve the web viewer (exit 2
    for an address that is not one)."""
    try:
        return viewer.WebServe(viewer.bind_address(bind), web_port, grpc_port)
    except ValueError as error:
        raise fail(str(error)) from None


# --- batch and sweep ---------------------------------------------------------------------------

JobsOption = Annotated[int, typer.Option("--jobs", "-j", min=1, help="Parallel worker processes.")]
ThreadsOption = Annotated[
    int | None,
    typer.Option(min=1, max=1024, help="Step threads per member (default: the cores shared out among the members)."),
]
STATUS_STYLE = {"completed": "green", "interrupted": "yellow", "failed": "red", "invalid": "red"}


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
    table = Table(title=title)
    for column in columns:
        justify = "left" if column in ("label", "scene", "status", "error") else "right"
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


def scheduler_address(value: str | None) -> str | None:
    """``--scheduler``: None, ``local`` or ``tcp://HOST:PORT`` (checked; else exit 2)."""
    if value is None or value == "local":
        return value
    parsed, port = address_port(value)
    if parsed.scheme != "tcp" or not parsed.hostname or port is None or parsed.path not in ("", "/"):
        raise fail(f"--scheduler: expected `local` or `tcp://HOST:PORT` (a Dask scheduler), got {value!r}")
    return value


def run_members(members: list[batch.Member], jobs: int, scheduler: str | None, label: str) -> list[dict]:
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


def chosen_sinks(sink: list[SinkName] | None, stats_only: bool) -> tuple[str, ...]:
    if stats_only:
        return ()
    return tuple(s.value for s in sink) if sink else DEFAULT_SINKS


SinkOption = Annotated[
    list[SinkName] | None,
    typer.Option(help="Recorder to write (repeatable; default rerun, mcap and audio; usd and ply on request)."),
]
StatsOnlyOption = Annotated[bool, typer.Option("--stats-only", help="Write only stats.json and manifest.json.")]


@app.command("batch")
def batch_command(
    paths: Annotated[list[Path], typer.Argument(help="Scene files, or folders of them.")],
    jobs: JobsOption = 2,
    out: Annotated[Path | None, typer.Option(help="Folder for the runs (default: `outputs/batch-TIME`).")] = None,
    set_: SetOption = None,
    sink: SinkOption = None,
    stats_only: StatsOnlyOption = False,
    threads: ThreadsOption = None,
) -> None:
    """Run every scene given (or every scene in a folder) in parallel, one folder each, and
    print a summary table (also written as `summary.csv` and `summary.json`).

    Examples:

        falls batch scenes/ -j 2

        falls batch scenes/fountain.toml scenes/veil.toml --stats-only --out outputs/nightly
    """
    files = scenes.find_scenes(paths)
    if not files:
        raise fail(f"no scene files in {', '.join(map(str, paths))}")
    for path in files:
        load_scene(path, set_)  # every scene is valid before anything runs
    out = writable(out or stamped("batch"))
    sinks = chosen_sinks(sink, stats_only)
    width = max(3, len(str(len(files) - 1)))
    members = [  # numbered folders: two scenes of the same name (from two folders) never share one
        batch.Member.of(f"{k:0{width}d}_{path.stem}", path, out / f"{k:0{width}d}_{path.stem}", tuple(set_ or ()),
                        None, sinks, threads=threads)
        for k, path in enumerate(files)
    ]  # fmt: skip
    rows = run_members(members, jobs, None, "batch")
    csv_path, _ = batch.write_summary(rows, out)
    show_table(rows, f"batch: {len(rows)} scenes", list(batch.SUMMARY_COLUMNS[1:-2]))
    typer.echo(f"summary: {csv_path}")
    report_failures(rows)


@app.command("sweep")
def sweep_command(
    scene: Annotated[Path, typer.Argument(help="Scene file (.toml).")],
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", "-s", help="PATH=V1,V2,... to sweep (repeatable; the product of all lists is run)."),
    ] = None,
    seeds: Annotated[int, typer.Option(min=1, help="Seeds per combination, spawned from the scene's seed.")] = 1,
    jobs: JobsOption = 2,
    out: Annotated[Path | None, typer.Option(help="Sweep folder (default: `outputs/SCENE-sweep-TIME`).")] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(help="Dask scheduler: `local` (a LocalCluster of --jobs workers) or `tcp://HOST:PORT`."),
    ] = None,
    sink: SinkOption = None,
    stats_only: StatsOnlyOption = False,
    threads: ThreadsOption = None,
    member: Annotated[
        int | None, typer.Option(min=0, help="Run only this member (its number in the folder names).")
    ] = None,
) -> None:
    """Run the Cartesian product of parameter values (times seeds) in parallel, one folder per
    member; print and save a summary table and a plot of the main statistics against each
    parameter. Re-running the same command skips members that already completed.

    Examples:

        falls sweep scenes/veil.toml --set winds.0.speed=0,5,10 --set collision.bounce_speed=0.5,1,2 --seeds 3

        falls sweep scenes/fountain.toml --set collision.bounce_speed=0.5,1.5 --stats-only --out outputs/bounce

        falls sweep scenes/fountain.toml --set seed=1,2,3,4 --scheduler tcp://10.0.0.5:8786
    """
    if not set_:
        raise fail("sweep needs at least one --set PATH=V1,V2,...")
    scheduler = scheduler_address(scheduler)
    try:
        axes = sweep.parse_axes(set_)
        out = out or stamped(f"{scenes.load(scene).scene.name}-sweep")
        members = sweep.expand(scene, axes, seeds, out, chosen_sinks(sink, stats_only), threads)
    except scenes.SceneError as error:
        raise fail(str(error)) from None
    writable(out)
    if member is not None:
        if member >= len(members):
            raise fail(f"--member {member}: the sweep has members 0 to {len(members) - 1}")
        chosen = members[member]
        typer.echo(f"member {member} of {len(members)}: {chosen.label}")
        (row,) = run_members([chosen], 1, None, "sweep")
        report_failures([row])
        typer.echo(f"  -> {chosen.out_dir}")
        return
    done = {m.label: row for m in members if (row := batch.completed_row(m)) is not None}
    todo = [m for m in members if m.label not in done]
    if done:
        typer.echo(f"resuming: {len(done)} of {len(members)} members already completed")
    fresh = {row["label"]: row for row in run_members(todo, jobs, scheduler, "sweep")}
    rows = [done.get(m.label) or fresh[m.label] for m in members]
    csv_path, _ = batch.write_summary(rows, out)
    png = sweep.plot(rows, sweep.swept(axes)[1], out / "sweep.png")
    columns = [
        "label",
        *(path for path, _ in sweep.swept(axes)[1]),
        "seed",
        "impacts",
        "splits",
        "coalescences",
        "mist",
        "final_water",
        "wall_time",
        "status",
    ]
    show_table(rows, f"sweep of {scene.name}: {len(rows)} members", columns)
    typer.echo(f"summary: {csv_path}\nplot: {png}")
    report_failures(rows)


# --- regression --------------------------------------------------------------------------------

BaselineOption = Annotated[Path, typer.Option(help="Folder of baseline files (`SCENE.json`).")]


def _measuring(jobs: int):
    """The members' runner for :mod:`pipeline.regress` (with a progress bar at a terminal)."""
    return lambda members: run_members(members, jobs, None, "check")


def _refusals():
    """The errors :mod:`pipeline.regress` raises for what it cannot measure or compare (each
    one line; a :class:`~pipeline.regress.CheckError` carries its exit code)."""
    return (regress.CheckError, regress.BaselineError, ManifestError, scenes.SceneError)


@app.command("baseline")
def baseline_command(
    paths: Annotated[list[Path], typer.Argument(help="Scene files or folders of them.")],
    baseline: BaselineOption = Path("baselines"),
    seeds: Annotated[int, typer.Option(min=1, help="Seeds to record: the scene's seed plus spawned ones.")] = 3,
    set_: SetOption = None,
    jobs: JobsOption = 2,
) -> None:
    """Run scenes with several seeds and store their event statistics as baselines.

    With `--set`, the baseline is of the scene with those overrides, and `falls check` then
    compares only runs with the same overrides.

    Examples:

        falls baseline scenes/ --baseline baselines

        falls baseline scenes/veil.toml --seeds 5

        falls baseline scenes/fountain.toml --set collision.bounce_speed=3 --baseline baselines/fast
    """
    try:
        for written, count in regress.record(paths, baseline, seeds, set_, _measuring(jobs)):
            typer.echo(f"wrote {written} ({count} seeds)")
    except _refusals() as error:
        raise fail(str(error), getattr(error, "code", 2)) from None


@app.command("check")
def check_command(
    paths: Annotated[list[Path], typer.Argument(help="Scene files, folders of them, or finished run folders.")],
    baseline: BaselineOption = Path("baselines"),
    set_: SetOption = None,
    jobs: JobsOption = 2,
    show_all: Annotated[bool, typer.Option("--all", help="List every statistic, not only those that moved.")] = False,
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Compare even if the scene, its duration or overrides differ from the baseline's."
        ),
    ] = False,
    report: Annotated[
        ReportFormat | None, typer.Option(help="Print a machine-readable report (junit or json) instead of the table.")
    ] = None,
) -> None:
    """Compare event statistics with stored baselines; exit 1 if any moved beyond tolerance.

    Scene files are run (statistics only) with the baseline's seeds: on the baseline's
    platform every count must match exactly; elsewhere the mean over seeds must stay within a
    tolerance band. A run folder is compared by its own seed.

    Examples:

        falls check scenes/ --baseline baselines

        falls check scenes/fountain.toml --set collision.bounce_speed=3 --force

        falls check outputs/fountain/20261213-101500-seed7

        falls check scenes/ --report junit > falls-check.xml

    Runs are compared only with a baseline of the same scene text (and terrain files), duration
    and overrides; `--force` compares anyway, to see what a change moves.
    """
    try:
        differences, scenes_compared = regress.check(paths, baseline, set_, _measuring(jobs), force=force)
    except _refusals() as error:
        raise fail(str(error), getattr(error, "code", 2)) from None
    failed = [d for d in differences if d.failed]
    verdict = (
        f"regression: {', '.join(sorted({f'{d.scene}:{d.statistic}' for d in failed}))}"
        if failed
        else f"ok: {len(differences)} statistics of {scenes_compared} scenes match the baselines"
    )
    if report is not None:
        typer.echo(
            regress.junit_report(differences) if report is ReportFormat.junit else regress.json_report(differences)
        )
        if failed:
            raise fail(verdict, 1)
        typer.echo(verdict, err=True)
        return
    shown = differences if show_all else [d for d in differences if d.failed or d.change]
    if shown:  # nothing to list when every statistic matched
        console().print(comparison_table(shown, f"check against {baseline}", len(failed), len(differences)))
    if failed:
        raise fail(verdict, 1)
    typer.echo(verdict)


def comparison_table(shown: list, title: str, regressions: int, comparisons: int):
    """The rich table of the comparisons ``shown`` (:class:`pipeline.regress.Difference`)."""
    table = Table(title=f"{title}: {regressions} regressions in {comparisons} comparisons")
    for column in ("scene", "statistic", "mode", "seed", "baseline", "now", "change", "allowed", "verdict"):
        table.add_column(
            column, justify="left" if column in ("scene", "statistic", "mode", "seed", "verdict") else "right"
        )
    for d in shown:
        mark = "[red]REGRESSION[/]" if d.failed else "[green]ok[/]"
        change = f"{d.change:+.6g}" + (f" ({100 * d.relative:+.1f}%)" if d.baseline else "")
        table.add_row(
            d.scene,
            d.statistic,
            d.mode,
            d.seed,
            f"{d.baseline:.6g}",
            f"{d.measured:.6g}",
            change,
            f"{d.allowed:.3g}",
            mark,
        )
    return table


# --- viewing and listing -----------------------------------------------------------------------


def recording_of(target: Path) -> Path:
    if target.is_dir():
        for name in ("recording.rrd", "recording.rrd.partial", "recording.mcap", "recording.mcap.partial"):
            if (target / name).exists():
                return target / name
        raise fail(f"{target}: no recording.rrd or recording.mcap in this folder")
    if not target.exists():
        raise fail(f"{target}: no such file or folder")
    if not target.name.endswith((".rrd", ".mcap", ".rrd.partial", ".mcap.partial")):
        raise fail(f"{target}: expected a .rrd or .mcap file, or a run folder")
    return target


WebOption = Annotated[bool, typer.Option(help="Serve the web viewer even if a display is available.")]
WebPortOption = Annotated[int, typer.Option(min=1, max=65535, help="HTTP port of the web viewer.")]
ViewerGrpcOption = Annotated[
    int, typer.Option(min=1, max=65535, help="gRPC port the web viewer reads the recording from.")
]


def show(path: Path, web: bool, serve: viewer.WebServe) -> None:
    """Open ``path`` in the viewer until it closes (see :func:`pipeline.viewer.open_viewer`)."""
    code = viewer.open_viewer(path, web, serve)
    if code:
        raise fail(f"the Rerun viewer exited with code {code}", 1)


@app.command("view")
def view_command(
    target: Annotated[Path, typer.Argument(help="A run folder, a .rrd or a .mcap file.")],
    web: WebOption = False,
    port: WebPortOption = viewer.WEB_PORT,
    grpc_port: ViewerGrpcOption = viewer.GRPC_PORT,
    bind: BindOption = viewer.DEFAULT_BIND,
) -> None:
    """Open a recording in the Rerun viewer; without a display, serve the web viewer on
    127.0.0.1 (or the address `--bind` names) and print its address (Ctrl-C stops it).

    Examples:

        falls view outputs/fountain/20261213-101500-seed7

        falls view recording.mcap --web --port 8080

        falls view outputs/fountain/20261213-101500-seed7 --web --bind 0.0.0.0
    """
    serve = web_serve(bind, port, grpc_port)
    show(recording_of(target), web, serve)


@app.command("preview")
def preview_command(
    scene: Annotated[Path, typer.Argument(help="Scene file (.toml).")],
    set_: SetOption = None,
    seed: SeedOption = None,
    out: Annotated[Path | None, typer.Option(help="Preview file (default: `outputs/SCENE/preview.rrd`).")] = None,
    view: Annotated[bool, typer.Option(help="Open the preview in the viewer once written.")] = True,
    web: WebOption = False,
    port: WebPortOption = viewer.WEB_PORT,
    grpc_port: ViewerGrpcOption = viewer.GRPC_PORT,
    bind: BindOption = viewer.DEFAULT_BIND,
) -> None:
    """Show a scene's set-up without simulating it: solids, bounds, sample launches of each
    emitter with their drag-free paths, and the winds over the run.

    Examples:

        falls preview scenes/horseshoe.toml

        falls preview scenes/fountain.toml --set emitters.0.spread_deg=20 --no-view --out aim.rrd
    """
    serve = web_serve(bind, port, grpc_port)
    from pipeline import preview

    run_spec = load_scene(scene, list(set_ or []))
    path = out if out is not None else Path("outputs") / run_spec.scene.name / "preview.rrd"
    try:
        preview.preview(run_spec, path, seed=seed)
    except OSError as error:
        raise fail(f"{path}: cannot write the preview there: {error.strerror or error}") from None
    typer.echo(f"preview: {run_spec.scene.name} -> {path}")
    if view:
        show(path, web, serve)


@app.command("scenes")
def scenes_command(folder: Annotated[Path, typer.Argument(help="Folder of scene files.")] = Path("scenes")) -> None:
    """List the scenes in a folder with their descriptions, validating each; exit 2 if any is invalid.

    Examples:

        falls scenes

        falls scenes my_scenes/
    """
    if not folder.is_dir():
        raise fail(f"{folder}: not a folder")
    table = Table(title=f"scenes in {folder}")
    for column in ("file", "name", "duration", "steps", "emitters", "solids", "winds", "status", "description"):
        table.add_column(column)
    invalid = []
    for path in scenes.find_scenes([folder]):
        try:
            spec = scenes.load(path).scene
        except scenes.SceneError as error:
            invalid.append(str(error))
            table.add_row(path.name, "", "", "", "", "", "", "[red]invalid[/]", error.message)
            continue
        table.add_row(
            path.name,
            spec.name,
            f"{spec.duration:g} s",
            str(spec.step_count),
            str(len(spec.emitters)),
            str(len(spec.solids)),
            str(len(spec.winds)),
            "[green]ok[/]",
            spec.description,
        )
    console().print(table)
    for line in invalid:
        typer.echo(f"falls: {line}", err=True)
    if invalid:
        raise typer.Exit(2)


@app.command("schema")
def schema_command(
    out: Annotated[Path | None, typer.Option(help="Write the schema to this file instead of printing it.")] = None,
) -> None:
    """Print the JSON Schema of the scene format (types, units, ranges, defaults, choices).

    Editors that read JSON Schema for TOML use it: taplo and VS Code's Even Better TOML take a
    `#:schema ./scene.schema.json` first line in a scene file. The bundled copy is
    scenes/scene.schema.json.

    Examples:

        falls schema > my-scenes/scene.schema.json
    """
    from pipeline import schema

    text = schema.schema_text()
    if out is None:
        typer.echo(text, nl=False)
        return
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as error:
        raise fail(f"{out}: cannot write: {error.strerror or error}") from None


class ExportFormat(enum.StrEnum):
    usd = "usd"
    ply = "ply"


def read_manifest(run: Path) -> Manifest:
    """The run folder's manifest, or a one-line error (exit 2) saying what is wrong with it."""
    try:
        return Manifest.of_run(run)
    except ManifestError as error:
        raise fail(str(error)) from None


@app.command("export")
def export_command(
    run: Annotated[Path, typer.Argument(help="A completed run folder.")],
    format: Annotated[ExportFormat, typer.Option("--format", "-f", help="Point cache to write.")] = ExportFormat.usd,
    threads: Annotated[int | None, typer.Option(help="Threads the step uses (default: the cores).", min=1)] = None,
) -> None:
    """Write a run's point cache for DCC tools: an OpenUSD stage (recording.usdc) or PLY per frame.

    The run is simulated again from its scene file, seed and overrides (runs are reproducible,
    so the frames are the recording's, ids included, which the .rrd and MCAP do not keep); the
    scene file must be unchanged since the run. Only the cache is written into the run folder.

    Examples:

        falls export outputs/fountain/20261213-101500-seed7 --format usd

        falls export outputs/veil/latest --format ply
    """
    manifest = read_manifest(run)
    if manifest.status != "completed":
        raise fail(f"{run}: the run is {manifest.status}; export needs a completed run")
    spec = load_scene(Path(manifest.scene_file), list(manifest.overrides))
    if spec.source_hash != manifest.scene_sha256:
        raise fail(f"{manifest.scene_file}: changed since the run (sha256 differs); export re-runs it, so it must not")
    scratch = Path(tempfile.mkdtemp(prefix=".export-", dir=run))
    try:
        result = runner.run(
            spec,
            scratch,
            seed=int(manifest.seed),
            sinks=(format.value,),
            threads=threads or runner.available_cores(),
        )
        if result.status != "completed":
            raise fail(f"export failed: {result.error}", code=1)
        name = "recording.usdc" if format is ExportFormat.usd else "ply"
        target = run / name
        if target.is_dir():
            shutil.rmtree(target)
        os.replace(scratch / name, target)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    typer.echo(f"wrote {target}")


@app.command("info")
def info_command(run: Annotated[Path, typer.Argument(help="A run folder.")]) -> None:
    """Summarise a run from its manifest and statistics.

    Examples:

        falls info outputs/fountain/20261213-101500-seed7
    """
    manifest = read_manifest(run)
    typer.echo(
        f"{manifest.scene}: {manifest.status}, seed {manifest.seed}, {manifest.steps_done or 0}/{manifest.steps} steps"
    )
    typer.echo(f"  scene file {manifest.scene_file} (sha256 {manifest.scene_sha256[:12]})")
    if manifest.overrides:
        typer.echo(f"  overrides {' '.join(manifest.overrides)}")
    if manifest.wall_time is not None:
        typer.echo(
            f"  wall time {manifest.wall_time:.1f} s, "
            f"{(manifest.particle_steps_per_second or 0.0) / 1e6:.2f} M particle-steps/s"
        )
    if manifest.error:
        typer.echo(f"  error: {manifest.error}")
    frames_done = manifest.frames_done or 0
    for file in (manifest.files or {}).values():
        size = (run / file).stat().st_size if (run / file).exists() else 0
        per_frame = f", {size / frames_done / 1e3:.0f} kB a frame" if frames_done and "recording" in file else ""
        typer.echo(f"  {file}  {size / 1e6:.1f} MB{per_frame}")
    stats_path = next((run / n for n in ("stats.json", "stats.json.partial") if (run / n).exists()), None)
    if stats_path is not None:
        try:
            stats = files.read_json(stats_path)
            totals, rates, ledger = stats["totals"], stats["rates"], stats["mass_ledger"]
        except files.FileProblem as error:
            raise fail(str(error)) from None
        except (ValueError, KeyError, TypeError) as error:
            raise fail(f"{stats_path}: damaged ({type(error).__name__}: {error})") from None
        table = Table(title="event totals")
        table.add_column("statistic")
        table.add_column("total", justify="right")
        table.add_column("per second", justify="right")
        for name, total in totals.items():
            if total:
                table.add_row(name, str(total), f"{rates.get(name, 0.0):.1f}")
        console().print(table)
        typer.echo(
            f"  mass: water {ledger['water']:.6g} + mist {ledger['mist']:.3g} + removed {ledger['removed']:.6g} kg"
            f" = emitted {ledger['emitted']:.6g} kg (error {ledger['error']:.2g})"
        )


def main() -> None:
    """The CLI (``falls`` itself starts in :mod:`pipeline.entry`, which handles signals first)."""
    interrupts.install_terminate()
    app()


if __name__ == "__main__":
    main()
