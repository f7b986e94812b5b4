"""The one time loop: build the scene, step it, fan each step out to the sinks.

A run writes one folder::

    recording.rrd  recording.mcap  impacts.wav  stats.json  manifest.json

Files are written as ``<name>.partial`` and renamed only when the run completes; an
interrupted or failed run keeps the ``.partial`` names (closed properly where possible, so they
stay readable) and its manifest says ``"status": "interrupted"`` or ``"failed"``. While a run
is going the manifest says ``"running"``.

The folder is shared ground (:mod:`pipeline.files`): one run writes into it at a time (a lock),
nothing is written through a symlink or into a FIFO, and a run removes only what an earlier
run's manifest lists as written by it (regular files at falls' own names, and the PLY frames
of its ``ply`` folder), never a folder of someone else's. Whatever else stands where this run
writes is refused before anything is written (:class:`~pipeline.files.FileProblem`, one line).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import secrets
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

import sim
from pipeline import files, interrupts, scenes, warmup
from pipeline.defaults import DEFAULT_SINKS
from pipeline.frames import Framer, largest_recording
from pipeline.manifest import Manifest, ManifestError, RunStatus
from pipeline.memory import retain_freed_memory
from pipeline.scenes import RunSpec
from pipeline.sinks.audio import AudioSink
from pipeline.sinks.base import RunContext, Sink, Sound, StepFrame, embeds_audio, partial_name
from pipeline.sinks.mcap import FoxgloveServe, McapSink
from pipeline.sinks.rerun import RerunSink
from pipeline.sinks.stats import StatsSink
from pipeline.sinks.usd import FRAME_NAME, PlySink, UsdSink
from pipeline.viewer import Live

#: Selectable recorders, by name (:class:`pipeline.defaults.SinkName`; the default ones are
#: :data:`DEFAULT_SINKS`); stats.json and manifest.json are always written.
SINKS: dict[str, Callable[[], Sink]] = {
    "rerun": RerunSink,
    "mcap": McapSink,
    "audio": AudioSink,
    "usd": UsdSink,
    "ply": PlySink,
}
#: Sinks close in this order: the sound's maker before the sinks that embed it.
CLOSE_ORDER = ("stats", "audio", "mcap", "rerun")
OUTPUT_FILES = ("recording.rrd", "recording.mcap", "impacts.wav", "stats.json", "recording.usdc", "ply")
#: Outputs that are folders (of PLY frames, :data:`pipeline.sinks.usd.FRAME_NAME`), not files.
OUTPUT_FOLDERS = ("ply",)
RECORDING_NAMESPACE = uuid.UUID("6f0c1b8e-7d0a-4a53-9a38-8f1f0c2a6d15")


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    status: str  # completed | interrupted | failed
    manifest: Manifest  # as written to the folder's manifest.json
    stats: dict
    error: str | None = None


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("falls", "numpy", "scipy", "rerun-sdk", "foxglove-sdk", "soundfile"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def recording_id(run: RunSpec, seed: int) -> str:
    """Stable id of a run's recordings: the same scene text, overrides and seed give the same id."""
    key = f"{run.source_hash}|{seed}|{'|'.join(run.overrides)}"
    return str(uuid.uuid5(RECORDING_NAMESPACE, key))


