"""The one time loop: build the scene, step it, fan each step out to the sinks.

A run writes one folder::

    recording.rrd  recording.mcap  impacts.wav  stats.json  manifest.json

Files are written as ``<name>.partial`` and renamed only when the run completes; an
interrupted or failed run keeps the ``.partial`` names (closed properly where possible, so they
stay readable) and its manifest says ``"status": "interrupted"`` or ``"failed"``. While a run
is going the manifest says ``"running"``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import os
import platform
import shutil
import sys
import time
import traceback
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

import numpy as np

import sim
from pipeline import interrupts, scenes
from pipeline.defaults import DEFAULT_SINKS
from pipeline.frames import Framer, largest_recording
from pipeline.manifest import Manifest
from pipeline.memory import retain_freed_memory
from pipeline.scenes import RunSpec
from pipeline.sinks.audio import AudioSink
from pipeline.sinks.base import PARTIAL, RunContext, Sink, Sound, StepFrame
from pipeline.sinks.mcap import McapSink
from pipeline.sinks.rerun import RerunSink
from pipeline.sinks.stats import StatsSink
from pipeline.sinks.usd import PlySink, UsdSink

#: Selectable recorders, by name (:class:`pipeline.defaults.SinkName`; the default ones are
#: :data:`DEFAULT_SINKS`); stats.json and manifest.json are always written.
SINKS = {"rerun": RerunSink, "mcap": McapSink, "audio": AudioSink, "usd": UsdSink, "ply": PlySink}
#: Sinks close in this order: the sound's maker before the sinks that embed it.
CLOSE_ORDER = ("stats", "audio", "mcap", "rerun")
OUTPUT_FILES = ("recording.rrd", "recording.mcap", "impacts.wav", "stats.json", "recording.usdc", "ply")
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


#: Space kept aside in a run folder (``.reserve``) while a run writes, freed just before the
#: final manifest is written, so that a disk that fills up still gets a manifest saying so.
RESERVE = ".reserve"
RESERVE_BYTES = 256 * 1024
#: A run that leaves less free space than this on its file system is taken to have filled it:
#: its writers may have lost data (the Rerun SDK only logs write errors), so it is failed.
FULL_DISK_BYTES = 1 << 20


def _free_bytes(folder: Path) -> int:
    try:
        info = os.statvfs(folder)
    except OSError:
        return 1 << 62
    return info.f_bavail * info.f_frsize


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
    live=None,
    limits: scenes.Limits | None = None,
    hold_signals: bool = False,
    run_id: str | None = None,
    foxglove=None,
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
    scenes.check_work(run_spec, limits or scenes.Limits())
    retain_freed_memory()
    spec = run_spec.scene
    seed = spec.seed if seed is None else int(seed)
    unknown = sorted(set(sinks) - set(SINKS))
    if unknown:
        raise ValueError(f"unknown sink {unknown[0]!r}; choose from {', '.join(SINKS)}")
    out_dir = Path(out_dir)
    with interrupts.Guard(keep=hold_signals) as guard, _locked(out_dir):
        manifest: Manifest | None = None
        try:
            for name in OUTPUT_FILES:  # an earlier run's outputs must not pass for this run's
                for stale in (out_dir / name, out_dir / f"{name}{PARTIAL}", out_dir / f"recording{PARTIAL}.usdc"):
                    if stale.is_dir() and not stale.is_symlink():
                        shutil.rmtree(stale)
                    else:
                        stale.unlink(missing_ok=True)
            started = datetime.now(UTC)
            rid = recording_id(run_spec, seed)
            framer = Framer(run_spec.recording, spec.step_count, spec.dt)
            manifest = Manifest(
                status="running",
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
                sinks=[name for name in SINKS if name in sinks],
                recording_fps=run_spec.recording.fps,
                recording_mist_fps=run_spec.recording.mist_fps,
                frames=int(np.count_nonzero(framer.water_frames)),
                mist_frames=int(np.count_nonzero(framer.mist_frames)),
                recording_bytes_at_most=largest_recording(run_spec.recording, spec, tuple(sinks)),
                threads=threads,
                versions=package_versions(),
                command=sys.argv,
                started=started.isoformat(),
            )
            manifest.write(out_dir / "manifest.json")
            try:
                (out_dir / RESERVE).write_bytes(b"\0" * RESERVE_BYTES)
            except OSError:  # no room even to begin: leave nothing that says "running"
                (out_dir / RESERVE).unlink(missing_ok=True)
                (out_dir / "manifest.json").unlink(missing_ok=True)
                raise
            guard.check()  # a signal while the folder was readied: stop before the scene is built
        except interrupts.Interrupted:  # before the run began: say so if it had said "running"
            if (out_dir / "manifest.json").exists() and manifest is not None:
                (out_dir / RESERVE).unlink(missing_ok=True)
                manifest = dataclasses.replace(manifest, status="interrupted", signal=guard.signal_name, steps_done=0)
                manifest.write(out_dir / "manifest.json")
            raise
        manifest, files, summary = _simulate(
            run_spec, manifest, out_dir, seed, sinks, extra_sinks, progress, threads, (live, foxglove), framer, guard
        )
        manifest = dataclasses.replace(
            manifest, signal=guard.signal_name, files=files, totals=summary.get("totals", {})
        )
        (out_dir / RESERVE).unlink(missing_ok=True)
        manifest.write(out_dir / "manifest.json")
    return RunResult(out_dir, manifest.status, manifest, summary, manifest.error)


class FolderBusy(RuntimeError):
    """Another run is writing into the same run folder."""


@contextlib.contextmanager
def _locked(out_dir: Path):
    """Hold an exclusive lock on the run folder ``out_dir`` (made if missing) while a run
    writes into it: a second writer is refused (:class:`FolderBusy`) instead of interleaving
    its files with the first's. The lock (``flock`` on the folder itself, so no lock file is
    left behind) ends with the process, however it ends."""
    out_dir.mkdir(parents=True, exist_ok=True)
    handle = os.open(out_dir, os.O_RDONLY)
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderBusy(f"{out_dir}: another run is writing into this folder") from None
        yield
    finally:
        os.close(handle)


def _simulate(run_spec, manifest, out_dir, seed, sinks, extra_sinks, progress, threads, views, framer, guard):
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
        for index in range(spec.step_count):
            guard.check()  # the handler only remembers a signal: the run stops here, between steps
            result = simulation.step()
            state = result.state
            steps_done = index + 1
            frame = StepFrame.of(index, result, framer.draw(index, state) if drawn else None, seen, model)
            for sink in opened:
                sink.write(frame)
            if bar is not None:
                bar[0].advance(bar[1])
    except (KeyboardInterrupt, interrupts.Interrupted):
        status = "interrupted"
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
        try:
            if sound is not None and getattr(sink, "embeds_audio", False):
                sink.embed_audio(sound)
            sink.close(status)
            sound = getattr(sink, "sound", None) or sound
        except Exception as exc:
            if status == "completed":
                status, error = "failed", f"closing {sink.name}: {type(exc).__name__}: {exc}"
    if status == "completed" and guard.signum is not None:  # it came before every file was written
        status = "interrupted"
    free = _free_bytes(out_dir)
    if status == "completed" and free < FULL_DISK_BYTES:
        status = "failed"
        error = f"the disk filled up ({free} bytes left): the files may be incomplete and are kept as *.partial"
    files = {}
    for name, path in (context.files if context is not None else {}).items():
        if not path.exists():
            continue
        if status == "completed":
            final = path.with_name(name)
            os.replace(path, final)
            path = final
        files[name] = path.name
    summary = stats_sink.summary() if stats_sink in opened else {"totals": {}, "series": {}}
    series = summary.get("series", {})
    live_steps = sum(series.get("water_count", [])) + sum(series.get("mist_count", []))
    manifest = dataclasses.replace(
        manifest,
        status=status,
        traceback=trace,
        error=error,
        steps_done=steps_done,
        frames_done=int(np.count_nonzero(framer.water_frames[:steps_done])),
        simulated_time=steps_done * spec.dt,
        wall_time=wall,
        particle_steps_per_second=live_steps / wall if wall > 0 else 0.0,
        finished=datetime.now(UTC).isoformat(),
    )
    return manifest, files, summary
