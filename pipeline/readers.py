"""Read recordings back with the real readers, and run Rerun's own checkers on them."""

from __future__ import annotations

import subprocess
import sys
from collections import defaultdict
from collections.abc import Callable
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


def rrd_summary(path: Path) -> dict[str, dict]:
    """Per entity path: ``rows`` (total over chunks), ``components`` (column names) and
    ``instances`` (per component, list of instance counts per row), read with
    ``rerun.chunk.RrdReader``. Works on files without a footer too."""
    from rerun.chunk import RrdReader

    summary: dict[str, dict] = defaultdict(lambda: {"rows": 0, "components": set(), "instances": defaultdict(list)})
    for chunk in RrdReader(str(path)).stream():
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
    from rerun.chunk import RrdReader

    keys, values = [], []
    for chunk in RrdReader(str(path)).stream():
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
    from rerun.chunk import RrdReader

    for chunk in RrdReader(str(path)).stream():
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