def default_run_dir(run: RunSpec, seed: int, root: Path = Path("outputs")) -> Path:
    """``root/<scene>/<UTC time>-seed<seed>``."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return root / run.scene.name / f"{stamp}-seed{seed}"


#: Space kept aside in a run folder (``.reserve-<random>``, named in the manifest) while a run
#: writes, freed just before the final manifest is written, so that a disk that fills up still
#: gets a manifest saying so.
RESERVE = ".reserve"
RESERVE_BYTES = 256 * 1024
#: A run that leaves less free space than this on its file system is taken to have filled it:
#: its writers may have lost data (the Rerun SDK only logs write errors), so it is failed.
FULL_DISK_BYTES = 1 << 20
#: A run stops stepping once less than this is free (:class:`DiskFilled`): room for what its
#: writers still hold (an MCAP chunk, the Rerun SDK's batches) to reach the disk as they close.
STOP_BYTES = 2 * FULL_DISK_BYTES


class DiskFilled(Exception):
    """The run folder's file system has less than :data:`STOP_BYTES` free while the run
    writes: the run stops at once (the Rerun and Foxglove SDKs only log their write errors, so
    a run that went on would simulate to its end for files it can no longer write)."""


def _free_bytes(folder: Path) -> int:
    try:
        info = os.statvfs(folder)
    except OSError:
        return 1 << 62
    return info.f_bavail * info.f_frsize


def free_bytes_at(folder: Path) -> int:
    """Bytes free on the file system that holds (or will hold) ``folder``: that of its
    nearest existing ancestor."""
    folder = Path(os.path.abspath(folder))
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return _free_bytes(folder)


def _progress(enabled: bool, total: int, label: str):
    if not enabled:
        return None
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn(label),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    bar.start()
    return bar, bar.add_task(label, total=total)


def run(
    run_spec: RunSpec,
    out_dir: Path,
    *,
    seed: int | None = None,
    sinks: Sequence[str] = DEFAULT_SINKS,
    extra_sinks: Sequence[Sink] = (),
    progress: bool = False,
    threads: int = 1,
    live: Live | None = None,
    limits: scenes.Limits | None = None,
    hold_signals: bool = False,
    run_id: str | None = None,
    foxglove: FoxgloveServe | None = None,
) -> RunResult:
    """Simulate ``run_spec`` to its duration, recording with ``sinks`` into ``out_dir``; the
    step runs on ``threads`` threads (the results do not depend on it). A run asking for more
    work than ``limits`` raises :class:`~pipeline.scenes.SceneError` before anything is written.
    Ctrl-C and SIGTERM end the run cleanly (:mod:`pipeline.interrupts`); with ``hold_signals``
    (a command that exits after the run) signals after it are still only remembered.
    ``run_id`` names the run in its manifest and recordings (default: ``out_dir``'s name; a
    re-run into a scratch folder, as ``falls export`` makes, passes the original run's id).
    ``live`` streams the Rerun recording to a viewer (:class:`pipeline.viewer.Live`), ``foxglove``
    serves the MCAP's channels to Foxglove (:class:`pipeline.sinks.mcap.FoxgloveServe`)."""
    scenes.check_work(run_spec, limits or scenes.Limits(), tuple(sinks))
    retain_freed_memory()
    spec = run_spec.scene
    seed = spec.seed if seed is None else int(seed)
    unknown = sorted(set(sinks) - set(SINKS))
    if unknown:
        raise ValueError(f"unknown sink {unknown[0]!r}; choose from {', '.join(SINKS)}")
    out_dir = Path(out_dir)
    with interrupts.Guard(keep=hold_signals) as guard, _locked(out_dir):
        manifest: Manifest | None = None
        reserve = out_dir / f"{RESERVE}-{secrets.token_hex(6)}"
        try:
            planned = make_room(out_dir, sinks)
            started = datetime.now(UTC)
            rid = recording_id(run_spec, seed)
            framer = Framer(run_spec.recording, spec.step_count, spec.dt)
            manifest = Manifest(
                status=RunStatus.RUNNING,
                scene=spec.name,
                description=spec.description,
                scene_file=run_spec.source,
                scene_sha256=run_spec.source_hash,
                seed=seed,
                overrides=run_spec.overrides,
                run_id=run_id or out_dir.name,
                recording_id=rid,
                steps=spec.step_count,
                dt=spec.dt,
                duration=spec.step_count * spec.dt,
                sinks=tuple(name for name in SINKS if name in sinks),
                recording_fps=run_spec.recording.fps,
                recording_mist_fps=run_spec.recording.mist_fps,
                frames=int(np.count_nonzero(framer.water_frames)),
                mist_frames=int(np.count_nonzero(framer.mist_frames)),
                recording_bytes_at_most=largest_recording(run_spec.recording, spec, tuple(sinks)),
                threads=threads,
                versions=package_versions(),
                command=tuple(sys.argv),
                started=started.isoformat(),
                files=planned,  # what this run is about to write: a later run may remove it
                reserve=reserve.name,
            )
            manifest.write(out_dir / "manifest.json")
            try:
                with files.create_new(reserve) as stream:
                    stream.write(b"\0" * RESERVE_BYTES)
            except OSError:  # no room even to begin: leave nothing that says "running"
                files.remove_file(reserve)
                files.remove_file(out_dir / "manifest.json")
                raise
            guard.check()  # a signal while the folder was readied: stop before the scene is built
        except interrupts.Interrupted:  # before the run began: say so if it had said "running"
            files.remove_file(reserve)
            if files.kind(out_dir / "manifest.json") == "file" and manifest is not None:
                manifest = dataclasses.replace(
                    manifest,
                    status=RunStatus.INTERRUPTED,
                    signal=guard.signal_name,
                    steps_done=0,
                    files={},
                    reserve=None,
                )
                manifest.write(out_dir / "manifest.json")
            raise
        manifest, written, summary = _simulate(
            run_spec, manifest, out_dir, seed, sinks, extra_sinks, progress, threads, (live, foxglove), framer, guard
        )
        manifest = dataclasses.replace(
            manifest, signal=guard.signal_name, files=written, totals=summary.get("totals", {}), reserve=None
        )
        files.remove_file(reserve)
        manifest.write(out_dir / "manifest.json")
    return RunResult(out_dir, manifest.status, manifest, summary, manifest.error)


#: Another run is writing into the same run folder (one line; see :func:`pipeline.files.locked`).
FolderBusy = files.FolderBusy


@contextlib.contextmanager
def _locked(out_dir: Path):
    """Hold the run folder ``out_dir`` (made if missing) while a run writes into it: a second
    writer (a run, an export) is refused (:class:`FolderBusy`) instead of interleaving its
    files with the first's (:func:`pipeline.files.locked`)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with files.locked(out_dir):
        yield


def output_names(sinks: Sequence[str]) -> dict[str, str]:
    """{final name: name while written} of the files (and the ``ply`` folder) a run with
    ``sinks`` writes, stats.json included."""
    chosen: list[Any] = [StatsSink, *(SINKS[name] for name in SINKS if name in sinks)]
    return {sink.file_name: partial_name(sink.file_name) for sink in chosen}


#: Every name a run of any sinks writes, final and partial (what :func:`make_room` looks at).
ALL_NAMES = {name for pair in output_names(tuple(SINKS)).items() for name in pair}
FOLDER_NAMES = {name for pair in output_names(("ply",)).items() for name in pair if pair[0] in OUTPUT_FOLDERS}


def earlier_run(out_dir: Path) -> Manifest | None:
    """The manifest of the run that wrote into ``out_dir`` before (None if there is none); a
    :class:`~pipeline.files.FileProblem` if ``manifest.json`` there is no falls manifest (a
    symlink, a folder, a FIFO, a file that does not read as one): falls replaces only its own."""
    path = out_dir / "manifest.json"
    found = files.kind(path)
    if found is None:
        return None
    if found != "file":
        raise files.FileProblem(path, files.in_the_way(found))
    try:
        return Manifest.read(path)
    except ManifestError as error:
        problem = str(error).removeprefix(f"{path}: ")
        raise files.FileProblem(path, f"{problem}: not a falls run's manifest, which falls would replace") from None


def make_room(out_dir: Path, sinks: Sequence[str]) -> dict[str, str]:
    """Clear ``out_dir`` for a run with ``sinks``, and return its :func:`output_names`.

    Removed: what the earlier run's manifest lists as written (:func:`earlier_run`), at falls'
    own names, if it is a regular file (or, for ``ply``, the PLY frames of a folder; the folder
    goes too once empty), so that an earlier run's outputs never pass for this run's. Refused
    with a :class:`~pipeline.files.FileProblem` naming it, before anything is removed: anything
    else where this run writes (a symlink, a FIFO, a folder where a file goes, a file where a
    folder goes, a file or frame falls did not write). Anything else elsewhere is left alone."""
    earlier = earlier_run(out_dir)
    listed = set((earlier.files or {}).values()) if earlier is not None else set()
    planned = output_names(sinks)
    writes = set(planned) | set(planned.values())
    remove: list[Path] = []  # regular files, then the folders they emptied (if nothing else is in them)
    emptied: list[Path] = []
    for name in sorted(ALL_NAMES):
        path = out_dir / name
        found = files.kind(path)
        if found is None:
            continue
        folder = name in FOLDER_NAMES
        if folder and found == "folder" and name in listed:
            frames, others = files.own_entries(path, FRAME_NAME)
            remove.extend(frames)
            if not others:
                emptied.append(path)
            elif name in writes:
                raise files.holds_others(path, others)
            continue
        if not folder and found == "file" and name in listed:
            remove.append(path)
            continue
        if name in writes:
            raise files.FileProblem(path, files.in_the_way(found, folder=folder))
    reserve = earlier.reserve if earlier is not None else None
    if reserve and reserve.startswith(f"{RESERVE}-"):
        remove.append(out_dir / reserve)
    for path in remove:
        files.remove_file(path)
    for path in emptied:
        with contextlib.suppress(OSError):  # not empty after all (someone wrote into it): left alone
            os.rmdir(path)
    return planned


def _simulate(
    run_spec: RunSpec,
    manifest: Manifest,
    out_dir: Path,
    seed: int,
    sinks: Sequence[str],
    extra_sinks: Sequence[Sink],
    progress: bool,
    threads: int,
    views: tuple[Live | None, FoxgloveServe | None],
    framer: Framer,
    guard: interrupts.Guard,
) -> tuple[Manifest, dict[str, str], dict]:
    """Open the sinks, step the scene and close the sinks: (the manifest with how the run went,
    the files written, statistics). A signal (``guard``) or an error at any moment, opening the
    sinks included, ends the run as "interrupted" or "failed" (a signal at the next check: after
    each phase and each step); the closing never checks, so the files are always closed, and
    they are renamed to their final names only if the run completed with no signal before.
    ``views``: the live Rerun view and the Foxglove server asked for (each None if not)."""
    spec = run_spec.scene
    status, error, steps_done, trace = "completed", None, 0, None
    stats_sink = StatsSink()
    opened: list[Sink] = []
    context, bar = None, None
    began = time.perf_counter()
    try:
        streams = sim.Streams.from_seed(seed)
        model, state = sim.build(spec, rng=streams)
        guard.check()  # a signal while the scene was built (its kernels compiled or loaded)
        metadata_strings = {
            key: str(getattr(manifest, key))
            for key in ("scene", "seed", "scene_sha256", "run_id", "recording_id", "steps", "dt")
        }
        metadata_strings["overrides"] = " ".join(run_spec.overrides)
        metadata_strings["falls"] = manifest.versions["falls"]
        live, foxglove = views
        context = RunContext(
            run_spec,
            model,
            seed,
            out_dir,
            manifest.run_id,
            manifest.recording_id,
            metadata_strings,
            live=live,
            foxglove=foxglove,
        )
        chosen: list[Sink] = [stats_sink, *(SINKS[name]() for name in SINKS if name in sinks), *extra_sinks]
        drawn = any(getattr(sink, "draws", True) for sink in chosen)
        for sink in chosen:
            sink.open(context)
            opened.append(sink)
            guard.check()
        bar = _progress(progress, spec.step_count, spec.name)
        seen: set[str] = set()
        simulation = sim.Simulation(model, state, streams, threads=threads)  # advances the state in place
        warmup.note_warm()  # every kernel loaded from the cache: the next runs need no warm-up
        for index in range(spec.step_count):
            guard.check()  # the handler only remembers a signal: the run stops here, between steps
            result = simulation.step()
            state = result.state
            steps_done = index + 1
            frame = StepFrame.of(index, result, framer.draw(index, state) if drawn else None, seen, model)
            for sink in opened:
                sink.write(frame)
            if (free := _free_bytes(out_dir)) < STOP_BYTES:  # a statvfs: microseconds a step
                raise DiskFilled(
                    f"the disk filled up ({free} bytes left) at step {steps_done} of {spec.step_count}: "
                    "the run stopped and its files are kept as *.partial"
                )
            if bar is not None:
                bar[0].advance(bar[1])
    except (KeyboardInterrupt, interrupts.Interrupted):
        status = "interrupted"
    except DiskFilled as exc:  # not a fault of falls: its one line, no traceback
        status, error = "failed", str(exc)
    except Exception as exc:  # recorded in the manifest; the caller reports it
        status, error = "failed", f"{type(exc).__name__}: {exc}"
        trace = traceback.format_exc()
    # From here on nothing checks for signals: one waits until the files are closed.
    if bar is not None:
        bar[0].stop()
    wall = time.perf_counter() - began
    rank = {name: k for k, name in enumerate(CLOSE_ORDER)}
    sound: Sound | None = None  # the finished sound, handed from its maker to the sinks that embed it
    for sink in sorted(opened, key=lambda s: rank.get(s.name, len(rank))):
        problems = []
        if sound is not None and embeds_audio(sink):
            try:
                sink.embed_audio(sound)
            except Exception as exc:  # the sink is closed all the same: its files never stay open
                problems.append(exc)
        try:
            sink.close(status)
            sound = getattr(sink, "sound", None) or sound
        except Exception as exc:
            problems.append(exc)
        if problems and status == "completed":
            status, error = "failed", f"closing {sink.name}: {type(problems[0]).__name__}: {problems[0]}"
    if status == "completed" and guard.signum is not None:  # it came before every file was written
        status = "interrupted"
    free = _free_bytes(out_dir)
    if status == "completed" and free < FULL_DISK_BYTES:
        status = "failed"
        error = f"the disk filled up ({free} bytes left): the files may be incomplete and are kept as *.partial"
    made = {name: path for name, path in (context.files if context is not None else {}).items() if files.kind(path)}
    if status == "completed":  # to their final names, if nothing took one meanwhile (else none is renamed)
        taken = [out_dir / name for name in made if files.kind(out_dir / name) is not None]
        if taken:
            status, error = "failed", f"{taken[0]}: appeared while the run wrote; the files are kept as *.partial"
    written = {}
    for name, path in made.items():
        if status == "completed":
            try:
                path = files.rename_new(path, out_dir / name)
            except (OSError, files.FileProblem) as exc:
                status, error = "failed", f"{out_dir / name}: cannot put the file in place: {exc}"
        written[name] = path.name
    summary = stats_sink.summary() if stats_sink in opened else {"totals": {}, "series": {}}
    series = summary.get("series", {})
    live_steps = sum(series.get("water_count", [])) + sum(series.get("mist_count", []))
    manifest = dataclasses.replace(
        manifest,
        status=RunStatus(status),
        traceback=trace,
        error=error,
        steps_done=steps_done,
        frames_done=int(np.count_nonzero(framer.water_frames[:steps_done])),
        simulated_time=steps_done * spec.dt,
        wall_time=wall,
        particle_steps_per_second=live_steps / wall if wall > 0 else 0.0,
        finished=datetime.now(UTC).isoformat(),
    )
    return manifest, written, summary
