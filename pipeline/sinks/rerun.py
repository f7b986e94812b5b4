"""Rerun sink: the run as a ``recording.rrd`` (rerun-sdk 0.41).

Entities:
    world                      Z-up view coordinates (static)
    world/solids/<name>        meshes, ellipsoids, plane patches (static); a pool only as the
                               outline of its region at its level (LineStrips3D), so that its
                               still polygon does not hide the moving surface. A moving solid's
                               geometry is static where the scene places it, and its pose a
                               Transform3D (translation = offset, mat3x3 = R of
                               ``model.solids.pose``) on the same entity at every water frame
    world/water                Arrows3D per recorded frame (see pipeline.frames): vector = the
                               step's displacement (or the path since the previous frame), ending
                               at the drop's position; colour by particle state
    world/mist                 flat-shaded Points3D per recorded frame, sized by the puffs' swelling
    world/pools/<name>/surface Mesh3D of a pool's surface per water frame: vertices at the
                               inside cells' centres at z = level + wave height, coloured from
                               water blue to white by the foam per cell (triangles static)
    world/foam, world/bubbles  Points3D per water frame (scenes with pools)
    world/events/{impacts,splits,coalescences}   Points3D of the event sites, a row every step
                               (sent as columns with each water frame)
    metrics/<group>/<stat>     scalar series (send_columns) of every declared statistic, by its
                               group (particles, events, mist, removed, overflow, mass, energy, ...)
    plots/curves/<path>        every curve of the scene (its dotted scene path, such as
                               ``emitters.0.rate``; :func:`sim.curves.scene_curves`) as a scalar
                               series (send_columns) of its value at each step's end: one value a
                               row, or the three components of a vector curve; a tab each in the
                               blueprint (scenes without curves have neither)
    events                     TextLog of notable events
    audio/impacts              the run's sound as a WAV (AssetAudio), handed over by the
                               runner when the audio sink made it (see embed_audio)
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

import sim
import sim.events
from pipeline import frames
from pipeline.sinks.base import (
    POOL_COLOR,
    SOLID_COLOR,
    STATE_COLORS,
    RunContext,
    Sound,
    StepFrame,
    focus_box,
    pool_outlines,
    solid_drawables,
    surface_colors,
    time_ns,
)
from sim.curves import Track, compile_track, scene_curves

if TYPE_CHECKING:
    from pipeline.viewer import LiveStream

#: Titles of the plots of the statistics' groups (a group declared later is plotted too,
#: under its own name).
TITLES = {
    "particles": "Particles",
    "events": "Events per step",
    "mist": "Mist shed per step, by cause",
    "removed": "Removed per step, by cause",
    "overflow": "Refused at capacity per step",
    "mass": "Mass (kg)",
    "energy": "Kinetic and wave energy (J)",
    "splashdown": "Splashdown per step",
}


def series() -> dict[str, tuple[str, ...]]:
    """The scalar series of every declared statistic (:mod:`sim.events`), by group: each group
    is one plot, the particles' first."""
    groups = sorted(sim.events.groups(), key=lambda group: group != "particles")
    return {group: sim.events.names(group=group) for group in groups}


#: Distinct line colours within a panel (matplotlib's tab10).
SERIES_COLORS = np.array(
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75], [227, 119, 194],
     [127, 127, 127], [188, 189, 34], [23, 190, 207]],
    dtype=np.uint8,
)  # fmt: skip
EVENT_COLORS = {"impacts": [255, 210, 60, 255], "splits": [255, 60, 60, 255], "coalescences": [60, 255, 140, 255]}
#: Mist is drawn opaque and flat: the viewer does not blend translucent points.
MIST_COLOR = np.array([205, 222, 238], dtype=np.uint8)
#: Foam and bubbles are drawn at least this big (m): their physical radii are a few mm or less.
FOAM_MIN_RADIUS = 0.004
BUBBLE_MIN_RADIUS = 0.003
#: Width (m) of a pool's outline.
OUTLINE_RADIUS = 0.004
#: Event markers, in UI points (negative radii are screen-space in Rerun).
MARKER_RADIUS = -3.0
#: Seconds the sink waits for the SDK to write out the recording when it closes.
CLOSE_TIMEOUT = 120.0
#: Scalar and text columns are sent in batches of this many steps (keeps partial files useful).
COLUMN_BATCH = 200


def recording_name(context: RunContext) -> str:
    """``scene seed N [overrides]``: what the viewer's recording list shows for a run."""
    overrides = " ".join(context.run.overrides)
    return f"{context.run.scene.name} seed {context.seed}" + (f" {overrides}" if overrides else "")


def surface_path(name: str) -> str:
    """The entity of the pool ``name``'s moving surface."""
    return f"world/pools/{name}/surface"


