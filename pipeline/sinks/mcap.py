"""MCAP sink: the run as ``recording.mcap``, readable by Foxglove and by Rerun's importer, and
optionally served live to Foxglove while the run goes.

Written with the Foxglove SDK (``foxglove-sdk``): typed channels of Foxglove's protobuf
schemas and JSON-schema channels, logged into a context of the run's own that an MCAP writer
(and, with ``falls run --foxglove``, the SDK's WebSocket server) reads.

Topics (log time = simulation time in ns):
    /water            foxglove.PointCloud per recorded frame (see pipeline.frames); packed
                      float32 x, y, z, vx, vy, vz, radius, uint8 state (ParticleState) and uint8
                      red, green, blue, alpha (33 bytes a drop)
    /mist             foxglove.PointCloud per mist frame; float32 x, y, z, radius (16 bytes)
    /foam, /bubbles   foxglove.PointCloud per water frame of a scene with pools; float32 x, y, z,
                      radius (16 bytes)
    /pools/<name>/surface  foxglove.Grid per water frame: the pool's cells (row-major from its
                      grid's lower corner, the pose at the still level), each with uint8 red,
                      green, blue, alpha (water blue to white by the foam), float32 elevation
                      (m above the level; NaN outside the pool's region) and float32 foam
                      (patches per cell): 12 bytes a cell
    /events/impacts   foxglove.PointCloud of the step's impacts: x, y, z, speed, angle, mass,
                      solid, outcome (every step with impacts)
    /events/log       foxglove.Log of notable events
    /events/records   JSON (schema falls.EventRecord): per step and kind, count and summary
    /stats            JSON (schema falls.StepStats): every declared statistic of every step
                      (:mod:`sim.events`), each described in the schema
    /solids           foxglove.SceneUpdate, once at t = 0 (a pool as its region's outline):
                      each solid where the scene places it, entity id = its name, in the frame
                      ``world``, or a moving solid in a frame of its own, ``solids/<name>``
                      (frame-locked: it moves with its frame)
    /tf               foxglove.FrameTransforms, only in scenes with moving solids: at t = 0 and
                      at every water frame, parent ``world`` to child ``solids/<name>`` for
                      each moving solid, its pose at that time (``model.solids.pose``: a point
                      the scene places at x is at R x + offset; translation = offset, rotation
                      = R as a quaternion). Foxglove's 3D panel moves the solids by it; the
                      geometry is sent once
    /audio/impacts    foxglove.RawAudio: the run's sound (impacts.wav) in blocks of
                      :data:`AUDIO_BLOCK_SECONDS`, 16-bit PCM (the one format Foxglove plays),
                      each stamped with its start; written when the run closes, as the sound
                      is made then (see :class:`pipeline.sinks.base.Sink`)
Metadata ``run`` holds the manifest's key facts; the scene file is attached as ``scene.toml``.

Building the messages and the SDK's writing (serialisation, chunk compression, disk writes)
run on a background thread, so recording overlaps the next simulation step; message order is
preserved. The first chunk is flushed after the first step, so that a run stopped within its
first second (killed, out of memory) still leaves a readable file.
"""

from __future__ import annotations

import functools
import json
import logging
import queue
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

import sim
import sim.events
from pipeline import interrupts
from pipeline.frames import Drawn, PoolGrid
from pipeline.scenes import Compression
from pipeline.sinks.base import (
    POOL_COLOR,
    SOLID_COLOR,
    STATE_COLORS,
    RunContext,
    Sound,
    StepFrame,
    pool_outlines,
    solid_drawables,
    surface_colors,
    time_ns,
)
from pipeline.viewer import DEFAULT_BIND, WebServe

