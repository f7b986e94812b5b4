"""Hostile and careless input: one line and exit code 2, no traceback, no hang, nothing
written outside the folder the user chose (first part of the hardening issue)."""

from __future__ import annotations

import os
import threading

import pytest
from conftest import SCENES, one_line_error
from typer.testing import CliRunner

from pipeline import scenes
from pipeline.commands import app

runner = CliRunner()
FOUNTAIN = (SCENES / "fountain.toml").read_text()


@pytest.mark.parametrize("name", ["../../escape", "/tmp/abs", "a b", "x\\u0000y", "", ".hidden", "a" * 65])
def test_a_scene_name_that_cannot_name_files_is_refused_and_nothing_is_written(tmp_path, name, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = tmp_path / "work" / "scene.toml"
    scene.parent.mkdir()
    scene.write_text(FOUNTAIN.replace('name = "fountain"', f'name = "{name}"', 1))
    before = sorted(p for p in tmp_path.rglob("*"))
    for command in (["run", str(scene)], ["baseline", str(scene), "--baseline", str(tmp_path / "b")]):
        line = one_line_error(runner.invoke(app, command))
        assert ": name:" in line and "cannot name files" in line
    assert sorted(p for p in tmp_path.rglob("*")) == before


def test_a_fifo_a_device_and_an_oversized_file_are_refused_before_reading(tmp_path, monkeypatch):
    fifo = tmp_path / "scene.toml"
    os.mkfifo(fifo)
    outcome = {}
    worker = threading.Thread(target=lambda: outcome.update(result=runner.invoke(app, ["scenes", str(tmp_path)])))
    worker.start()
    worker.join(timeout=120)  # a bound on a hang, not a wait for the work
    assert not worker.is_alive(), "reading a FIFO hung"
    with pytest.raises(scenes.SceneError, match="not a regular file"):
        scenes.load(fifo)
    with pytest.raises(scenes.SceneError, match="not a regular file"):
        scenes.load("/dev/zero")
    big = tmp_path / "big.toml"
    big.write_text(FOUNTAIN + "# " + "x" * 2000 + "\n")
    monkeypatch.setattr(scenes, "MAX_SCENE_BYTES", 1000)
    with pytest.raises(scenes.SceneError, match="at most 1000"):
        scenes.load(big)


@pytest.mark.parametrize(
    "text",
    ["x = " + "[" * 1000 + "]" * 1000, "x = " + "{a = " * 1000 + "1" + "}" * 1000, "a" + ".a" * 10_000 + " = 1"],
    ids=["arrays", "inline-tables", "dotted-keys"],
)
def test_deeply_nested_toml_is_one_line(tmp_path, text):
    scene = tmp_path / "deep.toml"
    scene.write_text(text)
    line = one_line_error(runner.invoke(app, ["run", str(scene), "--out", str(tmp_path / "out")]))
    assert str(scene) in line and ("nested too deeply" in line or "not valid TOML" in line)


BASELINE = (
    b'{"scene": "fountain", "scene_sha256": "x", "duration": %s, "platform": {}, "seeds": %s, "runs": {},'
    b' "aggregate": {}}'
)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b'{"scene": "fountain", "seeds": [7', "damaged baseline (JSONDecodeError"),
        (b"", "damaged baseline (JSONDecodeError"),
        (b"\x00\xff\xfe\x80", "damaged baseline (UnicodeDecodeError"),
        (b"[1, 2]", "a list, not an object"),
        (b'{"scene": "fountain"}', "no scene_sha256, duration, platform, seeds, runs, aggregate"),
        (BASELINE % (b'"x"', b"[7]"), "duration must be a positive number"),
        (BASELINE % (b"3.0", b"[]"), "seeds must be a non-empty list"),
        (BASELINE % (b"3.0", b'[-1, "a"]'), "seeds must be a non-empty list"),
    ],
    ids=["truncated", "empty", "binary", "list", "incomplete", "duration", "no-seeds", "bad-seeds"],
)
def test_a_damaged_baseline_names_the_file(tmp_path, content, message):
    (tmp_path / "fountain.json").write_bytes(content)
    line = one_line_error(runner.invoke(app, ["check", str(SCENES / "fountain.toml"), "--baseline", str(tmp_path)]))
    assert str(tmp_path / "fountain.json") in line and message in line


