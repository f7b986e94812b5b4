"""A scene's set-up, shown without simulating: ``falls preview SCENE``.

What a run of the scene starts from, as a Rerun recording (rerun-sdk 0.41), so that a scene
can be placed and aimed before any time is spent on it:

    world/solids/<name>        the solids, as a run records them (static); a moving solid's pose
                               as a Transform3D on the ``sim_time`` timeline, MOTION_FPS times a
                               second of the run (at most MOTION_SAMPLES times)
    world/bounds               the simulation bounds (infinite sides cut to the focus box)
    world/emitters/<k>_<kind>  sample launches of each emitter, drawn from its own
                               distributions: start points, launch velocities (arrows of
                               ARROW_TIME s of flight) and the drag-free paths of a few, as
                               they leave at time 0; an emitter whose place follows a curve
                               (a nozzle's position, an area's center, a lip's offset) is moved
                               with it by a Transform3D (translation = the curve's value less its
                               value at 0) on the motion's timeline
    world/winds                the air velocity of all winds (unshielded) on a grid over the
                               focus box, on the ``sim_time`` timeline every WIND_INTERVAL s
                               of the run (gusts and vortices change with time)
    scene                      a text summary: duration, steps, emission, capacities

The launches are samples, not a simulation: no drag, no collisions, no mist.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr

import sim
from pipeline import files
from pipeline.scenes import RunSpec
from pipeline.sinks.base import focus_box
from pipeline.sinks.rerun import log_solids, moving_solids
from sim import wind
from sim.curves import Track, integral_of, track
from sim.spec import AreaSpec, LipSpec, NozzleSpec

#: Sample launches drawn per emitter, and how many of them also show their drag-free path.
LAUNCHES = 400
PATHS = 24
#: Launch velocities are drawn as the flight of this many seconds (m/s -> m).
ARROW_TIME = 0.05
#: Drag-free paths are drawn for this long (s), and cut where they leave the bounds.
PATH_TIME = 1.5
#: Wind samples per axis of the focus box, and seconds between the wind's snapshots (at most
#: WIND_SNAPSHOTS of them over the run).
WIND_GRID = (7, 7, 5)
WIND_INTERVAL = 0.1
WIND_SNAPSHOTS = 100
#: Poses per second of the run of moving solids and moving emitters, and the most of them.
MOTION_FPS = 30.0
MOTION_SAMPLES = 1800
#: The field that places each kind of emitter (the one a moving emitter's drawing follows).
PLACE = {NozzleSpec: "position", AreaSpec: "center", LipSpec: "offset"}
EMITTER_COLORS = np.array([[90, 170, 255], [255, 170, 60], [120, 220, 120], [230, 110, 200]], dtype=np.uint8)
WIND_COLOR = np.array([170, 190, 210], dtype=np.uint8)
BOUNDS_COLOR = np.array([140, 140, 140], dtype=np.uint8)


def preview(run_spec: RunSpec, path: Path, *, seed: int | None = None) -> Path:
    """Write the preview of ``run_spec`` to ``path`` (.rrd), via a temporary of its own beside it
    renamed over it when complete (:mod:`pipeline.files`: a symlink, folder or FIFO at ``path``
    is a :class:`~pipeline.files.FileProblem`, before anything is written); the emitters'
    samples are drawn from ``seed`` (default: the scene's)."""
    spec = run_spec.scene
    files.refuse_unless_file(path)
    streams = sim.Streams.from_seed(spec.seed if seed is None else seed)
    model, _ = sim.build(spec, rng=streams)
    path.parent.mkdir(parents=True, exist_ok=True)
    stream, partial = files.unique(path.parent, f".{path.name}.", ".partial")
    stream.close()  # the Rerun SDK writes it by name
    rec = rr.RecordingStream("falls", recording_id=f"preview-{spec.name}")
    rec.set_log_time_enabled(False)
    try:
        rec.set_sinks(rr.FileSink(str(partial)))
        try:
            rec.send_recording_name(f"{spec.name} preview")
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            log_solids(rec, model)
            low, high = focus_box(model)
            log_bounds(rec, model, low, high)
            for k, (emitter, emitter_spec) in enumerate(zip(model.emitters, spec.emitters)):
                log_emitter(rec, f"world/emitters/{k}_{emitter_spec.kind}", model, emitter, k, streams.emission)
            log_motion(rec, model, spec)
            log_winds(rec, model, spec, low, high)
            rec.log("scene", rr.TextDocument(summary(spec), media_type=rr.MediaType.MARKDOWN), static=True)
        finally:
            rec.flush()
            rec.disconnect()
        files.refuse_unless_file(path)  # nothing took the name meanwhile
        os.replace(partial, path)
    except BaseException:
        files.remove_file(partial)
        raise
    return path


def log_bounds(rec: rr.RecordingStream, model: sim.Model, low: np.ndarray, high: np.ndarray) -> None:
    """The bounds as a wireframe box; an infinite side is drawn at the focus box."""
    lower = np.where(np.isfinite(model.bounds_min), model.bounds_min, low)
    upper = np.where(np.isfinite(model.bounds_max), model.bounds_max, high)
    rec.log(
        "world/bounds",
        rr.Boxes3D(centers=[0.5 * (lower + upper)], half_sizes=[0.5 * (upper - lower)], colors=[BOUNDS_COLOR]),
        static=True,
    )


def log_emitter(rec, entity: str, model: sim.Model, emitter, k: int, rng: np.random.Generator) -> None:
    """Sample launches of ``emitter``: points, launch-velocity arrows, a few drag-free paths."""
    position, velocity = emitter.sample(LAUNCHES, rng=rng)
    color = EMITTER_COLORS[k % len(EMITTER_COLORS)]
    rec.log(f"{entity}/starts", rr.Points3D(position, colors=color, radii=-1.5), static=True)
    rec.log(f"{entity}/launch", rr.Arrows3D(origins=position, vectors=ARROW_TIME * velocity, colors=color), static=True)
    t = np.linspace(0.0, PATH_TIME, 61)[None, :, None]
    paths = position[:PATHS, None, :] + velocity[:PATHS, None, :] * t + 0.5 * model.gravity * t**2
    inside = np.all((paths >= model.bounds_min) & (paths <= model.bounds_max), axis=2)
    strips = [
        path[: max(int(np.argmin(keep)) if not keep.all() else len(keep), 2)] for path, keep in zip(paths, inside)
    ]
    rec.log(f"{entity}/paths", rr.LineStrips3D(strips, colors=color), static=True)


def motion_times(duration: float) -> np.ndarray:
    """The times (s) the preview poses moving things at: MOTION_FPS a second from 0 to the run's
    end, both included, at most MOTION_SAMPLES of them (evenly spread)."""
    count = min(MOTION_SAMPLES, int(np.floor(duration * MOTION_FPS + 1e-9)) + 1)
    return np.linspace(0.0, duration, max(count, 2))


def log_motion(rec: rr.RecordingStream, model: sim.Model, spec: sim.SceneSpec) -> None:
    """The moving solids' poses and the moving emitters' shifts over the run (see the module
    docstring), as Transform3D columns on ``sim_time``; nothing for a scene where nothing moves."""
    times = motion_times(spec.duration)
    index = [rr.TimeColumn("sim_time", duration=times)]
    for solid, path in moving_solids(model):
        poses = [model.solids.pose(solid, float(t)) for t in times]
        rotations, offsets = np.array([p[0] for p in poses]), np.array([p[1] for p in poses])
        rec.send_columns(path, indexes=index, columns=rr.Transform3D.columns(translation=offsets, mat3x3=rotations))
    for k, emitter_spec in enumerate(spec.emitters):
        place = track(getattr(emitter_spec, PLACE[type(emitter_spec)]))
        if isinstance(place, Track):
            shift = place.values(times) - place.values(np.zeros(1))
            rec.send_columns(
                f"world/emitters/{k}_{emitter_spec.kind}",
                indexes=index,
                columns=rr.Transform3D.columns(translation=shift),
            )


def log_winds(rec: rr.RecordingStream, model: sim.Model, spec: sim.SceneSpec, low, high) -> None:
    """The unshielded air velocity on a grid over the focus box, at snapshots through the run;
    arrows scaled so the fastest air reaches one grid cell."""
    if not model.winds:
        return
    axes = [np.linspace(a, b, n) for a, b, n in zip(low, high, WIND_GRID)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    cell = float(np.min((high - low) / (np.array(WIND_GRID) - 1)))
    count = min(WIND_SNAPSHOTS, int(spec.duration / WIND_INTERVAL) + 1)
    times = np.linspace(0.0, spec.duration, count) if count > 1 else np.zeros(1)
    velocity = [wind.air_velocity(model.winds, grid, float(time), shielded=False) for time in times]
    fastest = max(float(np.max(np.linalg.norm(v, axis=1))) for v in velocity)
    scale = cell / fastest if fastest > 0 else 0.0
    for time, air in zip(times, velocity):
        rec.set_time("sim_time", duration=float(time))
        rec.log("world/winds", rr.Arrows3D(origins=grid, vectors=scale * air, colors=WIND_COLOR))


def summary(spec: sim.SceneSpec) -> str:
    """What the scene asks for, in a few lines of Markdown."""
    emitted = sum(integral_of(e.rate, e.start, min(e.stop, spec.duration)) for e in spec.emitters)
    lines = [
        f"# {spec.name}",
        spec.description or "",
        "",
        f"- {spec.duration:g} s at dt {spec.dt:g} s: {spec.step_count} steps",
        f"- {len(spec.emitters)} emitters launching about {emitted:,.0f} drops "
        f"(capacity {spec.max_particles:,} water, {spec.mist_capacity:,} mist)",
        f"- {len(spec.solids)} solids, {len(spec.winds)} winds",
        "",
        "Launches are samples from each emitter (no drag, no collisions); winds are unshielded.",
    ]
    return "\n".join(lines)