WATER_DTYPE = np.dtype(
    [(name, "<f4") for name in ("x", "y", "z", "vx", "vy", "vz", "radius")]
    + [(name, "u1") for name in ("state", "red", "green", "blue", "alpha")]
)
MIST_DTYPE = np.dtype([(name, "<f4") for name in ("x", "y", "z", "radius")])
#: Foam and bubbles: as the mist.
POINT_DTYPE = MIST_DTYPE
GRID_DTYPE = np.dtype(
    [(name, "u1") for name in ("red", "green", "blue", "alpha")] + [(name, "<f4") for name in ("elevation", "foam")]
)
IMPACT_DTYPE = np.dtype([(name, "<f4") for name in ("x", "y", "z", "speed", "angle", "mass", "solid", "outcome")])
EVENT_KINDS = ("impact", "split", "bounce", "coalesce", "mist", "removal", "overflow")
EVENT_SCHEMA = {
    "title": "falls.EventRecord",
    "description": "All events of one kind in one step",
    "type": "object",
    "properties": {
        "step": {"type": "integer"},
        "time": {"type": "number"},
        "kind": {"type": "string", "enum": list(EVENT_KINDS)},
        "count": {"type": "integer"},
        "mean_speed": {"type": "number", "description": "m/s, impacts and pair events"},
        "centroid": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "by": {
            "type": "object",
            "additionalProperties": {"type": "integer"},
            "description": "counts by cause/outcome/solid",
        },
    },
    "required": ["step", "time", "kind", "count"],
}

#: Target size (bytes, before compression) of a chunk: big chunks compress best.
CHUNK_BYTES = 1 << 20
#: Seconds of sound per RawAudio message.
AUDIO_BLOCK_SECONDS = 0.1
#: Messages the live server queues per client before it drops the oldest: a slow client costs
#: at most this many frames of memory.
LIVE_BACKLOG = 64


class WriteErrors(logging.Handler):
    """Where the Foxglove SDK reports its MCAP writers' failures: it does not raise them, it
    logs one warning per message it could not write (to the ``foxglove.log_sink_set`` logger;
    with no handler, Python's last resort prints each to stderr, thousands of lines once a disk
    is full). While an :class:`McapSink` is open this handler takes those warnings: the first
    is the failure its next write raises, none is printed. The SDK does not say which writer
    failed, so every MCAP sink open in the process takes it (runs in one process write one at
    a time)."""

    LOGGER = "foxglove.log_sink_set"

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.sinks: list[McapSink] = []

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if "McapError" in message:
            for sink in self.sinks:
                if sink.failure is None:
                    sink.failure = OSError(message)

    def watch(self, sink: McapSink) -> None:
        logger = logging.getLogger(self.LOGGER)
        if not self.sinks:
            logger.addHandler(self)
            logger.propagate = False
        self.sinks.append(sink)

    def forget(self, sink: McapSink) -> None:
        if sink in self.sinks:
            self.sinks.remove(sink)
            if not self.sinks:
                logger = logging.getLogger(self.LOGGER)
                logger.removeHandler(self)
                logger.propagate = True


WRITE_ERRORS = WriteErrors()


def stats_schema() -> dict:
    """JSON schema of a /stats message: step, time and every declared statistic, described
    by its declaration (:data:`sim.STATISTICS`)."""
    names = sim.events.names()
    properties = {"step": {"type": "integer"}, "time": {"type": "number", "description": "s simulated"}}
    for name in names:
        statistic = sim.STATISTICS[name]
        unit = f" ({statistic.unit})" if statistic.unit else ""
        properties[name] = {"type": "number", "description": f"{statistic.doc}{unit}; group {statistic.group}"}
    return {
        "title": "falls.StepStats",
        "description": "Statistics of one simulation step (counts during it, levels at its end)",
        "type": "object",
        "properties": properties,
        "required": ["step", "time", *names],
    }


def _timestamp(stamp: int):
    from foxglove.messages import Timestamp

    return Timestamp(*divmod(int(stamp), 1_000_000_000))


@functools.cache
def _fields(dtype: np.dtype) -> tuple:
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType

    kinds = {
        np.dtype("u1"): PackedElementFieldNumericType.Uint8,
        np.dtype("<f4"): PackedElementFieldNumericType.Float32,
    }
    fields, names = dtype.fields, dtype.names
    assert fields is not None and names is not None, f"{dtype} is not a structured dtype"
    return tuple(PackedElementField(name=name, offset=fields[name][1], type=kinds[fields[name][0]]) for name in names)


