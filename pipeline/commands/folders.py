"""``falls scenes``, ``falls schema``, ``falls info`` and ``falls export``: scene files and
run folders, listed, described and exported."""

from __future__ import annotations

import enum
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pipeline.commands.common import app, console, fail, load_scene

if TYPE_CHECKING:
    from pipeline.manifest import Manifest


@app.command("scenes")
def scenes_command(folder: Annotated[Path, typer.Argument(help="Folder of scene files.")] = Path("scenes")) -> None:
    """List the scenes in a folder with their descriptions, validating each; exit 2 if any is invalid.

    Examples:

        falls scenes

        falls scenes my_scenes/
    """
    if not folder.is_dir():
        raise fail(f"{folder}: not a folder")
    from rich.table import Table

    from pipeline import scenes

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
    from pipeline import files

    try:
        files.write_atomic(out, text)  # never into a FIFO (a hang) nor through a symlink
    except files.FileProblem as error:
        raise fail(str(error)) from None
    except OSError as error:
        raise fail(f"{out}: cannot write: {error.strerror or error}") from None


class ExportFormat(enum.StrEnum):
    usd = "usd"
    ply = "ply"


def read_manifest(run: Path) -> Manifest:
    """The run folder's manifest, or a one-line error (exit 2) saying what is wrong with it."""
    from pipeline.manifest import Manifest, ManifestError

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
    scene file must be unchanged since the run. Only the cache is written into the run folder (and
    listed in its manifest); the folder is locked meanwhile, so no run writes into it.

    Examples:

        falls export outputs/fountain/20261213-101500-seed7 --format usd

        falls export outputs/veil/latest --format ply
    """
    from pipeline import files, runner

    name = "recording.usdc" if format is ExportFormat.usd else "ply"
    read_manifest(run)  # a folder that is no run folder is one line before anything else
    try:
        with files.locked(run):  # no run nor other export writes into the folder meanwhile
            manifest = read_manifest(run)  # as it is now that nothing else can change it
            if manifest.status != "completed":
                raise fail(f"{run}: the run is {manifest.status}; export needs a completed run")
            spec = load_scene(Path(manifest.scene_file), list(manifest.overrides))
            if spec.source_hash != manifest.scene_sha256:
                raise fail(
                    f"{manifest.scene_file}: changed since the run (sha256 differs); export re-runs it, so it must not"
                )
            _export_room(run, name, manifest)  # refused before the run is simulated again
            target = _export(run, name, spec, manifest, threads or runner.available_cores())
    except files.FileProblem as error:
        raise fail(str(error)) from None
    except OSError as error:  # a read-only folder, a full disk
        raise fail(f"{run}: cannot write the export there: {error.strerror or error}") from None
    typer.echo(f"wrote {target}")


def _export_room(run: Path, name: str, manifest: Manifest) -> Callable[[], None]:
    """What clears the way for the cache ``name`` in the run folder ``run`` (a callable), or a
    :class:`~pipeline.files.FileProblem` if the name is taken by something falls did not write:
    only a cache falls wrote there (listed in the manifest: the run's own ``--sink usd``, an
    earlier export) is replaced, and of a ``ply`` folder only its frames."""
    from pipeline import files
    from pipeline.sinks.usd import FRAME_NAME

    path = run / name
    found = files.kind(path)
    listed = name in (manifest.files or {}).values()
    if found is None:
        return lambda: None
    if name == "ply" and found == "folder" and listed:
        frames, others = files.own_entries(path, FRAME_NAME)
        if others:
            raise files.holds_others(path, others)

        def clear() -> None:
            for frame in frames:
                files.remove_file(frame)
            os.rmdir(path)

        return clear
    if name != "ply" and found == "file" and listed:
        return lambda: None  # replaced atomically by the rename
    raise files.FileProblem(path, files.in_the_way(found, folder=name == "ply"))


def _export(run: Path, name: str, spec, manifest: Manifest, threads: int) -> Path:
    """Simulate the run again into a scratch folder of its own inside ``run`` and move the
    cache ``name`` into place (:func:`_export_room` looks again first), listing it in the
    manifest; the scratch folder (this export's own) goes, however the export ends."""
    import dataclasses

    from pipeline import files, interrupts, runner

    scratch = Path(tempfile.mkdtemp(prefix=".export-", dir=run))
    try:
        result = runner.run(
            spec,
            scratch,
            seed=int(manifest.seed),
            sinks=(name if name == "ply" else "usd",),
            threads=threads,
            run_id=manifest.run_id or run.resolve().name,  # the cache names the run, not the scratch folder
        )
        signal = result.manifest.signal
        if result.status == "interrupted" or signal:  # a signal before the cache was written: none is
            raise fail(f"interrupted ({signal or 'SIGINT'}); nothing exported", interrupts.exit_code(signal))
        if result.status != "completed":
            raise fail(f"export failed: {result.error}", code=1)
        target = run / name
        interrupts.stop_if_received()  # one since the run ended: the cache stays out too
        clear = _export_room(run, name, manifest)  # as the folder is now, after the simulation
        if name == "ply":
            clear()
            files.rename_new(scratch / name, target)
        else:
            files.refuse_unless_file(target)
            os.replace(scratch / name, target)
        listed = dict(manifest.files or {}) | {name: name}  # what a later run into the folder may remove
        dataclasses.replace(manifest, files=listed).write(run / "manifest.json")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return target


@app.command("info")
def info_command(run: Annotated[Path, typer.Argument(help="A run folder.")]) -> None:
    """Summarise a run from its manifest and statistics.

    Examples:

        falls info outputs/fountain/20261213-101500-seed7
    """
    from pipeline import files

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
        from rich.table import Table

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
