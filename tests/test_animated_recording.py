"""Seen and exported as animated: a scene's moving solids and curves in every recording of one
short real run (``falls run``, ``falls export --format usd``, ``falls preview``), read back with
Rerun's reader and CLI, the mcap reader, pxr; and a scene where nothing moves records nothing
more than before."""

from __future__ import annotations

import os

import numpy as np
import pytest
import rerun as rr
from pxr import Usd, UsdGeom, UsdValidation
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

import sim
from pipeline import frames, preview, readers, scenes
from pipeline.commands import app
from pipeline.sinks.base import solid_drawables
from sim.curves import compile_track, scene_curves

pytestmark = pytest.mark.slow

os.environ["RERUN_STRICT"] = "1"  # silently dropped bad data becomes an error
rr.set_strict_mode(True)

#: A paddle turning at a constant 90 deg/s about z, a ball rising along a smooth curve, a resting
#: floor, and a jet whose rate pulses (repeating) and whose nozzle slides 0.4 m along x.
ANIMATED = {
    "paddle": "motion = { axis = [0, 0, 1], pivot = [0, 0, 0], angular_velocity_deg = 90.0 }",
    "ball": 'motion = { translate = { keys = [[0, [0, 0, 0]], [0.2, [0, 0, 0.5]]], interpolation = "smooth" } }',
    "position": "position = { keys = [[0, [-1, 0, 0.4]], [0.24, [-0.6, 0, 0.4]]] }",
    "rate": 'rate = { keys = [[0, 0], [0.06, 1500], [0.12, 0]], interpolation = "smooth", ends = "repeat" }',
}
#: The same with nothing moving and no curves.
RESTING = {"paddle": "", "ball": "", "position": "position = [-1, 0, 0.4]", "rate": "rate = 700"}
SCENE = """
name = "{name}"
duration = 0.24
dt = 0.004
max_particles = 400
seed = 3

[bounds]
min = [-2.0, -2.0, -0.5]
max = [2.0, 2.0, 2.0]

[recording]
fps = 25

[mist]
enabled = false

[[solids]]
kind = "plane"
name = "floor"
point = [0, 0, 0]

[[solids]]
kind = "rectangle"
name = "paddle"
center = [0.3, 0, 0.5]
u = [0.25, 0, 0]
v = [0, 0, 0.1]
{paddle}

[[solids]]
kind = "sphere"
name = "ball"
center = [1, 0, 0.3]
radius = 0.1
{ball}

[[emitters]]
kind = "nozzle"
{position}
direction = [0, 0, -1]
speed = 2.0
{rate}
"""
MOVING = SCENE.format(name="animated", **ANIMATED)
STILL = SCENE.format(name="still", **RESTING)
CURVES = ("emitters.0.position", "emitters.0.rate", "solids.2.motion.translate")  # the scene's order

MOVERS = {"paddle": 1, "ball": 2}  # name: solid index


def falls(*args) -> None:
    done = CliRunner().invoke(app, [str(a) for a in args])
    assert done.exit_code == 0, done.output


def recorded_scene(folder, source: str):
    """``falls run`` (its default sinks), ``falls export --format usd`` and ``falls preview`` of
    ``source``: (run spec, model, run folder, water frame steps, preview file)."""
    scene = folder / "scene.toml"
    scene.write_text(source)
    run_dir, preview_file = folder / "run", folder / "preview.rrd"
    falls("run", scene, "--out", run_dir)
    falls("export", run_dir, "--format", "usd")
    falls("preview", scene, "--no-view", "--out", preview_file)
    spec = scenes.load(scene)
    model = sim.Simulation.of(spec.scene, seed=spec.scene.seed).model
    steps = np.flatnonzero(frames.frame_steps(spec.scene.step_count, spec.scene.dt, spec.recording.fps))
    return spec, model, run_dir, steps, preview_file


@pytest.fixture(scope="module")
def moving(tmp_path_factory):
    return recorded_scene(tmp_path_factory.mktemp("moving"), MOVING)