def cloud(data: np.ndarray, stamp: int):
    """A foxglove.PointCloud of ``data`` (structured records) in the world frame at ``stamp`` ns."""
    from foxglove.messages import PointCloud, Pose, Quaternion, Vector3

    return PointCloud(
        timestamp=_timestamp(stamp),
        frame_id="world",
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(w=1.0)),  # importers need it whole
        point_stride=data.dtype.itemsize,
        fields=list(_fields(data.dtype)),
        data=np.ascontiguousarray(data).tobytes(),
    )


def water_records(water: Drawn) -> np.ndarray:
    """(n,) WATER_DTYPE records of the drawn drops."""
    records = np.empty(len(water), dtype=WATER_DTYPE)
    for k, name in enumerate(("x", "y", "z")):
        records[name] = water.position[:, k]
        records[f"v{name}"] = water.velocity[:, k]
    records["radius"] = water.radius
    records["state"] = water.state
    colors = STATE_COLORS[water.state]
    for k, name in enumerate(("red", "green", "blue", "alpha")):
        records[name] = colors[:, k]
    return records


def mist_records(mist: Drawn) -> np.ndarray:
    """(n,) MIST_DTYPE records of the drawn puffs."""
    records = np.empty(len(mist), dtype=MIST_DTYPE)
    for k, name in enumerate(("x", "y", "z")):
        records[name] = mist.position[:, k]
    records["radius"] = mist.radius
    return records


def grid_records(grid: PoolGrid) -> np.ndarray:
    """(ny, nx) GRID_DTYPE records of a pool's surface (cells outside its region: NaN
    elevation, transparent)."""
    records = np.zeros(grid.shape, dtype=GRID_DTYPE)
    records["elevation"] = np.where(grid.inside, grid.heights, np.float32(np.nan))
    records["foam"] = grid.foam
    flat = records.reshape(-1)
    colors = surface_colors(grid)
    for k, name in enumerate(("red", "green", "blue", "alpha")):
        flat[name][grid.cells] = colors[:, k]
    return records


def surface_grid(grid: PoolGrid, stamp: int):
    """A foxglove.Grid of a pool's surface (:func:`grid_records`) at ``stamp`` ns."""
    from foxglove.messages import Grid, Pose, Quaternion, Vector2, Vector3

    records = grid_records(grid)
    x, y = map(float, grid.origin)
    return Grid(
        timestamp=_timestamp(stamp),
        frame_id="world",
        pose=Pose(position=Vector3(x=x, y=y, z=grid.level), orientation=Quaternion(w=1.0)),
        column_count=grid.shape[1],
        cell_size=Vector2(x=grid.cell, y=grid.cell),
        row_stride=grid.shape[1] * GRID_DTYPE.itemsize,
        cell_stride=GRID_DTYPE.itemsize,
        fields=list(_fields(GRID_DTYPE)),
        data=np.ascontiguousarray(records).tobytes(),
    )


def surface_topic(name: str) -> str:
    """The topic of the pool ``name``'s surface."""
    return f"/pools/{name}/surface"


def quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) unit quaternion of the rotation matrix ``rotation`` (3, 3), w >= 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat(canonical=True)
    return float(x), float(y), float(z), float(w)


def solid_frame(name: str) -> str:
    """The frame of the moving solid ``name`` (its pose over time is on /tf)."""
    return f"solids/{name}"


