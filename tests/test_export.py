"""Point caches for DCC tools: the OpenUSD stage and the PLY frames, read back with pxr and
plyfile and compared frame by frame with the MCAP recording of the same run."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SCENES
from plyfile import PlyData
from pxr import Usd, UsdGeom, UsdValidation
from typer.testing import CliRunner

from pipeline import readers, runner, scenes
from pipeline.commands import app
from pipeline.sinks.mcap import MIST_DTYPE, WATER_DTYPE

# The README's quick-start scene, shortened.
QUICK = SCENES / "horseshoe.toml"
SHORT = ("duration=0.3",)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("export")
    spec = scenes.load(QUICK, SHORT)
    result = runner.run(spec, folder, sinks=("mcap", "usd", "ply"))
    assert result.status == "completed"
    return spec, folder


def validation_errors(stage) -> list:
    """Errors of every registered OpenUSD validator (what usdchecker runs; usd-core 26 replaced
    UsdUtils.ComplianceChecker with this framework)."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    return list(UsdValidation.ValidationContext(validators).Validate(stage))


def test_the_stage_passes_the_usd_validators_and_says_z_up_metres_and_frames(recorded):
    spec, folder = recorded
    stage = Usd.Stage.Open(str(folder / "recording.usdc"))
    assert validation_errors(stage) == []
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == spec.recording.fps
    assert stage.GetDefaultPrim().GetPath() == "/World"
    solids = [prim.GetName() for prim in stage.GetPrimAtPath("/World/Solids").GetChildren()]
    assert len(solids) == len(spec.scene.solids)
    # A stage without its metadata fails the same validators: the check can fail.
    bare = Usd.Stage.CreateInMemory()
    UsdGeom.Points.Define(bare, "/Water")
    assert validation_errors(bare)


def test_the_stage_holds_the_recorded_frames_of_the_mcap(recorded):
    """Each water frame of the MCAP (an independent writer of the same drawing) is a time
    sample of /World/Water with the same count and positions (float32); widths are twice the
    radius; ids and state primvars come with every sample; mist likewise."""
    spec, folder = recorded
    stage = Usd.Stage.Open(str(folder / "recording.usdc"))
    topics = readers.mcap_messages(folder / "recording.mcap")
    fps = spec.recording.fps
    for name, topic, dtype in (("Water", "/water", WATER_DTYPE), ("Mist", "/mist", MIST_DTYPE)):
        points = UsdGeom.Points(stage.GetPrimAtPath(f"/World/{name}"))
        codes = points.GetPointsAttr().GetTimeSamples()
        messages = topics[topic]
        assert len(codes) == len(messages) > 3
        for code, message in zip(codes, messages):
            records = np.frombuffer(message.data, dtype=dtype)
            time = message.timestamp.seconds + message.timestamp.nanos * 1e-9
            assert code == round(time * fps)  # time code = frame number
            position = np.array(points.GetPointsAttr().Get(code))
            assert position.shape == (len(records), 3)
            assert np.array_equal(position, np.column_stack([records["x"], records["y"], records["z"]]))
            widths = np.array(points.GetWidthsAttr().Get(code))
            assert np.allclose(widths, 2 * records["radius"])
            ids = np.array(points.GetIdsAttr().Get(code))
            assert len(ids) == len(records) and len(np.unique(ids)) == len(ids)
            state = UsdGeom.PrimvarsAPI(points).GetPrimvar("state").Get(code)
            assert len(state) == len(records)
            if name == "Water":
                assert np.array_equal(np.array(state), records["state"])


def test_ply_frames_match_the_stage(recorded):
    _, folder = recorded
    stage = Usd.Stage.Open(str(folder / "recording.usdc"))
    water = UsdGeom.Points(stage.GetPrimAtPath("/World/Water"))
    files = sorted((folder / "ply").glob("water_*.ply"))
    assert len(files) == len(water.GetPointsAttr().GetTimeSamples())
    for path in files:
        code = int(path.stem.split("_")[1])
        vertex = PlyData.read(str(path))["vertex"].data
        position = np.array(water.GetPointsAttr().Get(code))
        assert np.array_equal(np.column_stack([vertex["x"], vertex["y"], vertex["z"]]), position)
        assert np.array_equal(vertex["id"].astype(np.int64), np.array(water.GetIdsAttr().Get(code)))
    assert len(list((folder / "ply").glob("mist_*.ply"))) == len(
        UsdGeom.Points(stage.GetPrimAtPath("/World/Mist")).GetPointsAttr().GetTimeSamples()
    )


def test_falls_export_rebuilds_the_same_cache_from_a_run(recorded, tmp_path):
    """`falls export` re-runs a recorded run from its scene and seed: the same stage samples."""
    _, folder = recorded
    run_dir = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", str(QUICK), "--set", SHORT[0], "--sink", "mcap", "--out", str(run_dir)])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(app, ["export", str(run_dir), "--format", "usd"])
    assert result.exit_code == 0, result.output
    assert not list(run_dir.glob(".export-*"))  # the scratch folder is gone
    stages = [Usd.Stage.Open(str(path / "recording.usdc")) for path in (run_dir, folder)]  # kept open
    exported, direct = (UsdGeom.Points(stage.GetPrimAtPath("/World/Water")) for stage in stages)
    codes = direct.GetPointsAttr().GetTimeSamples()
    assert exported.GetPointsAttr().GetTimeSamples() == codes
    for code in codes[:: max(1, len(codes) // 4)]:
        assert np.array_equal(np.array(exported.GetPointsAttr().Get(code)), np.array(direct.GetPointsAttr().Get(code)))
    result = CliRunner().invoke(app, ["export", str(run_dir), "--format", "ply"])
    assert result.exit_code == 0 and len(list((run_dir / "ply").glob("water_*.ply"))) == len(codes)
    assert json.loads((run_dir / "manifest.json").read_text())["sinks"] == ["mcap"]  # the run's own record


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda run: (run / "manifest.json").write_text("{"), "damaged"),
        (lambda run: (run / "manifest.json").unlink(), "not a run folder"),
        (lambda run: (run / "manifest.json").write_text(json.dumps({"status": "running"})), "damaged (no scene"),
    ],
)
def test_export_of_a_damaged_run_folder_is_one_line_and_exit_2(tmp_path, damage, message):
    run_dir = tmp_path / "run"
    result = CliRunner().invoke(
        app, ["run", str(QUICK), "--set", "duration=0.02", "--sink", "audio", "--out", str(run_dir)]
    )
    assert result.exit_code == 0, result.output
    damage(run_dir)
    result = CliRunner().invoke(app, ["export", str(run_dir)])
    assert result.exit_code == 2 and message in result.output and len(result.output.strip().splitlines()) == 1