@pytest.mark.parametrize(
    ("file", "content", "message"),
    [
        ("manifest.json", "{", "manifest.json: damaged (JSONDecodeError"),
        ("manifest.json", "", "manifest.json: damaged (JSONDecodeError"),
        ("manifest.json", '{"status": "completed"}', "manifest.json: damaged (no scene"),
        ("stats.json", '{"totals": {"impacts": 1', "stats.json: damaged (JSONDecodeError"),
    ],
)
def test_a_damaged_run_folder_names_the_damaged_file(tmp_path, file, content, message):
    run = tmp_path / "run"
    result = runner.invoke(
        app, ["run", str(SCENES / "fountain.toml"), "--set", "duration=0.02", "--sink", "audio", "--out", str(run)]
    )
    assert result.exit_code == 0, result.output
    (run / file).write_text(content)
    for command in (["info", str(run)], ["check", str(run), "--baseline", str(SCENES.parent / "baselines")]):
        line = one_line_error(runner.invoke(app, command))
        assert message in line, command


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("finished") / "run"
    result = runner.invoke(
        app, ["run", str(SCENES / "fountain.toml"), "--set", "duration=0.02", "--sink", "audio", "--out", str(run)]
    )
    assert result.exit_code == 0, result.output
    return run


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("seed", "x", "seed must be an integer"), ("scene", 5, "scene must be a scene name"),
     ("scene", "../../etc", "scene must be a scene name"), ("overrides", "x", "overrides must be a list")],
)  # fmt: skip
def test_a_manifest_field_of_the_wrong_type_names_it(finished_run, tmp_path, field, value, message):
    import json
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    manifest = json.loads((run / "manifest.json").read_text())
    (run / "manifest.json").write_text(json.dumps(manifest | {field: value}))
    for command in (["info", str(run)], ["check", str(run), "--baseline", str(SCENES.parent / "baselines")]):
        assert message in one_line_error(runner.invoke(app, command)), command