def event_path(name: str) -> str:
    """The entity of the sites of the events ``name`` (impacts, splits, coalescences)."""
    return f"world/events/{name}"


def solid_path(name: str) -> str:
    """The entity of the solid ``name`` (a moving solid's pose is a Transform3D on it)."""
    return f"world/solids/{name}"


def moving_solids(model: sim.Model) -> list[tuple[int, str]]:
    """(solid index, entity) of each moving solid, in the scene's order."""
    return [(index, solid_path(item["name"])) for index, item in enumerate(solid_drawables(model)) if item["moves"]]


def transform(pose: tuple[np.ndarray, np.ndarray]) -> rr.Transform3D:
    """The Transform3D of a solid's pose (R, offset): a point the scene places at x is drawn at
    R x + offset (Rerun applies mat3x3 and then the translation, from the entity to its parent)."""
    rotation, offset = pose
    return rr.Transform3D(translation=offset, mat3x3=rotation)


def curve_path(path: str) -> str:
    """The entity of the scene's curve at the dotted scene path ``path``."""
    return f"plots/curves/{rr.escape_entity_path_part(path)}"


def curve_tracks(spec: sim.SceneSpec) -> list[tuple[str, Track]]:
    """(dotted scene path, compiled track) of every curve of the scene."""
    return [(path, compile_track(curve)) for path, curve in scene_curves(spec)]


def curve_style(path: str, track: Track) -> rr.SeriesLines:
    """The lines of a curve's plot: one named by its path, or its x, y and z."""
    if track.scalar:
        return rr.SeriesLines(names=path, colors=SERIES_COLORS[0])
    count = len(track.start_value)
    names = ["x", "y", "z"][:count] if count <= 3 else [str(k) for k in range(count)]
    return rr.SeriesLines(names=names, colors=SERIES_COLORS[np.arange(count) % len(SERIES_COLORS)])


def log_solids(rec: rr.RecordingStream, model: sim.Model) -> None:
    """The solids as static entities ``world/solids/<name>``: spheres as ellipsoids, the rest
    (planes as patches, polygons, meshes) as triangle meshes, absorbing solids in the pool
    colour; a pool as its outline (its surface moves: see :meth:`RerunSink._log_surfaces`)."""
    outlines = pool_outlines(model)
    for index, item in enumerate(solid_drawables(model)):
        path = solid_path(item["name"])
        color = POOL_COLOR if item["absorb"] else SOLID_COLOR
        if index in outlines:
            rec.log(
                path,
                rr.LineStrips3D([outlines[index].astype(np.float32)], radii=OUTLINE_RADIUS, colors=[POOL_COLOR]),
                static=True,
            )
        elif "radius" in item:
            rec.log(
                path,
                rr.Ellipsoids3D(
                    centers=[item["center"]],
                    half_sizes=[[item["radius"]] * 3],
                    colors=[color],
                    fill_mode=rr.components.FillMode.Solid,
                ),
                static=True,
            )
        else:
            rec.log(
                path,
                rr.Mesh3D(
                    vertex_positions=np.asarray(item["vertices"], dtype=np.float32),
                    triangle_indices=np.asarray(item["triangles"], dtype=np.uint32),
                    albedo_factor=color,
                ),
                static=True,
            )