@pytest.fixture(scope="module")
def still(tmp_path_factory):
    return recorded_scene(tmp_path_factory.mktemp("still"), STILL)


def end_time(steps: np.ndarray, dt: float) -> np.ndarray:
    """s at the end of each of ``steps`` (0-based): the frames' times."""
    return (np.asarray(steps) + 1) * dt


def test_the_scene_moves_and_the_water_meets_the_floor(moving):
    # What the checks below rely on: two moving solids, the floor resting, impacts in the run.
    spec, model, run_dir, _, _ = moving
    assert {item["name"]: item["moves"] for item in solid_drawables(model)} == {
        "floor": False,
        "paddle": True,
        "ball": True,
    }
    assert readers.mcap_messages(run_dir / "recording.mcap").get("/events/impacts")
    assert tuple(path for path, _ in scene_curves(spec.scene)) == CURVES


def test_rrd_has_each_moving_solid_s_pose_at_every_water_frame(moving):
    """A Transform3D (translation, mat3x3 stored column-major) on each moving solid's entity at
    every water frame equals model.solids.pose at the frame's time; its geometry stays static
    where the scene places it; the resting floor has no transform."""
    spec, model, run_dir, steps, _ = moving
    path = run_dir / "recording.rrd"
    ok, output = readers.verify_rrd(path)
    assert ok, output
    times = end_time(steps, spec.scene.dt)
    for name, index in MOVERS.items():
        entity = f"/world/solids/{name}"
        at, translations = readers.rrd_column(path, entity, "Transform3D:translation")
        _, matrices = readers.rrd_column(path, entity, "Transform3D:mat3x3")
        assert list(at) == list(steps)  # one pose a water frame
        for t, translation, matrix in zip(times, translations, matrices):
            rotation, offset = model.solids.pose(index, float(t))
            assert np.allclose(translation, offset, atol=1e-6)  # float32 in the file
            assert np.allclose(matrix.reshape(3, 3).T, rotation, atol=1e-6)  # column-major
    # The paddle turns 90 deg/s: a quarter of a turn in the run's 0.24 s is 21.6 deg at the end.
    last = readers.rrd_column(path, "/world/solids/paddle", "Transform3D:mat3x3")[1][-1].reshape(3, 3).T
    assert np.degrees(np.arctan2(last[1, 0], last[0, 0])) == pytest.approx(90.0 * times[-1], abs=1e-3)
    ball = readers.rrd_static(path, "/world/solids/ball", "Ellipsoids3D:centers")
    assert np.allclose(ball, [1, 0, 0.3])  # the geometry where the scene places it
    summary = readers.rrd_summary(path)
    assert not any(c.startswith("Transform3D") for c in summary["/world/solids/floor"]["components"])


def test_rrd_plots_every_curve_of_the_scene_at_every_step(moving):
    """plots/curves/<dotted path> holds each curve's value at each step's end: one value a row
    for the rate, three for the nozzle's position and the ball's translation."""
    spec, _, run_dir, _, _ = moving
    path = run_dir / "recording.rrd"
    steps = np.arange(spec.scene.step_count)
    times = end_time(steps, spec.scene.dt)
    for scene_path, curve in scene_curves(spec.scene):
        at, values = readers.rrd_column(path, f"/plots/curves/{scene_path}", "Scalars:scalars")
        assert list(at) == list(steps)
        expected = compile_track(curve).values(times)  # (steps, 1 or 3)
        assert np.allclose(np.array(values), expected, rtol=1e-9, atol=1e-9)
    _, rate = readers.rrd_column(path, "/plots/curves/emitters.0.rate", "Scalars:scalars")
    assert max(float(r[0]) for r in rate) == pytest.approx(1500.0, rel=0.02)  # the pulse's peak


