"""Every run's .rrd, MCAP, WAV and stats, read back with real readers and Rerun's own CLI."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading

import numpy as np
import pytest
import rerun as rr
import soundfile
from conftest import ROOT, SCENES, wait_for
from typer.testing import CliRunner

import sim
from pipeline import frames, readers, runner, scenes
from pipeline.sinks import audio
from pipeline.sinks.audio import PEAK, synthesize
from pipeline.sinks.base import STATE_COLORS

#: End-to-end: real runs of bundled scenes and the CLI (``pytest -m 'not slow'`` skips them).
pytestmark = pytest.mark.slow

os.environ["RERUN_STRICT"] = "1"  # silently dropped bad data becomes an error (child processes too)
rr.set_strict_mode(True)

#: Long enough for each scene's water to reach its solids.
BRIEF = {"fountain": 0.6, "obstacle": 0.5, "horseshoe": 1.4, "cascade": 0.8, "veil": 0.5}
BUNDLED = sorted(p.stem for p in SCENES.glob("*.toml"))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Each bundled scene run briefly with every sink."""
    runs = {}
    for name in BUNDLED:
        spec = scenes.load(SCENES / f"{name}.toml", (f"duration={BRIEF.get(name, 0.5)}",))
        out = tmp_path_factory.mktemp(name)
        runs[name] = runner.run(spec, out)
    return runs


@pytest.fixture(params=BUNDLED)
def result(request, recorded):
    return recorded[request.param]


def frame_indices(result, kind: str = "water") -> np.ndarray:
    """The steps the run recorded water (or mist) at: its scene's recording.fps (or mist_fps)."""
    spec = scenes.load(SCENES / f"{result.manifest['scene']}.toml").recording
    fps = spec.fps if kind == "water" else spec.mist_fps
    return np.flatnonzero(frames.frame_steps(result.manifest["steps"], result.manifest["dt"], fps))


def at_frames(result, name: str) -> list[int]:
    kind = "mist" if name.startswith("mist") else "water"
    return [int(result.stats["series"][name][k]) for k in frame_indices(result, kind)]


def test_run_folder_holds_every_file_and_no_partials(result):
    assert result.status == "completed", result.error
    names = sorted(p.name for p in result.out_dir.iterdir())
    assert names == ["impacts.wav", "manifest.json", "recording.mcap", "recording.rrd", "stats.json"]
    manifest = json.loads((result.out_dir / "manifest.json").read_text())
    assert manifest["status"] == "completed"
    assert manifest["scene_sha256"] == scenes.load(SCENES / f"{manifest['scene']}.toml").source_hash
    assert manifest["versions"]["rerun-sdk"] == "0.41.0"
    assert manifest["steps_done"] == manifest["steps"] and manifest["wall_time"] > 0


def test_rrd_verifies_and_has_one_arrow_row_per_frame_with_every_drop(result):
    path = result.out_dir / "recording.rrd"
    ok, output = readers.verify_rrd(path)
    assert ok, output
    summary = readers.rrd_summary(path)
    steps = result.manifest["steps"]
    water = summary["/world/water"]
    # 60 water and 30 mist frames per simulated second (the defaults), the first and last step
    # included.
    assert water["rows"] == result.manifest["frames"] == len(frame_indices(result))
    assert abs(result.manifest["frames"] - 1 - 60 * result.manifest["duration"]) <= 1
    assert summary["/world/mist"]["rows"] == result.manifest["mist_frames"] == len(frame_indices(result, "mist"))
    assert abs(result.manifest["mist_frames"] - 1 - 30 * result.manifest["duration"]) <= 1
    assert water["instances"]["Arrows3D:vectors"] == at_frames(result, "water_count")
    mist = summary["/world/mist"]
    assert mist["instances"]["Points3D:positions"] == at_frames(result, "mist_count")
    # The event sites: a row every step with that step's impacts, and the markers' look.
    sites = summary["/world/events/impacts"]
    assert sites["rows"] == steps
    assert sites["instances"]["Points3D:positions"] == [int(n) for n in result.stats["series"]["impacts"]]
    assert sites["instances"]["Points3D:radii"] == sites["instances"]["Points3D:colors"] == [1] * steps
    assert summary["/metrics/events/impacts"]["rows"] == steps + 1  # + the static series style
    assert summary["/metrics/particles/water_count"]["rows"] == steps + 1
    assert "AssetAudio:blob" in summary["/audio/impacts"]["components"]
    solids = {path for path in summary if path.startswith("/world/solids/")}
    assert len(solids) == len(scenes.load(SCENES / f"{result.manifest['scene']}.toml").scene.solids)


def test_rrd_arrows_are_the_drawn_displacements_and_colours_follow_state(recorded):
    result = recorded["obstacle"]
    path = result.out_dir / "recording.rrd"
    steps, vectors = readers.rrd_column(path, "/world/water", "Arrows3D:vectors")
    _, colors = readers.rrd_column(path, "/world/water", "Arrows3D:colors")
    assert list(steps) == list(frame_indices(result))
    last = vectors[-1].reshape(-1, 3)
    assert np.all(np.isfinite(last)) and np.abs(last).max() < 1.0  # metres per 4 ms step
    palette = {int.from_bytes(bytes(row), "big") for row in STATE_COLORS}  # stored as 0xRRGGBBAA
    used = set(np.concatenate(colors).tolist())
    assert used <= palette and len(used) >= 3  # fresh, struck and split at least


