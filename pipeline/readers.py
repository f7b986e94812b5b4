"""Read recordings back with the real readers, and run Rerun's own checkers on them."""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import sys
import tempfile
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np


def rerun_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python -m rerun ARGS`` (the CLI bundled with rerun-sdk), output captured."""
    return subprocess.run(
        [sys.executable, "-m", "rerun", *args], capture_output=True, text=True, timeout=timeout, check=False
    )


def verify_rrd(path: Path, *, footer: bool = True) -> tuple[bool, str]:
    """``rerun rrd verify``: (passed, its output). ``footer=False`` accepts a cut-off file."""
    args = ["rrd", "verify", str(path)] if footer else ["rrd", "verify", "--check-footers", "false", str(path)]
    done = rerun_cli(*args)
    return done.returncode == 0, done.stdout + done.stderr


def check_mcap(path: Path, *, recover: bool = False) -> tuple[bool, str]:
    """``rerun mcap check``: passed means exit code 0 *and* no topic marked PROBLEM (the tool
    exits 0 even then)."""
    done = rerun_cli("mcap", "check", *(["--recover"] if recover else []), str(path))
    return done.returncode == 0 and "PROBLEM" not in done.stdout, done.stdout + done.stderr


def convert_mcap(path: Path, out: Path, *, recover: bool = False) -> tuple[bool, str]:
    """``rerun mcap convert`` to ``out`` (.rrd), then ``rrd verify`` on the result."""
    done = rerun_cli(
        "mcap", "convert", "--application-id", "falls", *(["--recover"] if recover else []), "-o", str(out), str(path)
    )
    if done.returncode != 0 or not out.exists():
        return False, done.stdout + done.stderr
    return verify_rrd(out)


#: An ``.rrd`` file: a 12-byte stream header ("RRF2", the version, the options), then messages,
#: each a 16-byte header (its kind and its payload's length, little-endian u64) and the payload;
#: kind 0 ends the stream (a footer may follow).
RRD_STREAM_HEADER, RRD_MESSAGE_HEADER = 12, struct.Struct("<QQ")


def rrd_whole_length(path: Path) -> int | None:
    """Bytes of ``path`` up to its last whole message, if it is cut off inside one (a killed
    run's ``.rrd.partial``: the SDK's buffered writer stopped mid-message); None if it is not."""
    size = path.stat().st_size
    offset = RRD_STREAM_HEADER
    with path.open("rb") as file:
        while offset + RRD_MESSAGE_HEADER.size <= size:
            file.seek(offset)
            kind, length = RRD_MESSAGE_HEADER.unpack(file.read(RRD_MESSAGE_HEADER.size))
            if kind == 0:  # the stream's end: whole
                return None
            if offset + RRD_MESSAGE_HEADER.size + length > size:
                return offset
            offset += RRD_MESSAGE_HEADER.size + length
    return None if offset == size else offset


def rrd_chunks(path: Path) -> Iterator[Any]:
    """The chunks of ``path`` as ``rerun.chunk.RrdReader`` streams them; of its whole messages if
    it is cut off inside one (the reader refuses such a file, where Rerun's viewer and ``rrd
    verify`` read up to the cut), through a copy cut at the last whole message."""
    from rerun.chunk import RrdReader

    whole = rrd_whole_length(Path(path))
    if whole is None:
        yield from RrdReader(str(path)).stream()
        return
    with tempfile.TemporaryDirectory() as folder:
        copy = Path(folder) / Path(path).name
        shutil.copyfile(path, copy)
        os.truncate(copy, whole)
        yield from RrdReader(str(copy)).stream()


def rrd_summary(path: Path) -> dict[str, dict]:
    """Per entity path: ``rows`` (total over chunks), ``components`` (column names) and
    ``instances`` (per component, list of instance counts per row), read with
    ``rerun.chunk.RrdReader``. Works on files without a footer, and on files cut off inside a
    message (what they hold up to the cut), too."""
    summary: dict[str, dict] = defaultdict(lambda: {"rows": 0, "components": set(), "instances": defaultdict(list)})
    for chunk in rrd_chunks(path):
        batch = chunk.to_record_batch()
        entry = summary[chunk.entity_path]
        entry["rows"] += chunk.num_rows
        for name in batch.schema.names:
            entry["components"].add(name)
            if ":" in name and not chunk.is_static:
                column = batch.column(name)
                if hasattr(column, "value_lengths"):
                    entry["instances"][name].extend(column.value_lengths().fill_null(0).to_numpy().tolist())
    return dict(summary)


def rrd_column(path: Path, entity: str, component: str, index: str = "step") -> tuple[np.ndarray, list]:
    """Rows of one component of one entity, ordered by ``index``: (index values, per-row
    lists of values as numpy arrays)."""
    keys, values = [], []
    for chunk in rrd_chunks(path):
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        keys.extend(batch.column(index).to_numpy().tolist())
        column = batch.column(component)
        for row in range(len(column)):
            flat = column[row].values
            while hasattr(flat, "flatten"):  # nested (fixed-size) lists -> their scalars
                flat = flat.flatten()
            values.append(flat.to_numpy(zero_copy_only=False))
    order = np.argsort(keys, kind="stable")
    return np.asarray(keys)[order], [values[k] for k in order]


def rrd_static(path: Path, entity: str, component: str) -> np.ndarray:
    """The static value of one component of one entity, its scalars flattened (empty if none)."""
    for chunk in rrd_chunks(path):
        if chunk.entity_path == entity and chunk.is_static:
            batch = chunk.to_record_batch()
            if component in batch.schema.names:
                flat = batch.column(component)[-1].values
                while hasattr(flat, "flatten"):
                    flat = flat.flatten()
                return flat.to_numpy(zero_copy_only=False)
    return np.zeros(0)


def mcap_messages(path: Path, *, recover: bool = False) -> dict[str, list]:
    """Messages per topic: protobuf decoded, JSON parsed. ``recover`` reads a file without a
    summary (an interrupted run) by scanning it linearly."""
    import json

    from mcap.exceptions import EndOfFile
    from mcap.reader import NonSeekingReader, make_reader
    from mcap_protobuf.decoder import DecoderFactory

    topics: dict[str, list] = defaultdict(list)
    protobuf = DecoderFactory()
    decoders: dict[int, Callable[[bytes], Any]] = {}
    with open(path, "rb") as stream:
        reader = NonSeekingReader(stream) if recover else make_reader(stream)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.message_encoding == "json":
                    topics[channel.topic].append(json.loads(message.data))
                    continue
                assert schema is not None, f"{channel.topic}: {channel.message_encoding} messages without a schema"
                if schema.id not in decoders:
                    decoder = protobuf.decoder_for(channel.message_encoding, schema)
                    assert decoder is not None, f"{channel.topic}: no decoder of {channel.message_encoding} messages"
                    decoders[schema.id] = decoder
                topics[channel.topic].append(decoders[schema.id](message.data))
        except EndOfFile:
            if not recover:
                raise
    return dict(topics)


def mcap_metadata(path: Path) -> tuple[dict[str, dict], dict[str, bytes]]:
    """(metadata records by name, attachments by name) of a complete MCAP file."""
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        reader = make_reader(stream)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return metadata, attachments