def test_fifos_and_folders_where_files_belong_are_one_line_not_a_hang(finished_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    (run / "stats.json").unlink()
    os.mkfifo(run / "stats.json")
    baselines = tmp_path / "baselines"
    baselines.mkdir()
    os.mkfifo(baselines / "fountain.json")
    outcome = {}

    def probe():
        outcome["info"] = runner.invoke(app, ["info", str(run)])
        outcome["check"] = runner.invoke(app, ["check", str(SCENES / "fountain.toml"), "--baseline", str(baselines)])

    worker = threading.Thread(target=probe)
    worker.start()
    worker.join(timeout=120)  # a bound on a hang, not a wait for the work
    assert not worker.is_alive(), "reading a FIFO hung"
    assert "not a regular file" in one_line_error(outcome["info"])
    assert "not a regular file" in one_line_error(outcome["check"])
    target = tmp_path / "file"
    target.write_text("")
    args = ["baseline", str(SCENES / "fountain.toml"), "--set", "duration=0.02", "--seeds", "1", "--baseline"]
    assert "cannot write the baseline there" in one_line_error(runner.invoke(app, [*args, str(target)]))


def test_a_deeply_nested_set_value_and_a_malformed_address_are_one_line(tmp_path):
    deep = "duration=" + "[" * 1000 + "]" * 1000
    assert "nested too deeply" in one_line_error(
        runner.invoke(app, ["run", str(SCENES / "fountain.toml"), "--set", deep])
    )
    for address in ("tcp://[::1", "tcp://[zz]:1"):
        args = ["sweep", str(SCENES / "fountain.toml"), "--set", "seed=1,2", "--scheduler", address]
        assert "--scheduler: expected" in one_line_error(runner.invoke(app, args))


HORSESHOE = SCENES / "horseshoe.toml"
FOUNTAIN_FILE = SCENES / "fountain.toml"


@pytest.mark.parametrize(
    ("scene", "override", "field"),
    [
        (FOUNTAIN_FILE, "emitters.0.drops.radius=1e300", "emitters.0.drops.radius"),
        (FOUNTAIN_FILE, "emitters.0.drops.radius=1e-300", "emitters.0.drops.radius"),
        (FOUNTAIN_FILE, "physics.air_density=inf", "physics.air_density"),
        (FOUNTAIN_FILE, "physics.gravity=[0, 0, nan]", "physics.gravity.2"),
        (HORSESHOE, "winds.0.speed=inf", "winds.0.speed"),
        (FOUNTAIN_FILE, "emitters.0.direction=[1e300, 0, 1]", "emitters.0.direction.0"),
        (FOUNTAIN_FILE, "mist.radius=1e300", "mist.radius"),
        (FOUNTAIN_FILE, "audio.gain=inf", "audio.gain"),
        (FOUNTAIN_FILE, "solids.0.normal=[1e300, 0, 1]", "solids.0.normal.0"),
        (FOUNTAIN_FILE, "solids.0.point=[0, 0, -inf]", "solids.0.point.2"),
        (HORSESHOE, "solids.0.vertices.0=[1e300, 1, 5.95]", "solids.0.vertices.0.0"),
        (HORSESHOE, "winds.0.shield_width=1e-300", "winds.0.shield_width"),
        (HORSESHOE, "winds.0.gust_period=1e-12", "winds.0.gust_period"),
        (FOUNTAIN_FILE, "mist.impact_count=1000000", "mist.impact_count"),
        (FOUNTAIN_FILE, "emitters.0.rate=1e300", "emitters.0.rate"),
        (FOUNTAIN_FILE, "dt=1e-9", "dt"),
        (FOUNTAIN_FILE, "max_particles=50000000", "max_particles"),
    ],
)
def test_non_finite_overflowing_and_unbounded_values_name_their_field(tmp_path, scene, override, field):
    # Every number is finite and within physical bounds at validation, and the work a scene
    # asks for (steps, memory, derived tables) is bounded before the run starts: one line,
    # exit 2, the field named, nothing written (the memory case sets a 1 GB limit).
    out = tmp_path / "out"
    args = ["run", str(scene), "--set", override, "--out", str(out), "--max-memory", "1"]
    line = one_line_error(runner.invoke(app, args))
    assert f"{field}:" in line, line
    assert not out.exists()


def test_a_polygon_with_thousands_of_vertices_is_refused_at_once(tmp_path, monkeypatch):
    # Ear clipping is quadratic (3 000 vertices took 43 s): the vertex count is checked first,
    # so the triangulation is never even started.
    import math

    import sim.geometry

    def never(vertices):
        raise AssertionError("triangulated before the vertex count was checked")

    monkeypatch.setattr(sim.geometry, "triangulate_polygon", never)
    ring = [[math.cos(2 * math.pi * k / 3000), math.sin(2 * math.pi * k / 3000), 0.0] for k in range(3000)]
    scene = tmp_path / "ring.toml"
    scene.write_text(FOUNTAIN + f'\n[[solids]]\nkind = "polygon"\nvertices = {ring}\n')
    line = one_line_error(runner.invoke(app, ["run", str(scene), "--out", str(tmp_path / "out")]))
    assert "vertices: has 3000 vertices" in line


@pytest.mark.parametrize(
    "override",
    ["emitters.0.kind=[]", "solids.1.kind=[1, 2]", "winds.0.kind=[]", "collision.criterion=[]",
     "solids.0.material=[]", "materials.stone.restitution={a = 1}"],
)  # fmt: skip
def test_a_kind_or_choice_that_becomes_a_list_or_table_is_one_line(tmp_path, override):
    scene = SCENES / ("horseshoe.toml" if override.startswith("winds") else "fountain.toml")
    line = one_line_error(runner.invoke(app, ["run", str(scene), "--set", override, "--out", str(tmp_path / "o")]))
    assert override.split("=")[0] in line


def test_extreme_but_valid_values_run_in_bounded_time_and_memory(tmp_path):
    # Drops launched at 1e9 m/s brake by billions of m/s: the mist they ask for is granted only
    # up to their spare mass and the mist capacity, never expanded (it asked numpy for 44 GiB).
    import resource

    args = ["run", str(SCENES / "fountain.toml"), "--set", "duration=0.05", "--set", "emitters.0.speed=1e9"]
    result = runner.invoke(app, [*args, "--set", "mist.deceleration_per_speed=1e4", "--sink", "audio",
                                 "--out", str(tmp_path / "run")])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss < 4 * 1024 * 1024  # KB: under 4 GB


def test_max_steps_refuses_and_raises_the_step_limit(tmp_path):
    args = ["run", str(SCENES / "fountain.toml"), "--set", "duration=0.02", "--sink", "audio"]  # 5 steps
    line = one_line_error(runner.invoke(app, [*args, "--max-steps", "4", "--out", str(tmp_path / "a")]))
    assert "asks for 5 steps" in line and "--max-steps" in line and not (tmp_path / "a").exists()
    assert runner.invoke(app, [*args, "--max-steps", "5", "--out", str(tmp_path / "b")]).exit_code == 0


def test_a_sweep_with_one_invalid_value_is_refused_whole_before_any_member_runs(tmp_path):
    # As the README says: every member is validated first; nothing runs.
    out = tmp_path / "sweep"
    args = ["sweep", str(SCENES / "fountain.toml"), "--set", "dt=0.004,-1", "--set", "duration=0.02", "--out", str(out)]
    assert "dt: must be > 0" in one_line_error(runner.invoke(app, args))
    assert not out.exists() or not any(out.iterdir())