def test_mcap_checks_clean_and_matches_the_steps(result):
    path = result.out_dir / "recording.mcap"
    ok, output = readers.check_mcap(path)
    assert ok, output
    topics = readers.mcap_messages(path)
    steps = result.manifest["steps"]
    assert len(topics["/water"]) == result.manifest["frames"]
    assert len(topics["/mist"]) == result.manifest["mist_frames"]
    assert len(topics["/stats"]) == steps
    assert len(topics["/solids"]) == 1
    water_counts = [len(m.data) // m.point_stride for m in topics["/water"]]
    assert water_counts == at_frames(result, "water_count")
    assert {m.point_stride for m in topics["/water"]} == {33} and {m.point_stride for m in topics["/mist"]} == {16}
    mist_counts = [len(m.data) // m.point_stride for m in topics["/mist"]]
    assert mist_counts == at_frames(result, "mist_count")
    impacts = sum(len(m.data) // m.point_stride for m in topics.get("/events/impacts", []))
    assert impacts == result.stats["totals"]["impacts"]
    assert [m["impacts"] for m in topics["/stats"]] == result.stats["series"]["impacts"]
    records = topics.get("/events/records", [])
    assert sum(r["count"] for r in records if r["kind"] == "split") == result.stats["totals"]["splits"]
    field_names = [f.name for f in topics["/water"][0].fields]
    assert field_names[:8] == ["x", "y", "z", "vx", "vy", "vz", "radius", "state"]
    metadata, attachments = readers.mcap_metadata(path)
    assert metadata["run"]["scene"] == result.manifest["scene"]
    assert attachments["scene.toml"].decode() == scenes.load(SCENES / f"{result.manifest['scene']}.toml").source_text


def test_mcap_point_positions_match_the_rrd(recorded):
    result = recorded["fountain"]
    topics = readers.mcap_messages(result.out_dir / "recording.mcap")
    from pipeline.sinks.mcap import WATER_DTYPE

    last = np.frombuffer(topics["/water"][-1].data, dtype=WATER_DTYPE)
    _, origins = readers.rrd_column(result.out_dir / "recording.rrd", "/world/water", "Arrows3D:origins")
    _, vectors = readers.rrd_column(result.out_dir / "recording.rrd", "/world/water", "Arrows3D:vectors")
    tips = origins[-1].reshape(-1, 3) + vectors[-1].reshape(-1, 3)
    assert np.allclose(np.column_stack([last["x"], last["y"], last["z"]]), tips, atol=1e-5)


def test_mcap_decodes_with_foxglove_s_own_protobuf_classes(recorded):
    """The SDK's schemas are Foxglove's: the compiled foxglove-schemas-protobuf classes (not
    the file's own descriptors) read the same points, log lines and solids."""
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap.reader import make_reader

    result = recorded["obstacle"]
    classes = {"foxglove.PointCloud": PointCloud, "foxglove.Log": Log, "foxglove.SceneUpdate": SceneUpdate}
    seen: dict[str, int] = {}
    with open(result.out_dir / "recording.mcap", "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            if schema.name in classes:
                decoded = classes[schema.name].FromString(message.data)
                seen[channel.topic] = seen.get(channel.topic, 0) + 1
                if schema.name == "foxglove.PointCloud":
                    assert decoded.frame_id == "world" and len(decoded.data) % decoded.point_stride == 0
    assert seen["/water"] == result.manifest["frames"] and seen["/solids"] == 1 and seen["/events/log"] > 0


def test_mcap_carries_the_sound_as_raw_audio_equal_to_the_wav(recorded):
    """/audio/impacts holds impacts.wav as foxglove.RawAudio: 16-bit PCM blocks, stamped with
    their start, that join into the WAV's samples (to the 16-bit step) over its whole length."""
    result = recorded["obstacle"]
    wav, rate = soundfile.read(result.out_dir / "impacts.wav", dtype="float32", always_2d=True)
    blocks = readers.mcap_messages(result.out_dir / "recording.mcap")["/audio/impacts"]
    assert {(b.format, b.sample_rate, b.number_of_channels) for b in blocks} == {("pcm-s16", rate, wav.shape[1])}
    pcm = np.concatenate([np.frombuffer(b.data, dtype="<i2") for b in blocks]).reshape(-1, wav.shape[1])
    assert pcm.shape == wav.shape and np.abs(pcm).max() > 30  # the impacts are audible
    assert np.abs(pcm / 32767.0 - wav).max() <= 0.5 / 32767 + 1e-7
    starts = [b.timestamp.seconds * 10**9 + b.timestamp.nanos for b in blocks]
    lengths = [len(b.data) // (2 * wav.shape[1]) for b in blocks]
    assert starts == [round(n * 1e9 / rate) for n in np.cumsum([0, *lengths[:-1]])]  # contiguous, in order


@pytest.mark.parametrize(("choice", "written"), [("zstd", "zstd"), ("lz4", "lz4"), ("none", "")])
def test_mcap_chunks_are_compressed_as_the_scene_asks(tmp_path, choice, written):
    from mcap.reader import make_reader

    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.1", f'recording.mcap_compression="{choice}"'))
    runner.run(spec, tmp_path, sinks=("mcap",))
    with open(tmp_path / "recording.mcap", "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    assert chunks and {chunk.compression for chunk in chunks} == {written}
    assert readers.check_mcap(tmp_path / "recording.mcap")[0]
    assert len(readers.mcap_messages(tmp_path / "recording.mcap")["/stats"]) == spec.scene.step_count


def foxglove_client(urls: queue.Queue, topic: str, received: dict) -> None:
    """A Foxglove WebSocket client (the `websockets` package): connect to the first address
    put in ``urls``, subscribe to ``topic`` once advertised and keep its first message
    (``received["message"]``: log time ns, payload) and the port; errors go to
    ``received["error"]``. Every wait is bounded."""
    from websockets.sync.client import connect

    try:
        url = urls.get(timeout=300)
        received["port"] = int(url.rsplit(":", 1)[1])
        with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=60) as ws:
            for _ in range(10_000):
                frame = ws.recv(timeout=120)
                if isinstance(frame, str):
                    message = json.loads(frame)
                    chosen = [c for c in message.get("channels", []) if c["topic"] == topic]
                    if message["op"] == "advertise" and chosen:
                        received["channel"] = chosen[0]
                        subscription = {"id": 7, "channelId": chosen[0]["id"]}
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [subscription]}))
                elif frame[0] == 1 and struct.unpack_from("<I", frame, 1)[0] == 7:  # message data, ours
                    received["message"] = (struct.unpack_from("<Q", frame, 5)[0], bytes(frame[13:]))
                    return
    except BaseException as error:
        received["error"] = error


def test_the_live_foxglove_server_serves_the_water_and_closes_its_port(tmp_path):
    """With a FoxgloveServe, the MCAP's channels are served over Foxglove's WebSocket
    protocol while the run goes: a real client subscribes to /water and gets a PointCloud of
    the first frame; when the run has returned, the port refuses connections and no thread
    of the run is left."""
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    from pipeline.sinks.mcap import FoxgloveServe

    urls: queue.Queue = queue.Queue()
    received: dict = {}
    before = set(threading.enumerate())
    client = threading.Thread(target=foxglove_client, args=(urls, "/water", received), daemon=True)
    client.start()
    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.2",))
    served = FoxgloveServe(port=0, wait=300, announce=urls.put)  # the run starts once the client subscribed
    result = runner.run(spec, tmp_path, sinks=("mcap",), foxglove=served)
    client.join(timeout=300)
    assert result.status == "completed" and "error" not in received, received.get("error")
    assert received["channel"]["encoding"] == "protobuf" and received["channel"]["schemaName"] == "foxglove.PointCloud"
    stamp, payload = received["message"]
    cloud = PointCloud.FromString(payload)
    assert cloud.point_stride == 33 and cloud.frame_id == "world" and len(cloud.data) % 33 == 0
    first = readers.mcap_messages(tmp_path / "recording.mcap")["/water"][0]
    assert stamp == first.timestamp.seconds * 10**9 + first.timestamp.nanos and cloud.data == first.data
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", received["port"]), timeout=10).close()
    assert set(threading.enumerate()) <= before


def test_falls_run_foxglove_prints_the_address_and_refuses_what_cannot_serve(tmp_path):
    from pipeline.commands import app

    obstacle, short = str(SCENES / "obstacle.toml"), "duration=0.02"
    done = CliRunner().invoke(
        app,
        [
            "run",
            obstacle,
            "--set",
            short,
            "--sink",
            "mcap",
            "--foxglove",
            "--foxglove-port",
            "0",
            "--out",
            str(tmp_path / "a"),
        ],
    )
    assert done.exit_code == 0, done.output
    assert "ws://127.0.0.1:" in done.output and "completed: obstacle" in done.output
    with socket.socket() as taken:  # a port something listens on already
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases = [
            (["--sink", "audio", "--foxglove"], "keep the mcap sink"),
            (["--foxglove-wait", "5"], "--foxglove-wait needs --foxglove"),
            (["--foxglove", "--bind", "localhost"], "--bind: expected an IP address"),
            (["--foxglove", "--foxglove-port", str(port)], f"--foxglove-port {port}: cannot listen"),
        ]
        for extra, message in cases:
            done = CliRunner().invoke(app, ["run", obstacle, "--set", short, "--out", str(tmp_path / "b"), *extra])
            assert done.exit_code == 2 and message in done.output, (extra, done.output)
            assert len(done.output.strip().splitlines()) == 1
    assert not (tmp_path / "b").exists()


def test_mcap_converts_to_a_verifying_rrd_with_points_and_logs(recorded, tmp_path):
    result = recorded["obstacle"]
    converted = tmp_path / "converted.rrd"
    ok, output = readers.convert_mcap(result.out_dir / "recording.mcap", converted)
    assert ok, output
    summary = readers.rrd_summary(converted)
    assert "Points3D:positions" in summary["/water"]["components"]
    assert summary["/water"]["instances"]["Points3D:positions"] == at_frames(result, "water_count")
    assert "TextLog:text" in summary["/events/log"]["components"]
    # What the README says Rerun's importer does not draw: solids and statistics stay raw
    # messages (if a new Rerun draws them, say so in the README).
    assert not any(name.startswith(("Mesh3D", "Boxes3D")) for name in summary["/solids"]["components"])
    assert not any(name.startswith("Scalars") for name in summary["/stats"]["components"])


def test_wav_has_the_run_length_and_sounds_exactly_when_drops_strike(result):
    audio, rate = soundfile.read(result.out_dir / "impacts.wav", always_2d=True)
    info = soundfile.info(result.out_dir / "impacts.wav")
    assert info.subtype == "FLOAT" and rate == 48_000 and audio.shape[1] == 2
    assert len(audio) == round(result.manifest["duration"] * rate)
    assert np.abs(audio).max() <= 1.0
    impacts = result.stats["totals"]["impacts"]
    assert (np.abs(audio).max() > 1e-4) == (impacts > 0)
    if impacts:
        # Silent before the first impact, sound in the 50 ms after it.
        first = next(t for t, n in zip(result.stats["series"]["time"], result.stats["series"]["impacts"]) if n) - 0.004
        start = int(first * rate)
        assert np.abs(audio[: max(start - 10, 0)]).max(initial=0) < 1e-6
        assert np.abs(audio[start : start + rate // 20]).max() > 1e-3


def test_stats_json_totals_match_the_steps(result):
    stats = json.loads((result.out_dir / "stats.json").read_text())
    assert stats["steps"] == result.manifest["steps"]
    for name in sim.COUNT_NAMES:
        assert stats["totals"][name] == sum(stats["series"][name])
    assert abs(stats["mass_ledger"]["error"]) < 1e-12 * max(stats["mass_ledger"]["emitted"], 1e-30)


def test_event_counts_do_not_depend_on_the_sinks(tmp_path, recorded):
    spec = scenes.load(SCENES / "obstacle.toml", (f"duration={BRIEF['obstacle']}",))
    bare = runner.run(spec, tmp_path / "bare", sinks=())
    assert sorted(p.name for p in (tmp_path / "bare").iterdir()) == ["manifest.json", "stats.json"]
    assert bare.stats["totals"] == recorded["obstacle"].stats["totals"]
    assert bare.stats["series"]["water_count"] == recorded["obstacle"].stats["series"]["water_count"]


def test_recording_at_a_frame_rate_keeps_events_and_statistics_per_step(tmp_path):
    # fountain: dt = 4 ms; 50 frames/s is a frame every 5 steps (steps 0, 4, 9, ..., and the last).
    spec = scenes.load(SCENES / "fountain.toml", ("duration=0.2", "recording.fps=50", "recording.mist_fps=50"))
    result = runner.run(spec, tmp_path, sinks=("rerun", "mcap"))
    steps = result.manifest["steps"]
    expected = [0, *range(4, steps, 5), steps - 1]
    assert sorted(set(expected)) == list(np.flatnonzero(frames.frame_steps(steps, spec.scene.dt, 50.0)))
    rrd_steps, _ = readers.rrd_column(tmp_path / "recording.rrd", "/world/water", "Arrows3D:vectors")
    assert list(rrd_steps) == sorted(set(expected))
    topics = readers.mcap_messages(tmp_path / "recording.mcap")
    assert len(topics["/water"]) == len(topics["/mist"]) == len(set(expected)) and len(topics["/stats"]) == steps
    every = scenes.load(SCENES / "fountain.toml", ("duration=0.2", "recording.fps=1000", "recording.mist_fps=1000"))
    runner.run(every, tmp_path / "every", sinks=("rerun",))  # fps >= 1/dt: every step
    summary = readers.rrd_summary(tmp_path / "every" / "recording.rrd")
    assert summary["/world/water"]["rows"] == summary["/world/mist"]["rows"] == steps


def test_a_subset_of_particles_is_recorded_by_id(tmp_path):
    # stride 3 keeps the ids divisible by 3; fraction 0.5 about half of those; a region only
    # drops above z = 1 m. The MCAP and the .rrd show the same drops.
    subset = ("duration=0.4", "recording.fps=1000", "recording.stride=3", "recording.fraction=0.5")
    region = ("recording.region_min=[-10, -10, 1.0]",)
    full = runner.run(scenes.load(SCENES / "fountain.toml", ("duration=0.4", "recording.fps=1000")), tmp_path / "a")
    part = runner.run(scenes.load(SCENES / "fountain.toml", subset + region), tmp_path / "b")
    assert part.stats["totals"] == full.stats["totals"]  # recording never changes the simulation
    whole = readers.mcap_messages(tmp_path / "a" / "recording.mcap")["/water"]
    shown = readers.mcap_messages(tmp_path / "b" / "recording.mcap")["/water"]
    from pipeline.sinks.mcap import WATER_DTYPE

    total = kept = 0
    for all_drops, some in zip(whole, shown):
        a = np.frombuffer(all_drops.data, dtype=WATER_DTYPE)
        b = np.frombuffer(some.data, dtype=WATER_DTYPE)
        total += len(a)
        kept += len(b)
        assert np.all(b["z"] >= 1.0)
        assert set(map(tuple, np.column_stack([b["x"], b["y"], b["z"]]).tolist())) <= set(
            map(tuple, np.column_stack([a["x"], a["y"], a["z"]]).tolist())
        )
    assert 0 < kept < total / 6
    _, vectors = readers.rrd_column(tmp_path / "b" / "recording.rrd", "/world/water", "Arrows3D:vectors")
    assert [len(v) // 3 for v in vectors] == [len(m.data) // m.point_stride for m in shown]


def test_streak_arrows_join_one_frame_to_the_next(tmp_path):
    # arrows = "frame": each arrow runs from the drop's position at the previous frame, so its
    # tail is that frame's head for every drop seen in both (all but the newly born).
    spec = scenes.load(
        SCENES / "fountain.toml",
        ("duration=0.4", "recording.fps=25", 'recording.arrows="frame"', "collision.enabled=false"),
    )
    runner.run(spec, tmp_path, sinks=("rerun",))
    _, origins = readers.rrd_column(tmp_path / "recording.rrd", "/world/water", "Arrows3D:origins")
    _, vectors = readers.rrd_column(tmp_path / "recording.rrd", "/world/water", "Arrows3D:vectors")
    heads = [
        set(map(tuple, np.round(o.reshape(-1, 3) + v.reshape(-1, 3), 4).tolist())) for o, v in zip(origins, vectors)
    ]
    tails = [set(map(tuple, np.round(o.reshape(-1, 3), 4).tolist())) for o in origins]
    joined = [len(tails[k] & heads[k - 1]) / max(len(heads[k - 1]), 1) for k in range(2, len(heads))]
    assert min(joined) > 0.9
    lengths = np.linalg.norm(vectors[-1].reshape(-1, 3), axis=1)
    assert np.median(lengths) > 5 * 4.0 * 0.004  # spans ~10 steps of a drop at > 4 m/s


def test_same_inputs_give_the_same_recording_id_and_counts(tmp_path):
    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.2",))
    first = runner.run(spec, tmp_path / "a", sinks=("rerun",))
    second = runner.run(spec, tmp_path / "b", sinks=("rerun",))
    assert first.manifest["recording_id"] == second.manifest["recording_id"]
    assert first.stats["totals"] == second.stats["totals"]
    other = runner.run(spec, tmp_path / "c", sinks=("rerun",), seed=99)
    assert other.manifest["recording_id"] != first.manifest["recording_id"]


class InterruptAt:
    """A sink that presses Ctrl-C at a given step."""

    name = "interrupt"

    def __init__(self, step: int, error: type[BaseException] = KeyboardInterrupt):
        self.step, self.error = step, error

    def open(self, context):
        pass

    def write(self, frame):
        if frame.index == self.step:
            raise self.error("stop here")

    def close(self, status):
        pass


def test_interrupted_run_keeps_readable_partial_files_and_says_so(tmp_path):
    spec = scenes.load(SCENES / "obstacle.toml")
    result = runner.run(spec, tmp_path, extra_sinks=[InterruptAt(59)])  # after 60 steps
    assert result.status == "interrupted"
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["steps_done"] == 60
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [
        "impacts.wav.partial",
        "manifest.json",
        "recording.mcap.partial",
        "recording.rrd.partial",
        "stats.json.partial",
    ]
    assert readers.verify_rrd(tmp_path / "recording.rrd.partial")[0]
    frames_done = int(
        np.count_nonzero(frames.frame_steps(spec.scene.step_count, spec.scene.dt, spec.recording.fps)[:60])
    )
    assert readers.rrd_summary(tmp_path / "recording.rrd.partial")["/world/water"]["rows"] == frames_done
    assert readers.check_mcap(tmp_path / "recording.mcap.partial")[0]
    assert len(readers.mcap_messages(tmp_path / "recording.mcap.partial")["/water"]) == frames_done
    assert len(readers.mcap_messages(tmp_path / "recording.mcap.partial")["/stats"]) == 60
    audio, rate = soundfile.read(tmp_path / "impacts.wav.partial")
    assert len(audio) == round(60 * spec.scene.dt * rate)


def test_failed_run_is_marked_failed(tmp_path):
    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.2",))
    result = runner.run(spec, tmp_path, extra_sinks=[InterruptAt(10, RuntimeError)])
    assert result.status == "failed" and "RuntimeError: stop here" in result.error
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["status"] == "failed" and "traceback" in manifest
    assert not (tmp_path / "recording.rrd").exists() and (tmp_path / "recording.rrd.partial").exists()


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_ctrl_c_on_the_cli_and_a_hard_kill_leave_readable_partials(tmp_path, processes):
    env = dict(os.environ, RERUN_STRICT="1")
    command = [sys.executable, "-m", "pipeline.cli", "run", str(SCENES / "horseshoe.toml")]

    def start(out):
        # A shell's background job inherits SIGINT ignored; a person's Ctrl-C is never ignored.
        return processes(
            [*command, "--out", str(out)],
            cwd=ROOT,
            env=env,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )

    def wait_for_steps(out, process):
        def going() -> bool:
            rrd = out / "recording.rrd.partial"
            return (out / "recording.mcap.partial").exists() and rrd.exists() and rrd.stat().st_size > 2_000_000

        wait_for(going, "2 MB of recording", process=process)

    interrupted = tmp_path / "interrupted"
    process = start(interrupted)
    wait_for_steps(interrupted, process)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    manifest = json.loads((interrupted / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["steps_done"] > 0
    assert readers.verify_rrd(interrupted / "recording.rrd.partial")[0]
    assert readers.check_mcap(interrupted / "recording.mcap.partial")[0]

    killed = tmp_path / "killed"
    process = start(killed)
    wait_for_steps(killed, process)
    process.kill()
    process.communicate(timeout=60)
    assert json.loads((killed / "manifest.json").read_text())["status"] == "running"  # never looks complete
    rows = readers.rrd_summary(killed / "recording.rrd.partial")["/world/water"]["rows"]
    assert rows > 0 and readers.verify_rrd(killed / "recording.rrd.partial", footer=False)[0]
    water = readers.mcap_messages(killed / "recording.mcap.partial", recover=True)["/water"]
    assert len(water) > 0
    assert readers.check_mcap(killed / "recording.mcap.partial", recover=True)[0]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # what a cut file is
def test_a_recording_cut_off_inside_a_message_reads_up_to_its_last_whole_one(recorded, tmp_path):
    """A hard kill stops the SDK's buffered writer anywhere, inside a message too. Rerun's
    viewer and ``rrd verify`` read such a file up to the cut; ``rerun.chunk.RrdReader`` refuses
    it, so falls' readers read its whole messages: what a copy cut at the last message's end
    holds, which the reader itself accepts."""
    from rerun.chunk import RrdReader

    source = recorded["fountain"].out_dir / "recording.rrd"
    data = source.read_bytes()
    assert readers.rrd_whole_length(source) is None  # a closed recording ends whole
    cut = tmp_path / "cut.rrd.partial"
    cut.write_bytes(data[: len(data) // 2])
    whole = readers.rrd_whole_length(cut)
    assert whole is not None and readers.RRD_STREAM_HEADER < whole < len(data) // 2
    at_boundary = tmp_path / "boundary.rrd"
    at_boundary.write_bytes(data[:whole])
    assert readers.rrd_whole_length(at_boundary) is None
    direct = sum(
        chunk.num_rows for chunk in RrdReader(str(at_boundary)).stream() if chunk.entity_path == "/world/water"
    )
    with pytest.raises(RuntimeError):
        list(RrdReader(str(cut)).stream())
    summary = readers.rrd_summary(cut)
    assert summary == readers.rrd_summary(at_boundary) and 0 < summary["/world/water"]["rows"] == direct
    assert summary["/world/water"]["rows"] < readers.rrd_summary(source)["/world/water"]["rows"]
    assert readers.verify_rrd(cut, footer=False)[0]
    for inside_a_header in (whole + 1, whole + readers.RRD_MESSAGE_HEADER.size - 1):
        cut.write_bytes(data[:inside_a_header])
        assert readers.rrd_whole_length(cut) == whole
    keys, _ = readers.rrd_column(cut, "/world/water", "Arrows3D:origins")
    assert len(keys) == direct


# --- audio synthesis ---------------------------------------------------------------------------


def _synth(times, energies, radii, pans, duration=1.0, seed=0):
    return synthesize(
        np.asarray(times, float),
        np.asarray(energies, float),
        np.asarray(radii, float),
        np.asarray(pans, float),
        duration=duration,
        sample_rate=48_000,
        burst_duration=0.012,
        loudness_exponent=0.5,
        gain=1.0,
        rng=np.random.default_rng(seed),
    )


class Listener:
    """A sink that embeds the run's sound, as the Rerun sink (an AssetAudio) and the MCAP sink
    (Foxglove RawAudio) do: it keeps what the runner hands it, and whether it had closed by then."""

    name = "listener"
    draws = False
    embeds_audio = True

    def open(self, context):
        self.heard, self.closed = [], False

    def write(self, frame):
        pass

    def embed_audio(self, sound):
        self.heard.append((sound, self.closed))

    def close(self, status):
        self.closed = True


def test_the_runner_hands_the_finished_sound_to_every_sink_that_embeds_it(tmp_path):
    import io

    spec = scenes.load(SCENES / "obstacle.toml", (f"duration={BRIEF['obstacle']}",))
    listener = Listener()
    runner.run(spec, tmp_path / "heard", sinks=("rerun", "audio"), extra_sinks=[listener])
    ((sound, closed),) = listener.heard  # once, before the sink closed
    assert not closed
    wav, rate = soundfile.read(tmp_path / "heard" / "impacts.wav", dtype="float32", always_2d=True)
    assert rate == sound.sample_rate == 48_000 and np.abs(wav).max() > 1e-3
    assert np.array_equal(sound.samples, wav) and sound.duration == pytest.approx(BRIEF["obstacle"])
    # The .rrd embeds the same sound (not a file read back: the same samples, encoded).
    _, blobs = readers.rrd_column(tmp_path / "heard" / "recording.rrd", "/audio/impacts", "AssetAudio:blob")
    embedded, embedded_rate = soundfile.read(io.BytesIO(blobs[0].tobytes()), dtype="float32", always_2d=True)
    assert embedded_rate == rate and np.array_equal(embedded, wav)
    # No audio sink, no sound: nothing is handed over, nothing embedded.
    deaf = Listener()
    runner.run(spec, tmp_path / "deaf", sinks=("rerun",), extra_sinks=[deaf])
    assert deaf.heard == [] and "/audio/impacts" not in readers.rrd_summary(tmp_path / "deaf" / "recording.rrd")


class Refusing(Listener):
    """A listener that cannot take the sound."""

    name = "refusing"

    def embed_audio(self, sound):
        raise ValueError("no room for the sound")


def test_a_sink_that_cannot_embed_the_sound_is_still_closed_and_fails_the_run(tmp_path):
    # Once, the MCAP sink's embedding raised (a run stopped before its first step: a sound of no
    # samples), and the runner skipped that sink's close: its file stayed open.
    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.02",))
    refusing = Refusing()
    result = runner.run(spec, tmp_path, sinks=("audio",), extra_sinks=[refusing])
    assert refusing.closed
    assert result.status == "failed" and result.error == "closing refusing: ValueError: no room for the sound"


def test_a_silent_scene_gives_a_silent_valid_file(tmp_path):
    spec = scenes.load(SCENES / "veil.toml", ("duration=0.1",))  # the water has not landed yet
    result = runner.run(spec, tmp_path, sinks=("audio",))
    audio, rate = soundfile.read(tmp_path / "impacts.wav")
    assert result.stats["totals"]["impacts"] == 0
    assert audio.shape == (round(0.1 * rate), 2) and not audio.any()


def test_bursts_land_at_their_time_pan_by_position_and_grow_with_energy():
    audio = _synth([0.25, 0.75], [1e-3, 1e-3], [1e-3, 1e-3], [0.0, 1.0])
    left_burst, right_burst = audio[12_000:13_000], audio[36_000:37_000]
    assert np.abs(audio[:11_900]).max() < 1e-9  # FFT round-off only
    assert np.abs(left_burst[:, 0]).max() > 10 * np.abs(left_burst[:, 1]).max()
    assert np.abs(right_burst[:, 1]).max() > 10 * np.abs(right_burst[:, 0]).max()
    quiet, loud = (np.abs(_synth([0.5], [e], [1e-3], [0.5], seed=3)).max() for e in (1e-5, 1e-3))
    assert loud == pytest.approx(10 * quiet, rel=1e-6)  # amplitude ~ energy^0.5


def test_bursts_are_band_shaped_by_drop_size():
    def centroid(radius):
        mono = _synth([0.1], [1e-3], [radius], [0.5]).sum(axis=1)
        spectrum = np.abs(np.fft.rfft(mono))
        freqs = np.fft.rfftfreq(len(mono), 1 / 48_000)
        return (spectrum * freqs).sum() / spectrum.sum()

    assert centroid(0.5e-3) > 2 * centroid(3e-3)  # small drops ring higher (Minnaert)


def _response(sections, frequency, sample_rate):
    """|H(e^{i w})| of a cascade of second-order sections at ``frequency`` Hz."""
    z = np.exp(-2j * np.pi * np.asarray(frequency) / sample_rate)  # z^-1
    h = np.ones_like(z)
    for b0, b1, b2, _, a1, a2 in sections:
        h *= (b0 + b1 * z + b2 * z * z) / (1.0 + a1 * z + a2 * z * z)
    return np.abs(h)


@pytest.mark.parametrize(
    ("center", "rate"), [(250.0, 48_000), (2000.0, 48_000), (11_313.7, 48_000), (11_313.7, 44_100)]
)
def test_the_burst_band_pass_is_butterworth_and_filters_as_scipy_does(rng, center, rate):
    """The band's edges are its -3 dB points, exactly (Butterworth, pre-warped for the
    bilinear transform), the response is 1 at the band's (warped) centre and falls as
    1 / f^2 an octave outside; it is scipy.signal's design (at 48 kHz its very sections) and
    filters as its sosfilt does."""
    from scipy import signal

    low, high = center / 2**0.25, min(center * 2**0.25, 0.95 * rate / 2)
    sections = audio.butterworth_band(low, high, rate)
    assert _response(sections, [low, high], rate) == pytest.approx(2**-0.5, rel=1e-9)
    peak = rate / np.pi * np.arctan(np.sqrt(np.tan(np.pi * low / rate) * np.tan(np.pi * high / rate)))
    assert _response(sections, peak, rate) == pytest.approx(1.0, rel=1e-9)
    if 8 * high < rate / 8:  # well below Nyquist: the analogue skirts, a 4th-order band-pass's 1/f^2
        far, farther = _response(sections, [4 * high, 8 * high], rate)
        assert farther / far == pytest.approx(0.25, rel=0.1)
    reference = signal.butter(2, [low, high], btype="bandpass", fs=rate, output="sos")
    if rate == 48_000:
        assert np.allclose(sections, reference, rtol=1e-12, atol=1e-15)
    noise = rng.standard_normal((3, 700))
    filtered = audio.filter_sections(np.repeat(sections[None], 3, axis=0), noise)
    assert np.allclose(filtered, signal.sosfilt(reference, noise), rtol=0, atol=1e-12)


@pytest.mark.parametrize("rate", [8_000, 16_000, 22_050, 48_000, 192_000])
def test_every_burst_band_is_a_stable_filter_below_nyquist_at_any_sample_rate(rate):
    """Only the bands that start below 95 % of Nyquist are made (an 8 kHz sound has the
    lowest nine), each a band-pass with its poles inside the unit circle, so every
    template is a decaying burst; a sound at that rate is finite and within its peak."""
    centers = audio.band_centers(rate)
    assert len(centers) == (9 if rate == 8_000 else 11 if rate == 16_000 else 12)
    for low, high in zip(*audio.band_edges(centers, rate)):
        assert 0 < low < high < rate / 2
        sections = audio.butterworth_band(low, high, rate)
        for _, _, _, _, a1, a2 in sections:
            assert np.abs(np.roots([1.0, a1, a2])).max() < 1.0
    sound = synthesize(
        np.array([0.1, 0.2]), np.full(2, 1e-3), np.array([2e-4, 3e-3]), np.full(2, 0.5),
        duration=0.5, sample_rate=rate, burst_duration=0.012, loudness_exponent=0.5, gain=1.0,
        rng=np.random.default_rng(0),
    )  # fmt: skip
    assert np.isfinite(sound).all() and 0 < np.abs(sound).max() <= PEAK


def test_impact_sound_is_the_scipy_signal_synthesis_it_replaced():
    """The bursts as they were made with scipy.signal (butter, sosfilt per variant,
    oaconvolve per band, variant and channel), from the same draws, to float32 rounding."""
    from scipy import signal

    rate, burst, n = 48_000, 0.012, 3000
    draws = np.random.default_rng(1)
    times, energies = draws.uniform(0, 1.5, n), draws.uniform(1e-6, 1e-2, n)
    radii, pans = draws.uniform(2e-4, 3e-3, n), draws.random(n)
    rng = np.random.default_rng(7)
    length = round(burst * rate)
    t = np.arange(length) / rate
    envelope = np.minimum(1.0, t / 0.001) * np.exp(-t / (burst / 4.0))
    templates = np.empty((len(audio.BAND_CENTERS), audio.VARIANTS, length))
    for b, center in enumerate(audio.BAND_CENTERS):
        sos = signal.butter(
            2, [center / 2**0.25, min(center * 2**0.25, 0.95 * rate / 2)], "bandpass", fs=rate, output="sos"
        )
        for v in range(audio.VARIANTS):
            one = signal.sosfilt(sos, rng.standard_normal(length)) * envelope
            templates[b, v] = one / np.abs(one).max()
    samples = round(2.0 * rate)
    where = np.clip(np.rint(times * rate).astype(np.int64), 0, samples - 1)
    amplitude = 0.1 * (energies / audio.REFERENCE_ENERGY) ** 0.5
    band = np.abs(np.log(audio.minnaert_frequency(radii))[:, None] - np.log(audio.BAND_CENTERS)).argmin(axis=1)
    variant = rng.integers(0, audio.VARIANTS, n)
    pan = pans * (np.pi / 2)
    gains = np.stack([np.cos(pan), np.sin(pan)], axis=1) * amplitude[:, None]
    expected = np.zeros((samples, 2))
    for b in np.unique(band):
        for v in range(audio.VARIANTS):
            chosen = (band == b) & (variant == v)
            for channel in range(2):
                train = np.bincount(where[chosen], weights=gains[chosen, channel], minlength=samples)
                expected[:, channel] += signal.oaconvolve(train, templates[b, v])[:samples]
    expected *= min(1.0, PEAK / np.abs(expected).max())
    sound = synthesize(
        times, energies, radii, pans, duration=2.0, sample_rate=rate, burst_duration=burst,
        loudness_exponent=0.5, gain=1.0, rng=np.random.default_rng(7),
    )  # fmt: skip
    assert np.abs(sound - expected).max() < 1e-7 and np.abs(expected).max() > 0.1


def test_bursts_add_as_their_templates_stamped_at_each_impact(rng, monkeypatch):
    """The blockwise FFT convolution equals adding each template, scaled per channel, at its
    impact's sample, across block boundaries and up to the end of the sound."""
    monkeypatch.setattr(audio, "BLOCK", 1000)
    samples, length = 4321, 150
    templates = rng.standard_normal((5, length))
    where = np.r_[rng.integers(0, samples, 300), [0, 999, 1000, 1999, samples - 1]]
    which = rng.integers(0, 5, len(where))
    gains = rng.uniform(-1, 1, (len(where), 2))
    out = np.zeros((samples, 2))
    audio.add_bursts(out, where, which, gains, templates)
    expected = np.zeros((samples + length, 2))
    for at, t, g in zip(where, which, gains):
        expected[at : at + length] += templates[t][:, None] * g[None, :]
    assert np.allclose(out, expected[:samples], rtol=0, atol=1e-12)


def test_many_simultaneous_impacts_never_clip_and_synthesis_is_deterministic():
    rng = np.random.default_rng(0)
    n = 20_000
    args = (np.full(n, 0.5) + rng.normal(0, 1e-3, n), np.full(n, 1e-2), rng.uniform(5e-4, 3e-3, n), rng.random(n))
    audio = _synth(*args)
    assert np.abs(audio).max() == pytest.approx(PEAK, rel=1e-5)
    assert np.array_equal(audio, _synth(*args))
    assert not np.array_equal(audio, _synth(*args, seed=1))


def test_preview_shows_the_set_up_without_simulating(tmp_path):
    # `falls preview` writes the solids, bounds, each emitter's sample launches and the
    # winds, and no particles: a drag-free path starts at its launch point and bends by
    # exactly g t^2 / 2; the wind arrows change with the gusts over the run.
    from typer.testing import CliRunner

    from pipeline import preview
    from pipeline.commands import app

    out = tmp_path / "aim.rrd"
    scene = SCENES / "horseshoe.toml"
    done = CliRunner().invoke(app, ["preview", str(scene), "--no-view", "--out", str(out)])
    assert done.exit_code == 0, done.output
    assert readers.verify_rrd(out)[0] and not (tmp_path / "aim.rrd.partial").exists()
    summary = readers.rrd_summary(out)
    spec = scenes.load(scene).scene
    assert {f"/world/solids/{solid.name}" for solid in spec.solids} <= set(summary)
    assert "/world/water" not in summary and "/world/mist" not in summary
    starts = readers.rrd_static(out, "/world/emitters/0_lip/starts", "Points3D:positions").reshape(-1, 3)
    assert len(starts) == preview.LAUNCHES
    launch = readers.rrd_static(out, "/world/emitters/0_lip/launch", "Arrows3D:vectors").reshape(-1, 3)
    strips = readers.rrd_static(out, "/world/emitters/0_lip/paths", "LineStrips3D:strips").reshape(-1, 3)
    t = np.linspace(0.0, preview.PATH_TIME, 61)[:5, None]  # the first path's first points
    drag_free = starts[0] + launch[0] / preview.ARROW_TIME * t + 0.5 * np.array(spec.physics.gravity) * t**2
    assert np.allclose(strips[:5], drag_free, atol=1e-4)  # float32 in the file
    times, arrows = readers.rrd_column(out, "/world/winds", "Arrows3D:vectors", index="sim_time")
    assert len(times) > 10 and len({float(np.abs(a).sum()) for a in arrows}) > 1  # gusts change the air
    box = readers.rrd_static(out, "/world/bounds", "Boxes3D:half_sizes")
    assert np.all(box > 0)


def test_a_mechanisms_new_count_reaches_stats_the_check_and_the_plots(tmp_path, monkeypatch):
    """A mechanism declares a count and reports it; nothing else is edited: ``stats.json``
    totals it, ``falls check`` compares it, and the recording plots it in its group."""
    from pipeline import regress, runner, scenes
    from sim import events, removal

    monkeypatch.setitem(
        events.STATISTICS, "probe_count", events.Statistic("probe_count", events.Kind.COUNT, "a probe", "probe")
    )
    remove = removal.remove

    def probing(model, state, paths):  # the removal, reporting one probe a step
        counts, masses = remove(model, state, paths)
        return counts | {"probe_count": 1}, masses

    monkeypatch.setattr(removal, "remove", probing)
    run_spec = scenes.load(SCENES / "fountain.toml", ("duration=0.04",))
    result = runner.run(run_spec, tmp_path / "run", sinks=("rerun",))
    stats = json.loads((tmp_path / "run" / "stats.json").read_text())
    steps = run_spec.scene.step_count
    assert stats["totals"]["probe_count"] == steps and stats["series"]["probe_count"] == [1.0] * steps
    assert regress.measurements(stats)["probe_count"] == steps
    entities = {chunk.entity_path for chunk in rr.chunk.RrdReader(str(result.out_dir / "recording.rrd")).stream()}
    assert "/metrics/probe/probe_count" in entities
