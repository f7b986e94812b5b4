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

# A jet striking a boulder, shortened: water from the first frame, mist from the fifth step
# (so the mist's first frame is empty).
QUICK = SCENES / "obstacle.toml"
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
    sample of /World/Water with the same count and positions (float32); water widths are twice
    the radius, mist widths twice the display radius, the physical radius a float primvar;
    ids and state primvars come with every sample; mist likewise."""
    spec, folder = recorded
    stage = Usd.Stage.Open(str(folder / "recording.usdc"))
    topics = readers.mcap_messages(folder / "recording.mcap")
    fps = spec.recording.fps
    for name, topic, dtype in (("Water", "/water", WATER_DTYPE), ("Mist", "/mist", MIST_DTYPE)):
        points = UsdGeom.Points(stage.GetPrimAtPath(f"/World/{name}"))
        primvars = UsdGeom.PrimvarsAPI(points)
        codes = points.GetPointsAttr().GetTimeSamples()
        messages = topics[topic]
        assert len(codes) == len(messages) > 3
        assert max(len(m.data) for m in messages) > 0  # not only empty frames
        for code, message in zip(codes, messages):
            records = np.frombuffer(message.data, dtype=dtype)
            time = message.timestamp.seconds + message.timestamp.nanos * 1e-9
            assert code == round(time * fps)  # time code = frame number
            position = np.array(points.GetPointsAttr().Get(code))
            assert position.shape == (len(records), 3)
            assert np.array_equal(position, np.column_stack([records["x"], records["y"], records["z"]]))
            widths = np.array(points.GetWidthsAttr().Get(code))
            shown = records["radius"] if name == "Water" else spec.recording.mist_display_radius
            assert np.allclose(widths, 2 * shown) and len(widths) == len(records)
            assert np.array_equal(np.array(primvars.GetPrimvar("physical_radius").Get(code)), records["radius"])
            ids = np.array(points.GetIdsAttr().Get(code))
            assert len(ids) == len(records) and len(np.unique(ids)) == len(ids)
            state = primvars.GetPrimvar("state").Get(code)
            assert len(state) == len(records)
            if name == "Water":
                assert np.array_equal(np.array(state), records["state"])


#: Array types of primvars that Blender's USD importer turns into point attributes
#: (convert_usd_type_to_blender in source/blender/io/usd/intern/usd_attribute_utils.cc); its
#: point reader stops at the first primvar of any other type (no 64-bit integers among them).
BLENDER_PRIMVAR_TYPES = {"float[]", "int[]", "uchar[]", "float3[]", "color3f[]", "bool[]"}


def test_points_carry_names_dcc_importers_keep(recorded):
    """Velocities, widths and ids are the UsdGeomPoints schema attributes (what importers
    map to v / velocity, point size / radius and id); every primvar has a type Blender keeps,
    so neither the state nor anything after it is dropped; ids fit Blender's int32."""
    _, folder = recorded
    stage = Usd.Stage.Open(str(folder / "recording.usdc"))
    for name in ("Water", "Mist"):
        points = UsdGeom.Points(stage.GetPrimAtPath(f"/World/{name}"))
        primvars = {pv.GetPrimvarName(): str(pv.GetTypeName()) for pv in UsdGeom.PrimvarsAPI(points).GetPrimvars()}
        assert {"state", "physical_radius"} <= set(primvars)
        assert not {"radius", "velocity", "id"} & set(primvars)  # what Blender's importer fills itself
        assert set(primvars.values()) <= BLENDER_PRIMVAR_TYPES, primvars
        for attribute in (points.GetVelocitiesAttr(), points.GetWidthsAttr(), points.GetIdsAttr()):
            assert attribute.GetTimeSamples() == points.GetPointsAttr().GetTimeSamples()
        last = points.GetPointsAttr().GetTimeSamples()[-1]
        assert int(np.max(points.GetIdsAttr().Get(last), initial=0)) < 2**31


def test_extents_are_the_bounds_usd_computes_and_empty_frames_are_empty(recorded):
    """The authored extent of every sample is what UsdGeom computes from the points and their
    widths (each point's sphere inside, none padded), and a frame without points has
    UsdGeom's empty range, which the bounding-box cache reads as empty."""
    _, folder = recorded
    stage = Usd.Stage.Open(str(folder / "recording.usdc"))
    empty = 0
    for name in ("Water", "Mist"):
        points = UsdGeom.Points(stage.GetPrimAtPath(f"/World/{name}"))
        for code in points.GetPointsAttr().GetTimeSamples():
            authored = np.array(points.GetExtentAttr().Get(code))
            computed = np.array(UsdGeom.Boundable.ComputeExtentFromPlugins(points, code))
            assert np.array_equal(authored, computed)
            position = np.array(points.GetPointsAttr().Get(code)).reshape(-1, 3)
            half = np.array(points.GetWidthsAttr().Get(code))[:, None] / 2
            box = UsdGeom.BBoxCache(code, [UsdGeom.Tokens.default_]).ComputeWorldBound(points.GetPrim()).GetRange()
            if len(position):
                assert np.allclose(authored, [(position - half).min(axis=0), (position + half).max(axis=0)])
                assert not box.IsEmpty()
            else:
                empty += 1
                assert box.IsEmpty() and authored[0][0] > authored[1][0]
    assert empty  # the mist's first frame has no puffs yet


def test_the_stage_names_the_run(recorded):
    _, folder = recorded
    stage = Usd.Stage.Open(str(folder / "recording.usdc"))  # kept open: the layer lives with it
    layer = stage.GetRootLayer()
    assert layer.customLayerData["run_id"] == folder.name and layer.customLayerData["status"] == "completed"


def test_ply_frames_match_the_stage(recorded):
    spec, folder = recorded
    stage = Usd.Stage.Open(str(folder / "recording.usdc"))
    for name in ("water", "mist"):
        points = UsdGeom.Points(stage.GetPrimAtPath(f"/World/{name.title()}"))
        files = sorted((folder / "ply").glob(f"{name}_*.ply"))
        assert len(files) == len(points.GetPointsAttr().GetTimeSamples())
        for path in files:
            code = int(path.stem.split("_")[1])
            vertex = PlyData.read(str(path))["vertex"]
            data = vertex.data
            assert {p.name: p.val_dtype for p in vertex.properties}["id"] in ("i4", "int32")  # DCC ids are ints
            position = np.array(points.GetPointsAttr().Get(code))
            assert np.array_equal(np.column_stack([data["x"], data["y"], data["z"]]), position)
            assert np.array_equal(data["id"].astype(np.int64), np.array(points.GetIdsAttr().Get(code)))
            velocity = np.array(points.GetVelocitiesAttr().Get(code)).reshape(-1, 3)
            assert np.array_equal(np.column_stack([data["vx"], data["vy"], data["vz"]]), velocity)
            assert np.allclose(2 * data["pscale"], points.GetWidthsAttr().Get(code))  # the drawn radius
            if name == "mist" and len(data):
                assert np.allclose(data["pscale"], spec.recording.mist_display_radius)
                assert data["radius"].max() < spec.recording.mist_display_radius  # the physical size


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
    # The exported stage names the run it was made from, not the scratch folder it was made in.
    assert stages[0].GetRootLayer().customLayerData["run_id"] == run_dir.name
    assert run_dir.name in stages[0].GetRootLayer().documentation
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
