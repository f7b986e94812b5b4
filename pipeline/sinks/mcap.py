"""MCAP sink: the run as ``recording.mcap``, readable by Foxglove and by Rerun's importer.

Topics (log time = simulation time in ns):
    /water            foxglove.PointCloud per recorded frame (see pipeline.frames); packed
                      float32 x, y, z, vx, vy, vz, radius, uint8 state (ParticleState) and uint8
                      red, green, blue, alpha (33 bytes a drop)
    /mist             foxglove.PointCloud per mist frame; float32 x, y, z, radius (16 bytes)
    /events/impacts   foxglove.PointCloud of the step's impacts: x, y, z, speed, angle, mass,
                      solid, outcome (every step with impacts)
    /events/log       foxglove.Log of notable events
    /events/records   JSON (schema falls.EventRecord): per step and kind, count and summary
    /stats            JSON (schema falls.StepStats): every statistic of every step
    /solids           foxglove.SceneUpdate, once at t = 0
Metadata ``run`` holds the manifest's key facts; the scene file is attached as ``scene.toml``.

Serialisation, compression and disk writes run on a background thread (they release the GIL),
so recording overlaps the next simulation step; message order is preserved.
"""

from __future__ import annotations

import functools
import json
import queue
import threading

import numpy as np
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

import sim
import sim.events
from pipeline.frames import Drawn
from pipeline.scenes import Compression
from pipeline.sinks.base import (
    POOL_COLOR,
    SOLID_COLOR,
    STATE_COLORS,
    RunContext,
    StepFrame,
    solid_drawables,
    time_ns,
)

F32, U8 = PackedElementField.FLOAT32, PackedElementField.UINT8
WATER_DTYPE = np.dtype(
    [(name, "<f4") for name in ("x", "y", "z", "vx", "vy", "vz", "radius")]
    + [(name, "u1") for name in ("state", "red", "green", "blue", "alpha")]
)
MIST_DTYPE = np.dtype([(name, "<f4") for name in ("x", "y", "z", "radius")])
IMPACT_DTYPE = np.dtype([(name, "<f4") for name in ("x", "y", "z", "speed", "angle", "mass", "solid", "outcome")])
COMPRESSION = {
    Compression.LZ4: CompressionType.LZ4,
    Compression.ZSTD: CompressionType.ZSTD,
    Compression.NONE: CompressionType.NONE,
}
LOG_LEVELS = {"INFO": Log.INFO, "WARN": Log.WARNING, "ERROR": Log.ERROR}

STATS_SCHEMA = {
    "title": "falls.StepStats",
    "description": "Statistics of one simulation step (counts, kg, J); see sim.events.STAT_NAMES",
    "type": "object",
    "properties": {"step": {"type": "integer"}, "time": {"type": "number"}}
    | {name: {"type": "number"} for name in sim.STAT_NAMES},
    "required": ["step", "time", *sim.STAT_NAMES],
}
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


@functools.cache
def _fields(dtype: np.dtype) -> list[PackedElementField]:
    return [
        PackedElementField(
            name=name, offset=dtype.fields[name][1], type=U8 if dtype.fields[name][0] == np.uint8 else F32
        )
        for name in dtype.names
    ]


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)


#: Wire-format tag of PointCloud.data (field 6, length-delimited).
_DATA_TAG = _varint(PointCloud.DESCRIPTOR.fields_by_name["data"].number << 3 | 2)


def _cloud(data: np.ndarray, dtype: np.dtype, stamp: int) -> bytes:
    """A serialised foxglove.PointCloud of ``data`` (structured records of ``dtype``).

    The small header goes through protobuf; the point bytes are appended as field 6 directly
    (protobuf messages are concatenations of fields), which saves two copies of the payload.
    """
    cloud = PointCloud(frame_id="world", point_stride=dtype.itemsize, fields=_fields(dtype))
    cloud.timestamp.FromNanoseconds(stamp)
    cloud.pose.position.SetInParent()  # a present (zero) translation: importers need the full pose
    cloud.pose.orientation.w = 1.0
    payload = memoryview(np.ascontiguousarray(data)).cast("B")
    return b"".join([cloud.SerializeToString(), _DATA_TAG, _varint(payload.nbytes), payload])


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


