"""Hostile and careless input: one line and exit code 2, no traceback, no hang, nothing
written outside the folder the user chose (first part of the hardening issue)."""

from __future__ import annotations

import os
import threading

import pytest
from conftest import SCENES, one_line_error
from typer.testing import CliRunner

from pipeline import scenes
from pipeline.cli import app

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
    worker.join(timeout=20)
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


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b'{"scene": "fountain", "seeds": [7', "damaged baseline (JSONDecodeError"),
        (b"", "damaged baseline (JSONDecodeError"),
        (b"\x00\xff\xfe\x80", "damaged baseline (UnicodeDecodeError"),
        (b"[1, 2]", "a list, not an object"),
        (b'{"scene": "fountain"}', "no scene_sha256, duration, platform, seeds, runs, aggregate"),
    ],
    ids=["truncated", "empty", "binary", "list", "incomplete"],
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
