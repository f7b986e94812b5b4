"""Curves: scene values that change over the run (keyframes with step, linear or smooth
interpolation, held or repeated at the ends), and emitters and winds that follow them."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import one_line_error, quiet, run
from scipy.interpolate import PchipInterpolator

import sim
from pipeline import scenes
from sim import curves, emit, wind
from sim.spec import Curve, Ends, Interpolation

TIMES = (0.0, 0.3, 0.5, 1.2, 2.0)
VALUES = (1.0, 4.0, 4.0, -2.0, 3.0)  # a flat stretch, a rise and a fall: PCHIP must not overshoot


def curve(kind: Interpolation, ends: Ends = Ends.HOLD, values=VALUES, times=TIMES) -> Curve:
    return Curve(tuple(zip(times, values)), kind, ends)


@pytest.mark.parametrize("kind", list(Interpolation))
@pytest.mark.parametrize("ends", list(Ends))
def test_a_curve_is_exact_at_its_keys(kind, ends):
    track = curves.compile_track(curve(kind, ends))
    keys = TIMES if ends is Ends.HOLD else TIMES[:-1]  # repeating: the last key starts the next cycle
    got = track.values(np.array(keys))[:, 0]
    assert np.array_equal(got, VALUES[: len(keys)])


def test_between_keys_each_interpolation_follows_its_law():
    t = np.linspace(0.0, 2.0, 2001)
    step = curves.compile_track(curve(Interpolation.STEP)).values(t)[:, 0]
    index = np.searchsorted(TIMES, t, side="right") - 1
    assert np.array_equal(step, np.array(VALUES)[index])  # the earlier key's value until the next
    linear = curves.compile_track(curve(Interpolation.LINEAR)).values(t)[:, 0]
    np.testing.assert_allclose(linear, np.interp(t, TIMES, VALUES), rtol=0, atol=1e-12)
    smooth = curves.compile_track(curve(Interpolation.SMOOTH)).values(t)[:, 0]
    np.testing.assert_allclose(smooth, PchipInterpolator(TIMES, VALUES)(t), rtol=0, atol=1e-12)


def test_a_smooth_curve_never_leaves_the_range_of_its_keys(rng):
    # PCHIP (Fritsch & Carlson) stays between the two keys of each interval: random curves,
    # sampled densely, never overshoot (a plain cubic spline does, by up to ~20 % here).
    for _ in range(200):
        times = np.cumsum(rng.uniform(0.05, 1.0, 8))
        values = rng.normal(0.0, 1.0, 8)
        track = curves.compile_track(curve(Interpolation.SMOOTH, values=tuple(values), times=tuple(times)))
        t = np.linspace(times[0], times[-1], 4001)
        v = track.values(t)[:, 0]
        interval = np.clip(np.searchsorted(times, t, side="right") - 1, 0, 6)
        low = np.minimum(values[interval], values[interval + 1])
        high = np.maximum(values[interval], values[interval + 1])
        assert np.all(v >= low - 1e-12) and np.all(v <= high + 1e-12)


@pytest.mark.parametrize("kind", list(Interpolation))
def test_hold_keeps_the_end_values_and_repeat_cycles_the_span(kind):
    hold = curves.compile_track(curve(kind))
    assert hold.at(-5.0) == VALUES[0] and hold.at(7.0) == VALUES[-1]
    cycle = curves.compile_track(curve(kind, Ends.REPEAT))
    t = np.linspace(0.0, 2.0, 401)[:-1] + 0.0025  # off the keys: a step's jump sits exactly on one
    period = TIMES[-1] - TIMES[0]
    for shift in (-2 * period, period, 3 * period):
        np.testing.assert_allclose(cycle.values(t + shift), cycle.values(t), rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", list(Interpolation))
@pytest.mark.parametrize("ends", list(Ends))
def test_a_curve_integrates_exactly(kind, ends):
    # The integral over [a, b] against a fine midpoint sum (error ~ (h^2 / 24) max|f''|, ~1e-7
    # here; each of a step curve's jumps costs up to h/2 times its size, ~3e-5 in all).
    track = curves.compile_track(curve(kind, ends))
    for a, b in ((-1.0, 0.4), (0.1, 1.9), (0.5, 5.3)):
        edges = np.linspace(a, b, 400_001)
        mids = 0.5 * (edges[1:] + edges[:-1])
        numeric = float(np.sum(track.values(mids)[:, 0]) * (edges[1] - edges[0]))
        assert track.integral(a, b) == pytest.approx(numeric, abs=1e-4)


def _rate_scene(dt: float, rate) -> sim.SceneSpec:
    nozzle = {"kind": "nozzle", "position": [0, 0, 0], "speed": 0.0, "rate": rate, "spread_deg": 0}
    return quiet(dt=dt, duration=4.0, max_particles=200_000, physics={"gravity": [0, 0, 0], "drag": False},
                 emitters=[nozzle])  # fmt: skip


@pytest.mark.parametrize("dt", [0.01, 0.005])
def test_emission_follows_a_rate_curve_interval_by_interval(dt):
    # A pulsing jet (smooth, repeating: 0 -> 3000 -> 0 drops/s each second). Over any interval
    # the launched count is the curve's integral: the carry makes it exact to one drop.
    rate = {"keys": [[0, 0], [0.5, 3000], [1.0, 0]], "interpolation": "smooth", "ends": "repeat"}
    spec = _rate_scene(dt, rate)
    _, _, events = run(spec, spec.step_count)
    launched = np.array([e.counts[emit.EMITTED] for e in events])
    track = curves.compile_track(spec.emitters[0].rate)
    per = round(0.25 / dt)  # quarter-second intervals
    for k in range(len(launched) // per):
        expected = track.integral(k * per * dt, (k + 1) * per * dt)
        assert abs(launched[k * per : (k + 1) * per].sum() - expected) <= 1.0 + 1e-9


def test_a_rate_that_rises_inside_a_step_launches_its_drops_late():
    # One step of 1 s with the rate rising linearly from 0 to 20000/s: moments are distributed
    # as the rate (density 2t), mean 2/3 and cumulative t^2, within Kolmogorov bounds.
    spec = quiet(dt=0.1, duration=1.0, max_particles=50_000, physics={"gravity": [0, 0, 0], "drag": False},
                 emitters=[{"kind": "nozzle", "position": [0, 0, 0], "speed": 1.0, "speed_jitter": 0,
                            "spread_deg": 0, "rate": [[0, 0], [0.1, 2000]]}])  # fmt: skip
    model, state = sim.build(spec, rng=np.random.default_rng(3))
    paths = sim.paths.Paths.of(state.water)
    emit.launch(model, state, paths, 0.1, rng=np.random.default_rng(4))
    moment = np.sort(paths.launch[: paths.count])
    n = len(moment)
    assert n == 100  # the integral: 2000 / 2 x 0.1
    ks = np.max(np.abs(np.arange(1, n + 1) / n - moment**2))
    assert ks < 1.63 / np.sqrt(n)  # 1 % Kolmogorov-Smirnov bound
    assert abs(moment.mean() - 2 / 3) < 4 * np.sqrt(1 / 18 / n)  # the density 2t has variance 1/18


def test_curved_emitter_values_are_taken_at_each_drops_launch_moment(rng):
    spec = quiet(emitters=[{"kind": "nozzle", "position": [[0, [0, 0, 0]], [1, [2, 0, 0]]], "nozzle_radius": 0,
                            "speed": {"keys": [[0, 1], [1, 9]], "interpolation": "smooth"}, "speed_jitter": 0,
                            "spread_deg": 0, "direction": [[0, [0, 0, 1]], [1, [1, 0, 0]]]}])  # fmt: skip
    nozzle = emit.compile_emitter(spec.emitters[0])
    times = rng.uniform(0.0, 1.0, 500)
    position, velocity = nozzle.sample(500, rng=rng, launch=emit.Launch.of(times, 0.0, 1.0))
    np.testing.assert_allclose(position[:, 0], 2 * times, atol=1e-12)
    speed = PchipInterpolator([0, 1], [1, 9])(times)
    np.testing.assert_allclose(np.linalg.norm(velocity, axis=1), speed, rtol=1e-12)
    direction = np.column_stack([times, np.zeros(500), 1 - times])
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    np.testing.assert_allclose(velocity / speed[:, None], direction, atol=1e-12)


def test_curved_nozzles_launched_together_each_follow_their_own_curves():
    # Curved nozzles launch in one pass: every drop must still take its own nozzle's values at
    # its own moment (s: the fraction of the 0.1 s step): nozzle k sits at x = k (a drop's
    # owner), launches straight up at speed (k + 1)(1 + s) (the third: steady speed 2, a
    # spread curve 0 -> 40 deg) with radius (k + 1) mm (the first: a median curve 1 -> 2 mm),
    # no jitter, each from a rate curve 2000 (k + 1) -> 4000 /s.
    def nozzle(k, **values):
        return {"kind": "nozzle", "position": [k, 0, 0], "direction": [0, 0, 1], "nozzle_radius": 0,
                "speed_jitter": 0, "spread_deg": 0, "rate": [[0, 2000 * (k + 1)], [0.1, 4000]],
                "drops": {"radius": (k + 1) * 1e-3, "spread": 0}} | values  # fmt: skip

    speed = lambda k: [[0, k + 1], [0.1, 2 * (k + 1)]]  # noqa: E731
    spec = quiet(dt=0.1, duration=1.0, max_particles=10_000, physics={"gravity": [0, 0, 0], "drag": False},
                 emitters=[nozzle(0, speed=speed(0), drops={"radius": [[0, 1e-3], [0.1, 2e-3]], "spread": 0}),
                           nozzle(1, speed=speed(1)), nozzle(2, speed=2.0, spread_deg=[[0, 0], [0.1, 40]])])  # fmt: skip
    model, state = sim.build(spec, rng=np.random.default_rng(3))
    paths = sim.paths.Paths.of(state.water)
    emit.launch(model, state, paths, 0.1, rng=np.random.default_rng(4))
    n = paths.count
    assert n == 300 + 400 + 500  # each rate's integral over the step: 0.1 (2000 (k + 1) + 4000) / 2
    owner, t = np.rint(paths.start[:n, 0]).astype(int), paths.launch[:n]
    water = state.water
    fast = np.linalg.norm(water.velocity[:n], axis=1)
    for k in (0, 1):
        mine = owner == k
        assert mine.sum() == (300, 400)[k]
        np.testing.assert_allclose(fast[mine], (k + 1) * (1 + t[mine]), rtol=1e-12)
        np.testing.assert_allclose(water.velocity[:n][mine, :2], 0.0, atol=1e-12)  # straight up
    np.testing.assert_allclose(water.radius[:n][owner == 0], 1e-3 * (1 + t[owner == 0]), rtol=1e-12)
    np.testing.assert_allclose(water.radius[:n][owner == 1], 2e-3, rtol=1e-12)
    third = owner == 2
    np.testing.assert_allclose(fast[third], 2.0, rtol=1e-12)
    angle = np.degrees(np.arccos(np.clip(water.velocity[:n][third, 2] / 2.0, -1, 1)))
    assert np.all(angle <= 40 * t[third] + 1e-6) and angle.max() > 20  # inside the cone of its moment


def test_a_curved_lip_and_area_take_their_values_at_each_drops_moment(rng):
    # A crest along y raised by offset z = 2 s over the unit step fraction s, speed 1 + s
    # outward (+x: right of walking +y), and a rain area whose centre slides to x = 4 s falling at -(1 + 3 s) m/s:
    # no jitter, no thickness, so each drop's launch fixes its moment's values exactly.
    lip = {"kind": "lip", "points": [[0, 0, 0], [0, 1, 0]], "jitter": 0, "thickness": 0,
           "offset": [[0, [0, 0, 0]], [1, [0, 0, 2]]], "speed": [[0, 1], [1, 2]]}  # fmt: skip
    area = {"kind": "area", "center": [[0, [0, 0, 5]], [1, [4, 0, 5]]], "size": [0.5, 0.5], "jitter": 0,
            "velocity": [[0, [0, 0, -1]], [1, [0, 0, -4]]]}  # fmt: skip
    spec = quiet(emitters=[lip, area])
    times = rng.uniform(0.0, 1.0, 400)
    for compiled in map(emit.compile_emitter, spec.emitters):
        position, velocity = compiled.sample(400, rng=rng, launch=emit.Launch.of(times, 0.0, 1.0))
        if isinstance(compiled, emit.Lip):
            np.testing.assert_allclose(position[:, 2], 2 * times, atol=1e-12)
            np.testing.assert_allclose(velocity, np.column_stack([1 + times, 0 * times, 0 * times]), atol=1e-12)
        else:
            assert np.all(np.abs(position[:, 0] - 4 * times) <= 0.25 + 1e-12)
            np.testing.assert_allclose(velocity[:, 2], -(1 + 3 * times), atol=1e-12)


def test_a_wind_follows_its_speed_and_direction_curves():
    spec = quiet(winds=[{"speed": [[0, 0], [2, 10]], "direction": [[0, [1, 0, 0]], [2, [0, 1, 0]]],
                         "shield_law": "none"}])  # fmt: skip
    model, _ = sim.build(spec, rng=np.random.default_rng(0))
    point = np.zeros((1, 3))
    at_one = wind.air_velocity(model.winds, point, 1.0, shielded=False)[0]
    np.testing.assert_allclose(at_one, 5.0 * np.array([1, 1, 0]) / np.sqrt(2), atol=1e-12)
    np.testing.assert_allclose(wind.air_velocity(model.winds, point, 3.0, shielded=False)[0], [0, 10, 0], atol=1e-12)


def test_a_region_wind_may_move():
    spec = quiet(winds=[{"kind": "region", "speed": 4.0, "shield_law": "none", "region_min": [[0, [0, -1, -1]],
                         [1, [10, -1, -1]]], "region_max": [[0, [1, 1, 1]], [1, [11, 1, 1]]]}])  # fmt: skip
    model, _ = sim.build(spec, rng=np.random.default_rng(0))
    points = np.array([[0.5, 0, 0], [10.5, 0, 0]])
    assert wind.air_velocity(model.winds, points, 0.0, shielded=False)[:, 0].tolist() == [4.0, 0.0]
    assert wind.air_velocity(model.winds, points, 1.0, shielded=False)[:, 0].tolist() == [0.0, 4.0]


def test_set_replaces_a_value_with_a_curve_and_the_schema_describes_both_forms(tmp_path):
    from pipeline.schema import scene_schema

    source = tmp_path / "jet.toml"
    source.write_text(JET)
    run_spec = scenes.load(source, ("emitters.0.rate={keys = [[0, 0], [1, 500]], interpolation = 'step'}",))
    rate = run_spec.scene.emitters[0].rate
    assert rate == Curve(((0.0, 0.0), (1.0, 500.0)), Interpolation.STEP, Ends.HOLD)
    schema = scene_schema()
    forms = schema["$defs"]["NozzleSpec"]["properties"]["rate"]["anyOf"]
    assert forms[0]["type"] == "number" and forms[1] == {"$ref": "#/$defs/CurveOfNumbers"}
    assert "CurveOfVectors3" in schema["$defs"]


JET = """name = "jet"
duration = 1.0
dt = 0.01
max_particles = 1000

