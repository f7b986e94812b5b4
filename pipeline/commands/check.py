"""``falls baseline`` and ``falls check``: event statistics stored, and compared with what is
stored (the measuring and comparing is :mod:`pipeline.regress`'s; these parse and print)."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated

import typer

from pipeline.commands.common import JobsOption, SetOption, app, console, fail, run_members
from pipeline.defaults import MAX_SEEDS


class ReportFormat(enum.StrEnum):
    junit = "junit"
    json = "json"


BaselineOption = Annotated[Path, typer.Option(help="Folder of baseline files (`SCENE.json`).")]


def _measuring(jobs: int):
    """The members' runner for :mod:`pipeline.regress` (with a progress bar at a terminal)."""
    return lambda members: run_members(members, jobs, None, "check")


def _refusals():
    """The errors :mod:`pipeline.regress` raises for what it cannot measure or compare (each
    one line; a :class:`~pipeline.regress.CheckError` carries its exit code)."""
    from pipeline import regress, scenes
    from pipeline.manifest import ManifestError

    return (regress.CheckError, regress.BaselineError, ManifestError, scenes.SceneError)


@app.command("baseline")
def baseline_command(
    paths: Annotated[list[Path], typer.Argument(help="Scene files or folders of them.")],
    baseline: BaselineOption = Path("baselines"),
    seeds: Annotated[
        int, typer.Option(min=1, max=MAX_SEEDS, help="Seeds to record: the scene's seed plus spawned ones.")
    ] = 3,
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
    from pipeline import regress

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
    show_all: Annotated[bool, typer.Option("--all", help="List every comparison, not only regressions.")] = False,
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
    from pipeline import regress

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
    shown = differences if show_all else [d for d in differences if d.failed]
    if shown:  # nothing to list when every statistic matched
        console().print(comparison_table(shown, f"check against {baseline}", len(failed), len(differences)))
    if failed:
        raise fail(verdict, 1)
    typer.echo(verdict)


def comparison_table(shown: list, title: str, regressions: int, comparisons: int):
    """The rich table of the comparisons ``shown`` (:class:`pipeline.regress.Difference`)."""
    from rich.table import Table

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