def solid_entity(item: dict, outline: np.ndarray | None, frame_id: str = "world"):
    """The foxglove.SceneEntity of a solid drawable (:func:`pipeline.sinks.base.solid_drawables`)
    where the scene places it, in ``frame_id``: a pool as its ``outline``, a sphere, or a
    triangle list."""
    from foxglove.messages import (
        Color,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SpherePrimitive,
        TriangleListPrimitive,
        Vector3,
    )

    r, g, b, a = map(float, (POOL_COLOR if item["absorb"] else SOLID_COLOR) / 255.0)
    color = Color(r=r, g=g, b=b, a=a)
    spheres, triangles, lines = [], [], []
    if outline is not None:  # its surface moves: /pools/<name>/surface
        lines.append(
            LinePrimitive(
                type=LinePrimitiveLineType.LineStrip,
                pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
                thickness=2.0,
                scale_invariant=True,
                points=[Point3(x=x, y=y, z=z) for x, y, z in outline.tolist()],
                color=color,
            )
        )
    elif "radius" in item:
        x, y, z = map(float, item["center"])
        size = 2 * float(item["radius"])
        pose = Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(w=1.0))
        spheres.append(SpherePrimitive(pose=pose, size=Vector3(x=size, y=size, z=size), color=color))
    else:
        points = [Point3(x=x, y=y, z=z) for x, y, z in np.asarray(item["vertices"], dtype=float).tolist()]
        triangles.append(
            TriangleListPrimitive(
                pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
                points=points,
                color=color,
                indices=[int(i) for i in np.asarray(item["triangles"]).ravel()],
            )
        )
    return SceneEntity(
        frame_id=frame_id, id=item["name"], frame_locked=True, spheres=spheres, triangles=triangles, lines=lines
    )


def solid_transforms(model: sim.Model, moving: list[tuple[int, str]], time: float, stamp: int):
    """foxglove.FrameTransforms of the ``moving`` solids ((index, name)) at ``time`` s, stamped
    ``stamp`` ns: world to each one's frame (:func:`solid_frame`), its pose then."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

    transforms = []
    for index, name in moving:
        rotation, offset = model.solids.pose(index, time)
        x, y, z = map(float, offset)
        qx, qy, qz, qw = quaternion(rotation)
        transforms.append(
            FrameTransform(
                timestamp=_timestamp(stamp),
                parent_frame_id="world",
                child_frame_id=solid_frame(name),
                translation=Vector3(x=x, y=y, z=z),
                rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
            )
        )
    return FrameTransforms(transforms=transforms)


def _point_cloud(drawn: Drawn, stamp: int):
    return cloud(mist_records(drawn), stamp)


def pcm16(samples: np.ndarray) -> np.ndarray:
    """Float samples in [-1, 1] as interleaved little-endian 16-bit PCM (rounded, clipped)."""
    return np.clip(np.rint(np.asarray(samples, dtype=np.float64) * 32767.0), -32768, 32767).astype("<i2")


def audio_blocks(sound: Sound, block_seconds: float = AUDIO_BLOCK_SECONDS):
    """(start ns, foxglove.RawAudio) blocks of ``sound``, in order, covering all of it."""
    from foxglove.messages import RawAudio

    samples = sound.samples
    pcm = pcm16(samples[:, None] if samples.ndim == 1 else samples)  # (frames, channels), even of no frames
    frames = max(1, round(block_seconds * sound.sample_rate))
    for start in range(0, len(pcm), frames):
        stamp = round(start * 1e9 / sound.sample_rate)
        block = RawAudio(
            timestamp=_timestamp(stamp),
            data=pcm[start : start + frames].tobytes(),
            format="pcm-s16",
            sample_rate=sound.sample_rate,
            number_of_channels=pcm.shape[1],
        )
        yield stamp, block


@dataclass(frozen=True)
class FoxgloveServe:
    """Serve a run's MCAP channels live to Foxglove (its WebSocket protocol, the SDK's server)
    on ``bind``:``port`` (``port`` 0: any free port), this machine only unless the user binds
    another address (as for the Rerun web viewer, :data:`pipeline.viewer.DEFAULT_BIND`). With
    ``wait`` > 0 the run waits up to that many s for a client to subscribe before its first step
    (a short run is otherwise over before Foxglove connects). ``announce`` gets the address to
    open once the server listens (default: a line on stderr). The server stops when the run's
    files are closed."""

    bind: str = DEFAULT_BIND
    port: int = 8765
    wait: float = 0.0
    announce: Callable[[str], None] | None = None

    def url(self, port: int) -> str:
        """``ws://HOST:PORT`` for a client (this machine's name when every interface is bound)."""
        return f"ws://{WebServe(bind=self.bind).host}:{port}"

    def start(self, context, name: str):
        """Start the server on the SDK ``context``; returns (server, the subscription Event)."""
        import foxglove
        from foxglove.websocket import Capability, ServerListener

        subscribed = threading.Event()

        class Listener(ServerListener):
            def on_subscribe(self, client, channel) -> None:
                subscribed.set()

        server = foxglove.start_server(
            name=name,
            host=self.bind,
            port=self.port,
            context=context,
            capabilities=[Capability.Time],
            server_listener=Listener(),
            message_backlog_size=LIVE_BACKLOG,
        )
        url = self.url(server.port)
        if self.announce is not None:
            self.announce(url)
        else:
            print(
                f"falls: watch the run live in Foxglove: open {url} (Open connection > Foxglove WebSocket)"
                + (f"; the run waits up to {self.wait:g} s for it" if self.wait > 0 else ""),
                file=sys.stderr,
                flush=True,
            )
        return server, subscribed