[[emitters]]
kind = "nozzle"
position = [0, 0, 1]
"""


@pytest.mark.parametrize(
    ("text", "field", "message"),
    [
        ("rate = [[0, 100], [0, 200]]", "emitters.0.rate.keys.1.0", "key times must increase"),
        ("rate = [[0, 100], [1, -5]]", "emitters.0.rate.keys.1.1", "must be >= 0"),
        ("spread_deg = { keys = [[0, 1], [1, 95]], interpolation = 'smooth' }", "emitters.0.spread_deg.keys.1.1",
         "must be >= 0 and <= 90"),
        ("start = [[0, 0], [1, 1]]", "emitters.0.start", "cannot change during a run"),
        ("direction = [[0, [1, 0, 0]], [1, [-1, 0, 0]]]", "emitters.0.direction", "passes through zero"),
        ("rate = { keys = [[0, 1]], ends = 'repeat' }", "emitters.0.rate.ends", "at least 2 keys"),
        ("rate = { keys = [[0, 1], [1, 2]], interpolation = 'cubic' }", "emitters.0.rate.interpolation", "one of"),
    ],
)  # fmt: skip
def test_a_bad_curve_is_one_line_naming_the_file_and_field(tmp_path, text, field, message):
    from typer.testing import CliRunner

    from pipeline.commands import app

    path = tmp_path / "jet.toml"
    path.write_text(JET + text + "\n")
    result = CliRunner().invoke(app, ["run", str(path), "--out", str(tmp_path / "out")])
    line = one_line_error(result)
    assert str(path) in line and field in line and message in line, line
    assert not (tmp_path / "out").exists()
