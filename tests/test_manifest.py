"""The run folder's manifest.json: one type writes and reads it (pipeline.manifest)."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest
from conftest import SCENES

from pipeline import runner, scenes
from pipeline.manifest import Manifest, ManifestError, RunStatus

STARTED = Manifest(
    status="running",
    scene="fountain",
    description="four jets",
    scene_file="scenes/fountain.toml",
    scene_sha256="ab" * 32,
    seed=7,
    overrides=["duration=0.2"],
    run_id="run",
    steps=50,
    dt=0.004,
    duration=0.2,
    sinks=["audio"],
    versions={"falls": "0.1.0"},
    command=["falls", "run"],
    started="2026-01-01T00:00:00+00:00",
)
FINISHED = dataclasses.replace(
    STARTED,
    status="completed",
    steps_done=50,
    wall_time=1.5,
    finished="2026-01-01T00:00:02+00:00",
    files={"impacts.wav": "impacts.wav"},
    totals={"impacts": 3},
)


def test_a_manifest_reads_back_as_written(tmp_path):
    for manifest in (STARTED, FINISHED):
        manifest.write(tmp_path / "manifest.json")
        assert Manifest.of_run(tmp_path) == manifest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]  # no temporary left behind
    # A new file's permissions are the umask's, as for every other file of the run.
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "manifest.json").stat().st_mode & 0o777 == 0o666 & ~umask


def test_its_json_keys_are_those_runs_have_always_had(tmp_path):
    # A running manifest has no outcome; a finished one says "none" as null for error and signal.
    started = STARTED.to_json()
    assert started["status"] == "running" and started["overrides"] == ["duration=0.2"]
    assert not {"error", "signal", "steps_done", "finished"} & set(started)
    finished = FINISHED.to_json()
    assert finished["error"] is None and finished["signal"] is None and "traceback" not in finished
    # Read access by key, as the RunResult's manifest has always offered.
    assert FINISHED["steps_done"] == 50 and FINISHED.get("signal") is None and "traceback" not in FINISHED
    assert FINISHED.status is RunStatus.COMPLETED and FINISHED.status == "completed"


def test_a_real_run_writes_it_and_every_command_reads_it(tmp_path):
    spec = scenes.load(SCENES / "fountain.toml", ("duration=0.02",))
    result = runner.run(spec, tmp_path, sinks=("audio",))
    written = json.loads((tmp_path / "manifest.json").read_text())
    assert list(written) == [
        "status", "scene", "description", "scene_file", "scene_sha256", "seed", "overrides", "run_id",
        "recording_id", "steps", "dt", "duration", "sinks", "recording_fps", "recording_mist_fps", "frames",
        "mist_frames", "recording_bytes_at_most", "threads", "versions", "command", "started", "error",
        "steps_done", "frames_done", "simulated_time", "wall_time", "particle_steps_per_second", "finished",
        "signal", "files", "totals",
    ]  # fmt: skip
    assert Manifest.of_run(tmp_path) == result.manifest
    assert result.manifest.files == {"stats.json": "stats.json", "impacts.wav": "impacts.wav"}


def test_a_manifest_of_an_earlier_falls_reads_with_defaults(tmp_path):
    # Only the keys every version wrote, and one this version does not know (left alone).
    old = {"status": "completed", "scene": "veil", "seed": 9, "scene_file": "veil.toml", "scene_sha256": "0"}
    (tmp_path / "manifest.json").write_text(json.dumps(old | {"every": 4}))
    manifest = Manifest.of_run(tmp_path)
    assert manifest.seed == 9 and manifest.overrides == () and manifest.steps_done is None and manifest.files is None


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("[1]", "damaged (a list, not an object)"),
        ("{", "damaged (JSONDecodeError"),
        ('{"status": "running"}', "damaged (no scene, scene_file, scene_sha256, seed)"),
        ({"seed": -1}, "seed must be an integer >= 0, got -1"),
        ({"seed": True}, "seed must be an integer >= 0, got True"),
        ({"status": "done"}, "status must be one of running, completed, interrupted, failed, got 'done'"),
        ({"scene": "../x"}, "scene must be a scene name"),
        ({"overrides": None}, "overrides must be a list of strings, got None"),
        ({"steps": "50"}, "steps must be a number"),
        ({"files": {"stats.json": "../../elsewhere"}}, "files must be an object of file names in the run folder"),
        ({"totals": {"impacts": "many"}}, "totals must be an object of numbers"),
    ],
)
def test_a_damaged_manifest_is_one_error_naming_the_file_and_field(tmp_path, damage, message):
    # A text is the whole file; a dict changes fields of a valid manifest.
    path = tmp_path / "manifest.json"
    path.write_text(damage if isinstance(damage, str) else json.dumps(FINISHED.to_json() | damage))
    with pytest.raises(ManifestError) as caught:
        Manifest.read(path)
    assert str(caught.value).startswith(f"{path}: ") and message in str(caught.value)


def test_a_folder_without_one_is_not_a_run_folder(tmp_path):
    with pytest.raises(ManifestError, match="not a run folder"):
        Manifest.of_run(tmp_path)
    (tmp_path / "manifest.json").mkdir()
    with pytest.raises(ManifestError, match="is a folder, not a file"):
        Manifest.of_run(tmp_path)