class _Channel(Protocol):
    """What the sink uses of a Foxglove channel, typed (``PointCloudChannel``, ...) or schemaless
    (``foxglove.Channel``): the SDK's channel classes share no base class."""

    def log(self, message: Any, /, *, log_time: int | None = None) -> None: ...

    def close(self) -> None: ...


class McapSink:
    """``recording.mcap`` (see the module docstring); embeds the run's sound as RawAudio."""

    name = "mcap"
    draws = True
    embeds_audio = True
    file_name = "recording.mcap"

    def open(self, context: RunContext) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.context = context
        self.server = None
        self.fox = foxglove.Context()  # the run's own: its channels reach only this run's sinks
        compression = {
            Compression.ZSTD: MCAPCompression.Zstd,
            Compression.LZ4: MCAPCompression.Lz4,
            Compression.NONE: None,
        }[context.run.recording.mcap_compression]
        # Chunks are compressed on the writer thread (compression_threads=0: the step uses the
        # cores) and, with disable_seeking, built in memory and written whole: a seeking writer
        # streams each chunk behind a placeholder length (2**64 - 1) that it fills in when the
        # chunk ends, so a run killed mid-chunk would leave a record that mcap readers refuse.
        options = MCAPWriteOptions(
            compression=compression,
            profile="",
            chunk_size=CHUNK_BYTES,
            compression_threads=0,
            disable_seeking=True,
        )
        self.failure: BaseException | None = None
        self.writer = foxglove.open_mcap(
            context.partial_path(self.file_name), allow_overwrite=True, context=self.fox, writer_options=options
        )
        WRITE_ERRORS.watch(self)
        try:
            self._begin(context)
        except BaseException:  # not opened, so never closed by the runner: end what began here
            if self.server is not None:
                self.server.stop()
            WRITE_ERRORS.forget(self)
            self.writer.close()
            raise

    def _begin(self, context: RunContext) -> None:
        """The channels, the run's metadata and scene, the live server if asked for, the
        solids, and the writer thread."""
        import foxglove
        from foxglove.channels import LogChannel, PointCloudChannel, RawAudioChannel, SceneUpdateChannel

        fox = self.fox
        self.channels: dict[str, _Channel] = {
            topic: PointCloudChannel(topic, context=fox) for topic in ("/water", "/mist", "/events/impacts")
        }
        if context.model.solids.pools:  # the pools' topics only in scenes that have pools
            from foxglove.channels import GridChannel

            for topic in ("/foam", "/bubbles"):
                self.channels[topic] = PointCloudChannel(topic, context=fox)
            for basin in context.model.solids.pools:
                self.channels[surface_topic(basin.name)] = GridChannel(surface_topic(basin.name), context=fox)
        self.channels["/events/log"] = LogChannel("/events/log", context=fox)
        self.channels["/solids"] = SceneUpdateChannel("/solids", context=fox)
        drawables = solid_drawables(context.model)
        self.moving = [(index, item["name"]) for index, item in enumerate(drawables) if item["moves"]]
        if self.moving:  # the moving solids' frames only in scenes that have them
            from foxglove.channels import FrameTransformsChannel

            self.channels["/tf"] = FrameTransformsChannel("/tf", context=fox)
        self.channels["/audio/impacts"] = RawAudioChannel("/audio/impacts", context=fox)
        for topic, schema in (("/stats", stats_schema()), ("/events/records", EVENT_SCHEMA)):
            self.channels[topic] = foxglove.Channel(topic, schema=schema, context=fox)
        self.stat_names = sim.events.names()
        self.writer.write_metadata("run", context.metadata)
        self.writer.attach(
            log_time=0,
            create_time=0,
            name="scene.toml",
            media_type="application/toml",
            data=context.run.source_text.encode(),
        )
        live = getattr(context, "foxglove", None)
        if live is not None:  # a FoxgloveServe: the same channels, served while the run goes
            self.server, subscribed = live.start(fox, f"falls {context.run.scene.name} ({context.run_id})")
            if live.wait > 0:  # a signal meanwhile ends the wait (and the run)
                interrupts.wait(subscribed.is_set, live.wait)
        self.channels["/solids"].log(self._solids(), log_time=0)
        if self.moving:
            self.channels["/tf"].log(solid_transforms(context.model, self.moving, 0.0, 0), log_time=0)
        self.last_stamp = 0
        self.steps = 0
        self.pending: queue.Queue = queue.Queue(maxsize=8)
        self.worker = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self.worker.start()

    def _drain(self) -> None:
        """Log queued messages in order; remember the first failure."""
        while (item := self.pending.get()) is not None:
            if self.failure is None:
                try:
                    for topic, stamp, message in item:
                        self.channels[topic].log(message() if callable(message) else message, log_time=stamp)
                    self.steps += 1
                    if self.steps == 1:
                        self.writer.flush()  # a first chunk on disk at once
                    if self.server is not None and item:
                        self.server.broadcast_time(item[-1][1])  # the live clock follows the simulation
                except BaseException as error:  # reported by write() or close()
                    self.failure = error

    def _enqueue(self, messages: list) -> None:
        if self.failure is not None:
            raise RuntimeError(f"MCAP writer failed: {self.failure}") from self.failure
        self.pending.put(messages)

    def _solids(self):
        from foxglove.messages import SceneUpdate

        outlines = pool_outlines(self.context.model)
        entities = [
            solid_entity(item, outlines.get(index), solid_frame(item["name"]) if item["moves"] else "world")
            for index, item in enumerate(solid_drawables(self.context.model))
        ]
        return SceneUpdate(entities=entities)

    def write(self, frame: StepFrame) -> None:
        from foxglove.messages import Log, LogLevel

        stamp = self.last_stamp = time_ns(frame.time)
        messages: list = []
        if frame.drawing is not None:  # built on the writer thread (the drawing is never modified)
            water, mist = frame.drawing.water, frame.drawing.mist
            if water is not None:
                messages.append(("/water", stamp, lambda: cloud(water_records(water), stamp)))
            if mist is not None:
                messages.append(("/mist", stamp, lambda: cloud(mist_records(mist), stamp)))
            for topic, drawn in (("/foam", frame.drawing.foam), ("/bubbles", frame.drawing.bubbles)):
                if drawn is not None:
                    messages.append((topic, stamp, functools.partial(_point_cloud, drawn, stamp)))
            for grid in frame.drawing.surfaces(self.context.model.solids.pools):
                messages.append((surface_topic(grid.name), stamp, functools.partial(surface_grid, grid, stamp)))
            if water is not None and self.moving:
                transforms = functools.partial(solid_transforms, self.context.model, self.moving, frame.time, stamp)
                messages.append(("/tf", stamp, transforms))
        impacts = frame.events.impacts
        if len(impacts):
            records = np.empty(len(impacts), dtype=IMPACT_DTYPE)
            for k, name in enumerate(("x", "y", "z")):
                records[name] = impacts.position[:, k]
            for name in ("speed", "angle", "mass", "solid", "outcome"):
                records[name] = getattr(impacts, name)
            messages.append(("/events/impacts", stamp, lambda: cloud(records, stamp)))
        levels = {"INFO": LogLevel.Info, "WARN": LogLevel.Warning, "ERROR": LogLevel.Error}
        for level, text in frame.notes:
            messages.append(
                (
                    "/events/log",
                    stamp,
                    Log(timestamp=_timestamp(stamp), level=levels[level], message=text, name="falls"),
                )
            )
        for record in event_records(frame, self.context.model.solids.names):
            messages.append(("/events/records", stamp, json.dumps(record).encode()))
        stats = {"step": frame.index, "time": frame.time} | {name: frame.stats[name] for name in self.stat_names}
        messages.append(("/stats", stamp, json.dumps(stats).encode()))
        self._enqueue(messages)

    def embed_audio(self, sound: Sound) -> None:
        """Queue the run's finished sound as RawAudio blocks (called once, before close; a
        writer that failed is reported by close, which must still run)."""
        if self.failure is None:
            self.pending.put([("/audio/impacts", stamp, block) for stamp, block in audio_blocks(sound)])

    def close(self, status: str) -> None:
        from foxglove.messages import Log, LogLevel

        try:
            if status != "completed":
                stamp = self.last_stamp
                entry = Log(timestamp=_timestamp(stamp), level=LogLevel.Warning, message=f"run {status}", name="falls")
                self.pending.put([("/events/log", stamp, entry)])
            self.pending.put(None)
            self.worker.join()
            for channel in self.channels.values():
                channel.close()
            self.writer.close()
        finally:
            WRITE_ERRORS.forget(self)
            if self.server is not None:  # its port is free again when stop returns
                self.server.stop()
                self.server = None
        if self.failure is not None:
            raise RuntimeError(f"MCAP writer failed: {self.failure}") from self.failure


