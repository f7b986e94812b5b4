"""``falls batch`` and ``falls sweep``: many runs at once, with a summary."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pipeline.commands.common import (
    JobsOption,
    SetOption,
    SinkOption,
    StatsOnlyOption,
    ThreadsOption,
    address_port,
    app,
    chosen_sinks,
    fail,
    load_scene,
    report_failures,
    run_members,
    show_table,
    stamped,
    writable,
)
from pipeline.files import FileProblem


def summarise(rows: list[dict], out: Path) -> Path:
    """Write the summary of ``rows`` into ``out``, merged with what another batch or sweep wrote
    there (:func:`pipeline.batch.write_summary`); its CSV's path, or one line and exit 2."""
    from pipeline import batch

    try:
        return batch.write_summary(rows, out)[0]
    except FileProblem as error:
        raise fail(str(error)) from None
    except OSError as error:
        raise fail(f"{out}: cannot write the summary there: {error.strerror or error}") from None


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
    from pipeline import batch, scenes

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
    csv_path = summarise(rows, out)
    show_table(rows, f"batch: {len(rows)} scenes", list(batch.SUMMARY_COLUMNS[1:-2]))
    typer.echo(f"summary: {csv_path}")
    report_failures(rows)


def scheduler_address(value: str | None) -> str | None:
    """``--scheduler``: None, ``local`` or ``tcp://HOST:PORT`` (checked; else exit 2)."""
    if value is None or value == "local":
        return value
    parsed, port = address_port(value)
    if parsed.scheme != "tcp" or not parsed.hostname or port is None or parsed.path not in ("", "/"):
        raise fail(f"--scheduler: expected `local` or `tcp://HOST:PORT` (a Dask scheduler), got {value!r}")
    return value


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
    from pipeline import batch, scenes, sweep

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
    done = {m.label: found for m in members if (found := batch.completed_row(m)) is not None}
    todo = [m for m in members if m.label not in done]
    if done:
        typer.echo(f"resuming: {len(done)} of {len(members)} members already completed")
    fresh = {row["label"]: row for row in run_members(todo, jobs, scheduler, "sweep")}
    rows = [done.get(m.label) or fresh[m.label] for m in members]
    csv_path = summarise(rows, out)
    try:
        png = sweep.plot(rows, sweep.swept(axes)[1], out / "sweep.png")
    except (OSError, FileProblem) as error:
        raise fail(f"{out / 'sweep.png'}: cannot write the plot: {getattr(error, 'problem', None) or error}") from None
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