class RerunSink:
    name = "rerun"
    draws = True
    embeds_audio = True
    file_name = "recording.rrd"

    def open(self, context: RunContext) -> None:
        self.context = context
        self.embedded: Sound | None = None
        self.live: LiveStream | None = None
        try:
            self._open(context)
        except BaseException:
            self._stop_live()
            raise

    def _open(self, context: RunContext) -> None:
        spec = context.run.recording
        self.arrow_radius = spec.arrow_radius
        self.mist_radius = spec.mist_display_radius
        self.mist_base = context.model.mist.radius
        self.moving = moving_solids(context.model)
        self.curves = curve_tracks(context.run.scene)
        self.rec = rr.RecordingStream("falls", recording_id=context.recording_id)
        self.rec.set_log_time_enabled(False)  # only simulation timelines: reproducible files
        sinks: list[rr.FileSink | rr.GrpcSink | rr.GrpcServerSink] = [
            rr.FileSink(str(context.partial_path(self.file_name)))
        ]
        if context.live is not None:  # a pipeline.viewer.Live
            self.live = context.live.start()
            sinks.append(self.live.sink)
        self.rec.set_sinks(*sinks, default_blueprint=self._blueprint())
        # The viewer's recording list tells runs apart by name; the properties say what ran.
        self.rec.send_recording_name(recording_name(context))
        self.rec.send_property("falls", rr.AnyValues(drop_untyped_nones=True, **context.metadata))
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log_solids(self.rec, context.model)
        for basin in context.model.solids.pools:  # the surfaces' triangles never change
            _, triangles = frames.surface_triangles(np.asarray(basin.inside, dtype=bool))
            self.rec.log(surface_path(basin.name), rr.Mesh3D.from_fields(triangle_indices=triangles), static=True)
        plotted = series()
        self.group = {name: group for group, names in plotted.items() for name in names}
        for group, names in plotted.items():
            for k, name in enumerate(names):
                style = rr.SeriesLines(names=name, colors=SERIES_COLORS[k % len(SERIES_COLORS)])
                self.rec.log(f"metrics/{group}/{name}", style, static=True)
        for path, track in self.curves:
            self.rec.log(curve_path(path), curve_style(path, track), static=True)
        self.sites: dict[str, list[np.ndarray]] = {name: [] for name in EVENT_COLORS}
        self.site_steps: list[int] = []
        self.site_times: list[float] = []
        self.series: dict[str, list[float]] = {name: [] for name in self.group}
        self.series_steps: list[int] = []
        self.series_times: list[float] = []
        self.log_lines: list[tuple[int, float, str, str]] = []

    def _blueprint(self) -> rrb.Blueprint:
        low, high = focus_box(self.context.model)
        center = 0.5 * (low + high)
        size = float(np.linalg.norm(high - low))
        eye = center + np.array([0.55, -0.75, 0.35]) * size
        view = rrb.Spatial3DView(
            origin="world",
            name="Water",
            eye_controls=rrb.EyeControls3D(
                kind=rrb.Eye3DKind.Orbital, position=eye, look_target=center, eye_up=(0, 0, 1)
            ),
        )
        plots = [
            rrb.TimeSeriesView(origin=f"metrics/{group}", name=TITLES.get(group, group.replace("_", " ").capitalize()))
            for group in series()
        ]
        rows: list[rrb.Container | rrb.View] = [
            plots[0],
            *(rrb.Horizontal(*plots[k : k + 2]) for k in range(1, len(plots), 2)),
        ]
        if self.curves:  # a tab per curve: each on its own scale (a rate in the thousands, a shift in m)
            rows.append(rrb.Tabs(*(rrb.TimeSeriesView(origin=curve_path(path), name=path) for path, _ in self.curves)))
        side = rrb.Vertical(
            *rows,
            rrb.TextLogView(origin="events", name="Event log"),
            rrb.AudioView(origin="audio", name="Impact sound"),
            row_shares=[2, *(2 for _ in rows[1:]), 2, 1],
        )
        # Audio plays only on a duration timeline: make simulated time the active one.
        return rrb.Blueprint(
            rrb.Horizontal(view, side, column_shares=[3, 2]), rrb.TimePanel(timeline="sim_time"), collapse_panels=True
        )

    def write(self, frame: StepFrame) -> None:
        self.series_steps.append(frame.index)
        self.series_times.append(frame.time)
        for name in self.series:
            self.series[name].append(float(frame.stats[name]))
        for level, text in frame.notes:
            self.log_lines.append((frame.index, frame.time, level, text))
        self._keep_sites(frame)
        if frame.drawing is not None:
            self._log_particles(frame)
            self._send_sites()  # a live view shows the markers with the water they came from
        if len(self.series_steps) >= COLUMN_BATCH:
            self._send_columns()

    def _log_particles(self, frame: StepFrame) -> None:
        rec, drawing = self.rec, frame.drawing
        assert drawing is not None  # write() logs only the frames drawn
        rec.set_time("step", sequence=frame.index)
        rec.set_time("sim_time", duration=np.timedelta64(time_ns(frame.time), "ns"))
        water, mist = drawing.water, drawing.mist  # row-major float32: rerun wraps it as it is
        if water is not None:
            rec.log(
                "world/water",
                rr.Arrows3D(
                    vectors=water.arrow,
                    origins=water.position - water.arrow,
                    colors=STATE_COLORS[water.state],
                    radii=self.arrow_radius,
                ),
            )
        if mist is not None:
            rec.log(
                "world/mist",
                rr.Points3D(
                    mist.position,
                    radii=mist.radius * np.float32(self.mist_radius / self.mist_base),
                    colors=MIST_COLOR,
                    point_shading="flat",
                ),
            )
        for path, drawn, color, least in (
            ("world/foam", drawing.foam, STATE_COLORS[sim.ParticleState.FOAM], FOAM_MIN_RADIUS),
            ("world/bubbles", drawing.bubbles, STATE_COLORS[sim.ParticleState.BUBBLE], BUBBLE_MIN_RADIUS),
        ):
            if drawn is not None:
                rec.log(path, rr.Points3D(drawn.position, radii=np.maximum(drawn.radius, least), colors=color))
        for grid in drawing.surfaces(self.context.model.solids.pools):
            rec.log(
                surface_path(grid.name),
                rr.Mesh3D.from_fields(vertex_positions=grid.vertices, vertex_colors=surface_colors(grid)),
            )
        if water is not None:  # logged with the frame, so a live view moves the solids with the water
            for index, path in self.moving:
                rec.log(path, transform(self.context.model.solids.pose(index, frame.time)))

    def _keep_sites(self, frame: StepFrame) -> None:
        """Keep the step's event sites (impacts, splits, coalescences) for :meth:`_send_sites`."""
        events = frame.events
        coalesced = events.pairs.outcome == sim.PairOutcome.COALESCE
        self.site_steps.append(frame.index)
        self.site_times.append(frame.time)
        for name, positions in (
            ("impacts", events.impacts.position),
            ("splits", events.splits.position),
            ("coalescences", events.pairs.position[coalesced]),
        ):
            self.sites[name].append(positions.astype(np.float32, order="C"))

    def _send_sites(self) -> None:
        """The kept steps' event sites as columns, a row per step (an empty row clears the
        last step's markers) with its marker radius and colour, which apply to all its points:
        one call per kind for the steps since the last frame, where a Points3D logged each
        step cost a tenth of a millisecond per kind."""
        if not self.site_steps:
            return
        rows = len(self.site_steps)
        steps = np.asarray(self.site_steps, dtype=np.int64)
        times = time_ns(np.asarray(self.site_times)).astype("timedelta64[ns]")
        indexes = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=times)]
        radii = np.full(rows, MARKER_RADIUS, dtype=np.float32)
        for name, kept in self.sites.items():
            sites = rr.Points3D.columns(positions=np.concatenate(kept).reshape(-1, 3))
            looks = rr.Points3D.columns(radii=radii, colors=np.tile(EVENT_COLORS[name], (rows, 1)).astype(np.uint8))
            self.rec.send_columns(
                event_path(name), indexes=indexes, columns=[*sites.partition([len(k) for k in kept]), *looks]
            )
            kept.clear()
        self.site_steps.clear()
        self.site_times.clear()

    def _send_columns(self) -> None:
        self._send_sites()
        if not self.series_steps:
            return
        steps = np.asarray(self.series_steps, dtype=np.int64)
        times = time_ns(np.asarray(self.series_times)).astype("timedelta64[ns]")
        indexes = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=times)]
        for name, values in self.series.items():
            self.rec.send_columns(
                f"metrics/{self.group[name]}/{name}",
                indexes=indexes,
                columns=rr.Scalars.columns(scalars=np.asarray(values)),
            )
            values.clear()
        for path, track in self.curves:
            curve = track.values(np.asarray(self.series_times))
            self.rec.send_columns(
                curve_path(path),
                indexes=indexes,
                columns=rr.Scalars.columns(scalars=curve[:, 0] if track.scalar else curve),
            )
        self.series_steps.clear()
        self.series_times.clear()
        if self.log_lines:
            log_steps = np.array([line[0] for line in self.log_lines], dtype=np.int64)
            log_times = time_ns(np.array([line[1] for line in self.log_lines])).astype("timedelta64[ns]")
            self.rec.send_columns(
                "events",
                indexes=[rr.TimeColumn("step", sequence=log_steps), rr.TimeColumn("sim_time", duration=log_times)],
                columns=rr.TextLog.columns(
                    text=[line[3] for line in self.log_lines], level=[line[2] for line in self.log_lines]
                ),
            )
            self.log_lines.clear()

    def embed_audio(self, sound: Sound) -> None:
        """Keep the run's finished ``sound`` (from the runner, before :meth:`close`) to log it
        at the start of the timeline as the recording closes."""
        self.embedded = sound

    def close(self, status: str) -> None:
        try:
            self._send_columns()
            if self.embedded is not None:
                self.rec.set_time("step", sequence=0)
                self.rec.set_time("sim_time", duration=np.timedelta64(0, "ns"))
                self.rec.log("audio/impacts", rr.AssetAudio(contents=self.embedded.wav(), media_type="audio/wav"))
            if status != "completed":
                self.rec.log("events", rr.TextLog(f"run {status}", level=rr.TextLogLevel.WARN))
        finally:
            try:
                # A file writer that died (a full disk) makes flush wait forever: bounded here.
                self.rec.flush(timeout_sec=CLOSE_TIMEOUT)
                closing = threading.Thread(target=self.rec.disconnect, name="rerun-close", daemon=True)
                closing.start()  # disconnect writes the footer (and shuts a served gRPC server down)
                closing.join(CLOSE_TIMEOUT)
                if closing.is_alive():
                    raise RuntimeError(f"the .rrd writer did not finish within {CLOSE_TIMEOUT:g} s")
            finally:
                self._stop_live()

    def _stop_live(self) -> None:
        """End what the live view started for this run (the web viewer's page)."""
        if self.live is not None:
            self.live.stop()
            self.live = None