def _summary(kind: str, frame: StepFrame, count: int, **extra) -> dict:
    return {"step": frame.index, "time": frame.time, "kind": kind, "count": int(count)} | extra


def _counted(values: np.ndarray) -> list[tuple[int, int]]:
    """(value, count) of the small non-negative integers ``values``, ascending by value (what
    ``np.unique(..., return_counts=True)`` gives, from a bincount: a step's few events)."""
    counts = np.bincount(values.astype(np.intp, copy=False))
    present = np.flatnonzero(counts)
    return list(zip(present.tolist(), counts[present].tolist(), strict=True))


def _centroid(positions: np.ndarray) -> list[float]:
    return [float(c) for c in positions.mean(axis=0)]


def event_records(frame: StepFrame, solid_names: tuple[str, ...]) -> list[dict]:
    """Typed per-kind summaries of one step's events (only the kinds that occurred)."""
    events, records = frame.events, []
    impacts = events.impacts
    if len(impacts):
        by = {solid_names[s]: int(c) for s, c in _counted(impacts.solid)}
        by |= {f"outcome_{sim.ImpactOutcome(o).name.lower()}": int(c) for o, c in _counted(impacts.outcome)}
        records.append(
            _summary(
                "impact",
                frame,
                len(impacts),
                mean_speed=float(impacts.speed.mean()),
                centroid=_centroid(impacts.position),
                by=by,
            )
        )
    if len(events.splits):
        splits = events.splits
        records.append(
            _summary(
                "split", frame, len(splits), mean_speed=float(splits.speed.mean()), centroid=_centroid(splits.position)
            )
        )
    for outcome, kind in ((sim.PairOutcome.BOUNCE, "bounce"), (sim.PairOutcome.COALESCE, "coalesce")):
        chosen = events.pairs.outcome == outcome
        if chosen.any():
            records.append(
                _summary(
                    kind,
                    frame,
                    int(np.count_nonzero(chosen)),
                    mean_speed=float(events.pairs.relative_speed[chosen].mean()),
                    centroid=_centroid(events.pairs.position[chosen]),
                )
            )
    if len(events.mist):
        causes = np.bincount(events.mist.cause, minlength=len(sim.MistCause))
        by = {cause.name.lower(): int(causes[cause]) for cause in sim.MistCause if causes[cause]}
        records.append(_summary("mist", frame, len(events.mist), centroid=_centroid(events.mist.position), by=by))
    for group, kind in (("removed", "removal"), ("overflow", "overflow")):
        by = {name.removeprefix(f"{group}_"): events[name] for name in sim.events.names(group=group) if events[name]}
        if by:
            records.append(_summary(kind, frame, sum(by.values()), by=by))
    return records