#: Chunk size of the file: big chunks compress best. The first chunk is small, so that a run
#: stopped within its first second (killed, out of memory) still leaves a readable file.
CHUNK_BYTES = 1 << 20
FIRST_CHUNK_BYTES = 16 << 10


def _grow_chunks(writer: Writer) -> None:
    """Once the first chunk is on disk, use :data:`CHUNK_BYTES` chunks. The mcap Writer takes
    its chunk size only at construction; if a later version renames the attribute, the file
    keeps small chunks (larger, and as readable)."""
    if getattr(writer, "_Writer__chunk_size", CHUNK_BYTES) < CHUNK_BYTES:
        statistics = getattr(writer, "_Writer__statistics", None)
        if statistics is not None and statistics.chunk_count >= 1:
            writer._Writer__chunk_size = CHUNK_BYTES


class McapSink:
    name = "mcap"
    draws = True
    file_name = "recording.mcap"

    def open(self, context: RunContext) -> None:
        self.context = context
        self.writer = Writer(
            str(context.partial_path(self.file_name)),
            chunk_size=FIRST_CHUNK_BYTES,
            compression=COMPRESSION[context.run.recording.mcap_compression],
        )
        self.writer.start(profile="", library="falls")
        cloud = self._protobuf_schema(PointCloud)
        self.channels = {
            topic: self.writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=cloud)
            for topic in ("/water", "/mist", "/events/impacts")
        }
        self.channels["/events/log"] = self.writer.register_channel(
            topic="/events/log", message_encoding="protobuf", schema_id=self._protobuf_schema(Log)
        )
        self.channels["/solids"] = self.writer.register_channel(
            topic="/solids", message_encoding="protobuf", schema_id=self._protobuf_schema(SceneUpdate)
        )
        for topic, schema in (("/stats", STATS_SCHEMA), ("/events/records", EVENT_SCHEMA)):
            schema_id = self.writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_id
            )
        self.writer.add_metadata("run", context.metadata)
        self.writer.add_attachment(
            create_time=0,
            log_time=0,
            name="scene.toml",
            media_type="application/toml",
            data=context.run.source_text.encode(),
        )
        self._add("/solids", 0, self._solids())
        self.last_stamp = 0
        self.pending: queue.Queue = queue.Queue(maxsize=8)
        self.failure: BaseException | None = None
        self.worker = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self.worker.start()

    def _drain(self) -> None:
        """Write queued messages in order; remember the first failure."""
        while (item := self.pending.get()) is not None:
            if self.failure is None:
                try:
                    for topic, stamp, payload in item:
                        self._add(topic, stamp, payload() if callable(payload) else payload)
                    _grow_chunks(self.writer)
                except BaseException as error:  # reported by write() or close()
                    self.failure = error

    def _enqueue(self, messages: list) -> None:
        if self.failure is not None:
            raise RuntimeError(f"MCAP writer failed: {self.failure}") from self.failure
        self.pending.put(messages)

    def _protobuf_schema(self, message_type) -> int:
        return self.writer.register_schema(
            name=message_type.DESCRIPTOR.full_name,
            encoding="protobuf",
            data=build_file_descriptor_set(message_type).SerializeToString(),
        )

    def _add(self, topic: str, stamp: int, data: bytes) -> None:
        self.writer.add_message(channel_id=self.channels[topic], log_time=stamp, publish_time=stamp, data=data)

    def _solids(self) -> bytes:
        update = SceneUpdate()
        for item in solid_drawables(self.context.model):
            entity = update.entities.add(frame_id="world", id=item["name"], frame_locked=True)
            color = (POOL_COLOR if item["absorb"] else SOLID_COLOR) / 255.0
            if "radius" in item:
                sphere = entity.spheres.add()
                sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z = map(float, item["center"])
                sphere.pose.orientation.w = 1.0
                sphere.size.x = sphere.size.y = sphere.size.z = 2 * item["radius"]
                sphere.color.r, sphere.color.g, sphere.color.b, sphere.color.a = map(float, color)
                continue
            triangles = entity.triangles.add()
            triangles.pose.orientation.w = 1.0
            for x, y, z in np.asarray(item["vertices"], dtype=float):
                triangles.points.add(x=x, y=y, z=z)
            triangles.indices.extend(int(i) for i in np.asarray(item["triangles"]).ravel())
            triangles.color.r, triangles.color.g, triangles.color.b, triangles.color.a = map(float, color)
        return update.SerializeToString()

    def write(self, frame: StepFrame) -> None:
        stamp = self.last_stamp = time_ns(frame.time)
        messages = []

        if frame.drawing is not None:  # packed on the writer thread (the drawing is never modified)
            water, mist = frame.drawing.water, frame.drawing.mist
            if water is not None:
                messages.append(("/water", stamp, lambda: _cloud(water_records(water), WATER_DTYPE, stamp)))
            if mist is not None:
                messages.append(("/mist", stamp, lambda: _cloud(mist_records(mist), MIST_DTYPE, stamp)))
        impacts = frame.events.impacts
        if len(impacts):
            records = np.empty(len(impacts), dtype=IMPACT_DTYPE)
            for k, name in enumerate(("x", "y", "z")):
                records[name] = impacts.position[:, k]
            for name in ("speed", "angle", "mass", "solid", "outcome"):
                records[name] = getattr(impacts, name)
            messages.append(("/events/impacts", stamp, _cloud(records, IMPACT_DTYPE, stamp)))
        for level, text in frame.notes:
            entry = Log(level=LOG_LEVELS[level], message=text, name="falls")
            entry.timestamp.FromNanoseconds(stamp)
            messages.append(("/events/log", stamp, entry.SerializeToString()))
        for record in event_records(frame, self.context.model.solids.names):
            messages.append(("/events/records", stamp, json.dumps(record).encode()))
        stats = {"step": frame.index, "time": frame.time} | {name: frame.stats[name] for name in sim.STAT_NAMES}
        messages.append(("/stats", stamp, json.dumps(stats).encode()))
        self._enqueue(messages)

    def close(self, status: str) -> None:
        if status != "completed":
            entry = Log(level=Log.WARNING, message=f"run {status}", name="falls")
            entry.timestamp.FromNanoseconds(self.last_stamp)
            self.pending.put([("/events/log", self.last_stamp, entry.SerializeToString())])
        self.pending.put(None)
        self.worker.join()
        self.writer.finish()
        if self.failure is not None:
            raise RuntimeError(f"MCAP writer failed: {self.failure}") from self.failure


def _summary(kind: str, frame: StepFrame, count: int, **extra) -> dict:
    return {"step": frame.index, "time": frame.time, "kind": kind, "count": int(count)} | extra


def _centroid(positions: np.ndarray) -> list[float]:
    return [float(c) for c in positions.mean(axis=0)]


def event_records(frame: StepFrame, solid_names: tuple[str, ...]) -> list[dict]:
    """Typed per-kind summaries of one step's events (only the kinds that occurred)."""
    events, records = frame.events, []
    impacts = events.impacts
    if len(impacts):
        by = {solid_names[s]: int(c) for s, c in zip(*np.unique(impacts.solid, return_counts=True))}
        by |= {
            f"outcome_{sim.ImpactOutcome(o).name.lower()}": int(c)
            for o, c in zip(*np.unique(impacts.outcome, return_counts=True))
        }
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
                    np.count_nonzero(chosen),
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
