"""The sink protocol: what every recorder gets from the runner, and shared drawing helpers."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, Protocol, TypeGuard, overload

import numpy as np

import sim
import sim.events
from pipeline import files as safe
from pipeline.frames import Drawing, PoolGrid
from pipeline.scenes import RunSpec

if TYPE_CHECKING:
    from pipeline.sinks.mcap import FoxgloveServe
    from pipeline.viewer import Live

#: Suffix of a file that is still being written (or was left by an interrupted run).
PARTIAL = ".partial"


def partial_name(name: str) -> str:
    """The name of the file (or folder) ``name`` while a run writes it: ``stats.json.partial``;
    a USD stage keeps its extension last (``recording.partial.usdc``: USD picks the format by it)."""
    if name.endswith(".usdc"):
        return f"{name.removesuffix('.usdc')}{PARTIAL}.usdc"
    return f"{name}{PARTIAL}"


#: RGBA (uint8) drawing colour of each :class:`sim.ParticleState`: fresh water blue, then a
#: distinct colour once struck, split-born or coalesced; mist a pale translucent grey.
STATE_COLORS = np.array(
    [
        [40, 110, 255, 255],  # FRESH: blue
        [255, 140, 30, 255],  # STRUCK: orange
        [230, 40, 60, 255],  # SPLIT: red
        [40, 200, 120, 255],  # COALESCED: green
        [225, 235, 245, 90],  # MIST
        [170, 220, 255, 200],  # BUBBLE: pale cyan
        [250, 252, 255, 255],  # FOAM: white
    ],
    dtype=np.uint8,
)
SOLID_COLOR = np.array([150, 140, 125, 255], dtype=np.uint8)
POOL_COLOR = np.array([60, 120, 190, 150], dtype=np.uint8)
#: RGBA of a pool's moving surface where it has no foam, and where its foam is thickest.
SURFACE_COLOR = np.array([30, 90, 200, 255], dtype=np.uint8)
SURFACE_FOAM_COLOR = np.array([250, 252, 255, 255], dtype=np.uint8)
#: Foam patches per cell at which a surface vertex is drawn all white (the foam density is
#: normalised by it, a fixed scale, so a frame's colours do not depend on its busiest cell).
FOAM_FULL = 4.0


def surface_colors(grid: PoolGrid) -> np.ndarray:
    """(n, 4) uint8 colour of each vertex of a pool's surface: from :data:`SURFACE_COLOR` to
    :data:`SURFACE_FOAM_COLOR` with the foam per cell, normalised by :data:`FOAM_FULL`."""
    t = np.clip(grid.vertex_foam / FOAM_FULL, 0.0, 1.0)[:, None]
    mixed = (1.0 - t) * SURFACE_COLOR.astype(np.float32) + t * SURFACE_FOAM_COLOR.astype(np.float32)
    return np.rint(mixed).astype(np.uint8)


def pool_outlines(model: sim.Model) -> dict[int, np.ndarray]:
    """{solid index: (V + 1, 3) closed outline of the pool's region at its level} of every
    pool: what the sinks draw of a pool statically, so that its still polygon does not hide the
    moving surface (:class:`pipeline.frames.PoolGrid`)."""
    outlines = {}
    for basin in model.solids.pools:
        polygon = np.asarray(basin.polygon, dtype=np.float64)
        ring = np.vstack([polygon, polygon[:1]])
        outlines[int(basin.solid)] = np.column_stack([ring, np.full(len(ring), float(basin.level))])
    return outlines


@dataclass
class RunContext:
    """What a sink needs to open: the run, the compiled model and where to write.

    ``files`` maps a file's final name to its path; sinks add what they write so that the
    runner moves the completed files into place (a sink never reads another's file: what one
    sink makes for others, such as the sound, the runner hands over; see :class:`Sink`). A
    sink gets its file (or folder) from :meth:`partial_path`, :meth:`partial_file` or
    :meth:`partial_folder`, which create it on the spot (:mod:`pipeline.files`): what someone
    else put at that name is refused, never written through or replaced.
    """

    run: RunSpec
    model: sim.Model
    seed: int
    out_dir: Path
    run_id: str
    recording_id: str
    metadata: dict[str, str]
    files: dict[str, Path] = field(default_factory=dict)
    #: Stream the Rerun recording to a viewer too (see :class:`pipeline.viewer.Live`).
    live: Live | None = None
    #: Serve the MCAP's channels to Foxglove too (see :class:`pipeline.sinks.mcap.FoxgloveServe`).
    foxglove: FoxgloveServe | None = None

    def partial_path(self, name: str) -> Path:
        """Where a sink writes ``name`` until the run completes (:func:`partial_name`): a new
        empty file, made now, for a library that opens files by name."""
        path = self.out_dir / partial_name(name)
        safe.claim(path)
        self.files[name] = path
        return path

    def partial_file(self, name: str) -> BinaryIO:
        """The file of :meth:`partial_path`, open for writing (the sink closes it)."""
        path = self.out_dir / partial_name(name)
        stream = safe.create_new(path)
        self.files[name] = path
        return stream

    def partial_folder(self, name: str) -> Path:
        """A new folder for ``name`` (:func:`partial_name`), made now."""
        path = self.out_dir / partial_name(name)
        try:
            path.mkdir()
        except FileExistsError:
            raise safe.FileProblem(path, safe.in_the_way(safe.kind(path) or "file", folder=True)) from None
        self.files[name] = path
        return path

    @property
    def step_count(self) -> int:
        return self.run.scene.step_count

    @property
    def duration(self) -> float:
        """s simulated: step_count * dt."""
        return self.step_count * self.run.scene.dt


@dataclass(frozen=True)
class StepFrame:
    """One step as the sinks see it: ``index`` (0-based), ``time`` s at the step's end, the new
    ``state``, its ``events``, ``stats`` (:func:`sim.step_statistics`), ``notes`` worth a log
    line (see :func:`notable_events`) and, on a recorded frame, the ``drawing`` of its particles
    (None between frames; see :mod:`pipeline.frames`)."""

    index: int
    time: float
    state: sim.State
    events: sim.StepEvents
    stats: dict[str, float]
    notes: list[tuple[str, str]]
    drawing: Drawing | None

    @classmethod
    def of(
        cls, index: int, result: sim.StepResult, drawing: Drawing | None, seen: set[str], model: sim.Model
    ) -> StepFrame:
        """The frame of step ``index``; ``seen`` carries the reported firsts across steps."""
        state, events = result.state, result.events
        notes = notable_events(events, seen, model.solids.names, state.time)
        return cls(index, state.time, state, events, sim.step_statistics(state, events), notes, drawing)


#: How falls stores sound: WAV of 32-bit floats (``impacts.wav``, and embedded in the .rrd).
WAV_FORMAT = {"format": "WAV", "subtype": "FLOAT"}


@dataclass(frozen=True)
class Sound:
    """The run's finished sound: ``samples`` (N, channels) float32 in [-1, 1] at
    ``sample_rate`` Hz, from the start of the run to its end (or to the last step run)."""

    samples: np.ndarray
    sample_rate: int

    @property
    def duration(self) -> float:
        """s of sound."""
        return len(self.samples) / self.sample_rate

    def write_wav(self, target) -> None:
        """Write the sound as WAV to ``target``: a path, a binary stream, or the descriptor of a
        file open for writing (left open; libsndfile then writes it itself, so a full disk is
        its error, not a Python exception printed from inside its callbacks)."""
        import soundfile

        options = {"closefd": False} if isinstance(target, int) else {}
        soundfile.write(target, self.samples, self.sample_rate, **WAV_FORMAT, **options)

    def wav(self) -> bytes:
        """The sound as the bytes of a WAV file."""
        import io

        buffer = io.BytesIO()
        self.write_wav(buffer)
        return buffer.getvalue()


class Sink(Protocol):
    """A recorder. ``open`` once, ``write`` every step, ``close`` once with the run's status
    (``completed``, ``interrupted`` or ``failed``). A sink never changes the simulation.
    ``draws``: it needs the frames' particle drawings (else the runner draws none).

    Two optional parts, looked up with ``getattr`` (absent means no), hand the run's sound from
    the sink that makes it to those that embed it, without one reading another's file: a sink
    with a ``sound`` attribute (:class:`Sound` or None) makes it, by the end of its ``close``;
    a sink with ``embeds_audio = True`` gets it through ``embed_audio(sound)`` before its own
    ``close`` (only if a sound was made). The runner closes the makers first."""

    name: str
    draws: bool

    def open(self, context: RunContext) -> None: ...

    def write(self, frame: StepFrame) -> None: ...

    def close(self, status: str) -> None: ...


class AudioEmbedder(Sink, Protocol):
    """A sink with ``embeds_audio = True``: it takes the run's sound before it closes (see :class:`Sink`)."""

    embeds_audio: bool

    def embed_audio(self, sound: Sound) -> None: ...


def embeds_audio(sink: Sink) -> TypeGuard[AudioEmbedder]:
    """Whether ``sink`` embeds the run's sound (its ``embeds_audio`` attribute, absent means no)."""
    return bool(getattr(sink, "embeds_audio", False))


@overload
def time_ns(seconds: float) -> int: ...


@overload
def time_ns(seconds: np.ndarray) -> np.ndarray: ...


def time_ns(seconds: float | np.ndarray) -> np.ndarray | int:
    """Simulation time in integer nanoseconds (rounded), the unit of every recorded timeline:
    an int of a number, an int64 array of an array (of at least one dimension)."""
    if np.ndim(seconds):
        return np.rint(np.asarray(seconds) * 1e9).astype(np.int64)
    return round(float(seconds) * 1e9)


def focus_box(model: sim.Model) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners (m) of where the action is: emitters, finite solids and the planes
    below them, padded and clipped to the scene bounds (the bounds if there is nothing)."""
    from sim.emit import Lip, Nozzle

    points = []
    for emitter in model.emitters:
        for name in ("position", "center", "segment_start"):
            if hasattr(emitter, name):
                points.append(np.atleast_2d(getattr(emitter, name)))
        if isinstance(emitter, Lip):  # the far ends of its segments
            points.append(emitter.segment_start + emitter.segment_vector)
        if isinstance(emitter, Nozzle):  # a jet: its drag-free arc for up to 1.5 s (fountains rise)
            t = np.linspace(0.0, 1.5, 16)[:, None]
            velocity = emitter.speed * emitter.basis[0]
            arc = emitter.position + velocity * t + 0.5 * model.gravity * t**2
            points.append(arc[arc[:, 2] >= emitter.position[2] - 0.5])
    solids = model.solids
    parts = (solids, *(mover.body for mover in solids.movers))  # moving solids where the scene places them
    for part in parts:
        for center, radius in zip(part.sphere_center, part.sphere_radius):
            points.append(np.array([center - radius, center + radius]))
    for _, vertices, _ in solids.meshes:
        points.append(vertices)
    bounds_low = np.where(np.isfinite(model.bounds_min), model.bounds_min, -10.0)
    bounds_high = np.where(np.isfinite(model.bounds_max), model.bounds_max, 10.0)
    if not points:
        return bounds_low, bounds_high
    cloud = np.concatenate(points)
    low, high = cloud.min(axis=0), cloud.max(axis=0)
    pad = 0.15 * max(float(np.max(high - low)), 0.5)
    low, high = low - pad, high + pad
    for point in (point for part in parts for point in part.plane_point):  # the floor the water falls to
        low, high = np.minimum(low, point), np.maximum(high, point)
    return np.maximum(low, bounds_low), np.minimum(high, bounds_high)


def plane_quad(
    point: np.ndarray, normal: np.ndarray, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A square patch of an infinite plane covering the box [low, high], for drawing.

    Returns vertices (4, 3) and triangles (2, 3).
    """
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    center = np.clip(point, low, high)
    center = center - ((center - point) @ normal) * normal
    half = 0.5 * float(np.max(high - low))
    corners = np.array([center + half * (su * u + sv * v) for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return corners, np.array([[0, 1, 2], [0, 2, 3]])


def solid_drawables(model: sim.Model) -> list[dict]:
    """Each solid as something drawable: {"name", "kind", "absorb", and either "vertices" (V, 3)
    + "triangles" (T, 3) or "center" (3,) + "radius"}; a moving solid where the scene places it
    (its pose at time t: ``model.solids.pose(index, t)``), with "moves": True."""
    solids = model.solids
    drawables = []
    meshes = {index: (vertices, triangles) for index, vertices, triangles in solids.meshes}
    spheres: dict[int, tuple[np.ndarray, float]] = {}
    planes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for part in (solids, *(mover.body for mover in solids.movers)):  # moving ones where the scene places them
        spheres |= {int(s): (c, r) for s, c, r in zip(part.sphere_solid, part.sphere_center, part.sphere_radius)}
        planes |= {int(s): (p, n) for s, p, n in zip(part.plane_solid, part.plane_point, part.plane_normal)}
    for index, (name, kind) in enumerate(zip(solids.names, solids.kinds)):
        item = {"name": name, "kind": kind, "absorb": bool(model.materials.absorb[index])}
        item["moves"] = solids.mover(index) is not None
        if index in spheres:
            item["center"], item["radius"] = spheres[index][0], float(spheres[index][1])
        elif index in planes:
            item["vertices"], item["triangles"] = plane_quad(*planes[index], *focus_box(model))
        else:
            item["vertices"], item["triangles"] = meshes[index]
        drawables.append(item)
    return drawables


#: A full capacity is reported at most once per this many seconds of simulated time and cause
#: (a scene that runs full would otherwise log a warning every step).
OVERFLOW_REPORT_INTERVAL = 0.5


def notable_events(
    events: sim.StepEvents, seen: set[str], solid_names: tuple[str, ...], time: float = 0.0
) -> list[tuple[str, str]]:
    """(level, text) lines worth a log entry: firsts, capacity overflow (at most once per
    OVERFLOW_REPORT_INTERVAL s of simulated ``time`` and cause), and bursts.

    ``seen`` remembers what was already reported (updated in place).
    """
    lines = []

    def first(key: str, text: str) -> None:
        if key not in seen:
            seen.add(key)
            lines.append(("INFO", text))

    for solid in np.unique(events.impacts.solid):
        first(f"impact:{solid}", f"first impact on {solid_names[solid]}")
    if len(events.splits):
        first("split", f"first split ({len(events.splits)} this step)")
    coalesced = int(np.count_nonzero(events.pairs.outcome == sim.PairOutcome.COALESCE))
    if coalesced:
        first("coalesce", f"first coalescence ({coalesced} this step)")
    if np.count_nonzero(events.pairs.outcome == sim.PairOutcome.BOUNCE):
        first("bounce", "first bounce between drops")
    if len(events.mist):
        first("mist", f"first mist: {len(events.mist)} puff(s)")
    if events["splashes"]:
        first("splash", f"first splash on a pool ({events['ejecta']} ejected drop(s))")
    if len(events.bubbles):
        first("bubbles", f"first bubbles under a pool: {len(events.bubbles)}")
    for name in sim.events.names(group="overflow"):
        key = f"{name}:{int(time // OVERFLOW_REPORT_INTERVAL)}"
        if events[name] and key not in seen:
            seen.add(key)
            kind = name.removeprefix("overflow_")
            lines.append(
                ("WARN", f"capacity full: {events[name]} {kind} creations dropped this step (totals: stats.json)")
            )
    if len(events.splits) >= 200:
        lines.append(("INFO", f"burst: {len(events.splits)} splits in one step"))
    return lines