def test_mcap_moves_each_moving_solid_s_frame_at_every_water_frame(moving):
    """/solids stays one SceneUpdate at t = 0, each solid where the scene places it, a moving one
    in a frame of its own (frame-locked); /tf holds, at t = 0 and every water frame, the
    transform world -> solids/<name> equal to model.solids.pose then (Foxglove maps a point p of
    the child frame to rotation p + translation)."""
    spec, model, run_dir, steps, _ = moving
    path = run_dir / "recording.mcap"
    ok, output = readers.check_mcap(path)
    assert ok, output
    topics = readers.mcap_messages(path)
    (update,) = topics["/solids"]
    frames_of = {e.id: e.frame_id for e in update.entities}
    assert frames_of == {"floor": "world", "paddle": "solids/paddle", "ball": "solids/ball"}
    assert all(e.frame_locked for e in update.entities)
    ball = next(e for e in update.entities if e.id == "ball").spheres[0].pose.position
    assert [ball.x, ball.y, ball.z] == [1, 0, 0.3]  # the geometry where the scene places it
    transforms = topics["/tf"]
    times = np.concatenate([[0.0], end_time(steps, spec.scene.dt)])
    assert len(transforms) == len(times)  # t = 0, then each water frame
    for message, t in zip(transforms, times):
        assert sorted(f.child_frame_id for f in message.transforms) == ["solids/ball", "solids/paddle"]
        for transform in message.transforms:
            rotation, offset = model.solids.pose(MOVERS[transform.child_frame_id.removeprefix("solids/")], float(t))
            assert transform.parent_frame_id == "world"
            assert transform.timestamp.seconds + transform.timestamp.nanos * 1e-9 == pytest.approx(t, abs=1e-9)
            q, v = transform.rotation, transform.translation
            assert np.allclose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), rotation, atol=1e-9)
            assert np.allclose([v.x, v.y, v.z], offset, atol=1e-9)
    # The ball ends 0.5 m up (its curve holds after 0.2 s); the paddle turned 90 deg/s.
    last = {f.child_frame_id: f for f in transforms[-1].transforms}
    assert last["solids/ball"].translation.z == pytest.approx(0.5)
    q = last["solids/paddle"].rotation
    assert Rotation.from_quat([q.x, q.y, q.z, q.w]).as_euler("xyz", degrees=True)[2] == pytest.approx(90 * times[-1])


def validation_errors(stage) -> list:
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    return list(UsdValidation.ValidationContext(validators).Validate(stage))


def test_the_exported_stage_samples_each_moving_solid_s_transform(moving):
    """`falls export --format usd`: each moving prim has one xformOp:transform sampled at the
    water's time codes, whose local-to-world matrix (row vectors) moves the scene's points as
    the pose does; the stage passes the validators; the floor has no transform."""
    spec, model, run_dir, steps, _ = moving
    stage = Usd.Stage.Open(str(run_dir / "recording.usdc"))
    assert validation_errors(stage) == []
    water = UsdGeom.Points(stage.GetPrimAtPath("/World/Water")).GetPointsAttr().GetTimeSamples()
    drawn = {item["name"]: item for item in solid_drawables(model)}
    for name, index in MOVERS.items():
        prim = UsdGeom.Xformable(stage.GetPrimAtPath(f"/World/Solids/{name}"))
        assert [str(op.GetOpName()) for op in prim.GetOrderedXformOps()] == ["xformOp:transform"]
        codes = prim.GetOrderedXformOps()[0].GetAttr().GetTimeSamples()
        assert codes == water and len(codes) == len(steps)
        local = drawn[name].get("vertices", np.zeros((1, 3)))  # a sphere's own origin is its centre
        placed = np.asarray(drawn[name].get("vertices", [drawn[name].get("center")]), dtype=float)
        for code, t in zip(codes, end_time(steps, spec.scene.dt)):
            assert code == round(t * spec.recording.fps)  # the water's frame number
            matrix = np.array(prim.ComputeLocalToWorldTransform(code))
            rotation, offset = model.solids.pose(index, float(t))
            moved = np.column_stack([local, np.ones(len(local))]) @ matrix  # USD's row vectors: p M
            assert np.allclose(moved[:, :3], placed @ rotation.T + offset, atol=1e-9)
    floor = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Solids/floor"))
    assert not floor.GetOrderedXformOps()


def test_preview_moves_the_solids_and_the_sliding_nozzle_without_simulating(moving):
    """`falls preview`: the moving solids' poses and the nozzle's shift (its position curve less
    its position at 0) as Transform3D on sim_time, MOTION_FPS a second of the run."""
    spec, model, _, _, out = moving
    assert readers.verify_rrd(out)[0]
    times = preview.motion_times(spec.scene.duration)
    assert len(times) == int(spec.scene.duration * preview.MOTION_FPS) + 1 > 5
    for name, index in MOVERS.items():
        at, matrices = readers.rrd_column(out, f"/world/solids/{name}", "Transform3D:mat3x3", index="sim_time")
        _, translations = readers.rrd_column(out, f"/world/solids/{name}", "Transform3D:translation", "sim_time")
        assert len(at) == len(times)
        for t, matrix, translation in zip(times, matrices, translations):
            rotation, offset = model.solids.pose(index, float(t))
            assert np.allclose(matrix.reshape(3, 3).T, rotation, atol=1e-6)
            assert np.allclose(translation, offset, atol=1e-6)
    _, shifts = readers.rrd_column(out, "/world/emitters/0_nozzle", "Transform3D:translation", index="sim_time")
    track = compile_track(spec.scene.emitters[0].position)
    assert np.allclose(np.array(shifts), track.values(times) - track.at(0.0), atol=1e-6)
    assert np.array(shifts)[-1] == pytest.approx([0.4, 0, 0], abs=1e-6)  # slid 0.4 m along x
    assert "/world/water" not in readers.rrd_summary(out)  # still nothing simulated


def entities(path) -> set[str]:
    return {chunk.entity_path for chunk in rr.chunk.RrdReader(str(path)).stream()}


def transforms(path) -> set[str]:
    """The entities of ``path`` (.rrd) with any Transform3D component."""
    return {entity for entity, entry in readers.rrd_summary(path).items() if any(
        c.startswith("Transform3D") for c in entry["components"])}  # fmt: skip


def test_a_scene_where_nothing_moves_records_nothing_more(moving, still):
    """Without moving solids and curves: no transform, no curve plot, no /tf, every solid in the
    world frame, no transform op in the stage; the moving scene's recording adds exactly its
    curves' plots to the entities and /tf to the MCAP's topics."""
    _, _, still_dir, _, still_preview = still
    _, _, moving_dir, _, _ = moving
    for path in (still_dir / "recording.rrd", still_preview):
        assert transforms(path) == set()
        assert not any(entity.startswith("/plots") for entity in entities(path))
    assert transforms(moving_dir / "recording.rrd") == {"/world/solids/paddle", "/world/solids/ball"}
    added = entities(moving_dir / "recording.rrd") - entities(still_dir / "recording.rrd")
    assert added == {f"/plots/curves/{path}" for path in CURVES}
    assert entities(still_dir / "recording.rrd") <= entities(moving_dir / "recording.rrd")
    still_topics = readers.mcap_messages(still_dir / "recording.mcap")
    assert len(still_topics["/solids"]) == 1
    assert {e.frame_id for e in still_topics["/solids"][0].entities} == {"world"}
    assert set(readers.mcap_messages(moving_dir / "recording.mcap")) == set(still_topics) | {"/tf"}
    stage = Usd.Stage.Open(str(still_dir / "recording.usdc"))
    for prim in stage.GetPrimAtPath("/World/Solids").GetChildren():
        ops = [str(op.GetOpName()) for op in UsdGeom.Xformable(prim).GetOrderedXformOps()]
        assert "xformOp:transform" not in ops and not any(
            op.GetAttr().GetNumTimeSamples() for op in UsdGeom.Xformable(prim).GetOrderedXformOps()
        )
