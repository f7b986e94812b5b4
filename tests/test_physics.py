"""The model against analytic results and published figures (DESIGN.md section 2)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import quiet, run, scene

import sim
from sim import forces, solids

G = 9.81


def single_drop(spec, position, velocity, radius):
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    return model, sim.spawn_water(model, state, position, velocity, radius)


# --- free fall and drag ------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [0.01, 0.002])
def test_free_fall_without_drag_follows_the_parabola(dt):
    # x(t) = x0 + v0 t + g t^2 / 2. The integrator is exact for constant acceleration, so the
    # error is rounding only (far inside the O(dt) bound the issue allows).
    spec = quiet(dt=dt, physics={"drag": False})
    x0, v0 = np.array([0.0, 0.0, 10.0]), np.array([3.0, -1.0, 4.0])
    model, state = single_drop(spec, x0, v0, 1e-3)
    steps = round(1.0 / dt)
    _, state, _ = run(spec, steps, state, model)
    t = steps * dt
    expected = x0 + v0 * t + 0.5 * np.array([0, 0, -G]) * t**2
    assert np.allclose(state.water.position[0], expected, atol=1e-9)
    assert np.allclose(state.water.velocity[0], v0 + np.array([0, 0, -G]) * t, atol=1e-9)


# Gunn & Kinzer (1949): diameter mm -> terminal speed m/s.
GUNN_KINZER = {0.5: 2.06, 1.0: 4.03, 2.0: 6.49}


@pytest.mark.parametrize("diameter_mm", sorted(GUNN_KINZER))
def test_terminal_velocity_matches_gunn_kinzer_within_10_percent(diameter_mm):
    # Rigid-sphere Schiller-Naumann drag; valid for 0.5-2 mm (larger drops flatten and the
    # rigid model over-predicts). Tolerance 10% as the issue states.
    spec = quiet(dt=0.005, duration=6.0, bounds={"min": [-1, -1, -500], "max": [1, 1, 10]})
    model, state = single_drop(spec, [0, 0, 0], [0, 0, 0], diameter_mm / 2000)
    _, state, _ = run(spec, 1000, state, model)
    speed = -state.water.velocity[0, 2]
    assert speed == pytest.approx(GUNN_KINZER[diameter_mm], rel=0.10)


def test_mist_settles_at_the_stokes_velocity():
    # v = rho_w g d^2 / (18 mu) = 1.20 cm/s for d = 20 um; Re ~ 0.013 so the Schiller-Naumann
    # correction is < 1%: tolerance 2%.
    physics = sim.SceneSpec.from_dict({"name": "x", "duration": 1, "dt": 0.01, "max_particles": 1}).physics
    radius, mass = np.array([10e-6]), np.array([998 * 4 / 3 * np.pi * 1e-15])
    velocity, air = np.zeros((1, 3)), np.zeros((1, 3))
    position = np.zeros((1, 3))
    for _ in range(200):
        rate = forces.drag_rate(radius, mass, velocity - air, physics)
        position, velocity = forces.integrate(position, velocity, air, rate, np.array([0, 0, -G]), 0.01)
    stokes = 998 * G * (20e-6) ** 2 / (18 * 1.81e-5)
    assert -velocity[0, 2] == pytest.approx(stokes, rel=0.02)


def test_drag_integrator_is_stable_for_very_stiff_drag():
    # A mist droplet relaxes in ~1 ms; a 10 ms step must not blow up or overshoot.
    position, velocity = np.zeros((1, 3)), np.array([[50.0, 0, 0]])
    new_position, new_velocity = forces.integrate(
        position, velocity, np.zeros((1, 3)), np.array([1e4]), np.zeros(3), 0.01
    )
    assert 0 <= new_velocity[0, 0] < 1e-10
    assert new_position[0, 0] == pytest.approx(50.0 / 1e4, rel=1e-6)  # v0 / lambda


# --- solid impacts -----------------------------------------------------------------------------


def _materials(**fields):
    spec = scene(materials={"m": fields}, solids=[{"kind": "plane", "material": "m"}])
    return solids.compile_solids(spec).materials


def test_head_on_impact_loses_nearly_all_normal_energy_and_grazing_almost_none(rng):
    for law in ("smooth", "bai-gosman"):
        materials = _materials(restitution=law, roughness=0.0, friction=0.0)
        normal = np.array([[0.0, 0.0, 1.0]])
        solid = np.zeros(1, dtype=int)
        head_on, _ = solids.reflect(np.array([[0.0, 0.0, -5.0]]), normal, solid, materials, rng=rng)
        assert np.sum(head_on**2) / 25.0 < 0.04  # <= 4% of the energy left (e = 0.05 or 0.18)
        grazing_angle = np.radians(2.0)
        incoming = 5.0 * np.array([[np.cos(grazing_angle), 0.0, -np.sin(grazing_angle)]])
        grazing, angle = solids.reflect(incoming, normal, solid, materials, rng=rng)
        assert angle[0] == pytest.approx(grazing_angle)
        assert np.sum(grazing**2) / 25.0 > 0.99


def test_bai_gosman_curve_matches_its_published_end_points():
    materials = _materials(restitution="bai-gosman")
    e = solids.restitution(np.array([0.0, np.pi / 2]), np.zeros(2, dtype=int), materials)
    assert e[0] == pytest.approx(0.993)
    assert e[1] == pytest.approx(0.993 - 1.76 * np.pi / 2 + 1.56 * (np.pi / 2) ** 2 - 0.49 * (np.pi / 2) ** 3)
    assert 0.15 < e[1] < 0.2


def test_zero_roughness_gives_a_mirror_reflection(rng):
    materials = _materials(restitution="constant", restitution_value=1.0, roughness=0.0, friction=0.0)
    normal = np.tile([[0.0, 0.6, 0.8]], (100, 1))
    incoming = rng.normal(size=(100, 3))
    incoming -= 2 * np.maximum(np.sum(incoming * normal, 1), 0)[:, None] * normal  # all approaching
    out, _ = solids.reflect(incoming, normal, np.zeros(100, dtype=int), materials, rng=rng)
    mirror = incoming - 2 * np.sum(incoming * normal, 1)[:, None] * normal
    assert np.allclose(out, mirror, atol=1e-12)


def test_kinetic_energy_never_rises_in_an_impact(rng):
    for law in ("smooth", "bai-gosman", "constant"):
        materials = _materials(restitution=law, restitution_value=1.0, roughness=0.8, friction=0.0)
        normal = rng.normal(size=(5000, 3))
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        incoming = rng.normal(size=(5000, 3)) * 8
        incoming -= 2 * np.maximum(np.sum(incoming * normal, 1), 0)[:, None] * normal
        out, _ = solids.reflect(incoming, normal, np.zeros(5000, dtype=int), materials, rng=rng)
        assert np.all(np.sum(out**2, 1) <= np.sum(incoming**2, 1) * (1 + 1e-12))
        assert np.all(np.sum(out * normal, 1) >= -1e-12)  # nothing left heading into the surface


def test_roughness_scatters_reflections(rng):
    materials = _materials(restitution="constant", restitution_value=1.0, roughness=0.3, friction=0.0)
    normal = np.tile([[0.0, 0.0, 1.0]], (2000, 1))
    out, _ = solids.reflect(
        np.tile([[0.0, 0.0, -4.0]], (2000, 1)), normal, np.zeros(2000, dtype=int), materials, rng=rng
    )
    spread = np.degrees(np.arccos(np.clip(out[:, 2] / np.linalg.norm(out, axis=1), -1, 1)))
    assert 10 < np.median(spread) < 60


THIN_SOLIDS = [
    {"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1]},
    {"kind": "rectangle", "center": [0, 0, 0], "u": [2, 0, 0], "v": [0, 2, 0]},
    {"kind": "polygon", "vertices": [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [0, 1.5, 0], [-1, 1, 0]]},
    {"kind": "mesh", "vertices": [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], "triangles": [[0, 1, 2], [0, 2, 3]]},
    {"kind": "heightfield", "origin": [-1, -1, 0], "cell": [0.1, 0.1], "heights": [[0.0] * 21] * 21},
    {"kind": "sphere", "center": [0, 0, -0.5], "radius": 0.5},
]


def _crossed_footprint(water):
    """Rows whose last move crossed z = 0 inside the unit square |x|, |y| < 1."""
    end = water.live("position")
    start = end - water.live("displacement")
    crossing = (start[:, 2] > 0) & (end[:, 2] < 0)
    t = start[:, 2] / np.where(crossing, start[:, 2] - end[:, 2], 1.0)
    at = start + t[:, None] * (end - start)
    return crossing & (np.abs(at[:, 0]) < 1) & (np.abs(at[:, 1]) < 1)


@pytest.mark.parametrize("solid", THIN_SOLIDS, ids=lambda s: s["kind"])
def test_fast_drops_never_tunnel_through_a_thin_solid(solid):
    # 300 m/s at dt = 10 ms is 3 m per step, far more than any solid's thickness (zero).
    spec = quiet(dt=0.01, solids=[solid], physics={"drag": False}, materials={"default": {"split_speed": 1e9}})
    rng = np.random.default_rng(3)
    count = 200
    position = np.column_stack([rng.uniform(-0.3, 0.3, count), rng.uniform(-0.3, 0.3, count), np.full(count, 0.05)])
    velocity = np.column_stack([rng.normal(0, 20, count), rng.normal(0, 20, count), np.full(count, -300.0)])
    model, state = single_drop(spec, position, velocity, 1e-3)
    impacts = 0
    for _ in range(20):
        _, state, events = run(spec, 1, state, model)
        impacts += len(events[0].impacts)
        if solid["kind"] == "sphere":
            distance = np.linalg.norm(state.water.live("position") - [0, 0, -0.5], axis=1)
            assert np.all(distance >= 0.5 + 1e-3 - 1e-9)
        else:
            assert not _crossed_footprint(state.water).any()
    assert impacts >= count


def test_swept_test_finds_the_earliest_of_several_solids():
    spec = quiet(
        solids=[
            {"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "name": "floor"},
            {"kind": "rectangle", "center": [0, 0, 1], "u": [1, 0, 0], "v": [0, 1, 0], "name": "shelf"},
        ]
    )
    compiled = solids.compile_solids(spec)
    hits = solids.first_hits(compiled, np.array([[0.1, 0.1, 2.0]]), np.array([[0.0, 0.0, -4.0]]), np.array([0.01]))
    assert list(hits.rows) == [0]
    assert compiled.names[hits.solid[0]] == "shelf"
    assert hits.fraction[0] == pytest.approx((1.0 - 0.01) / 4.0)
    assert np.allclose(hits.normal[0], [0, 0, 1])


# --- splitting ---------------------------------------------------------------------------------


def test_split_halves_mass_conserves_momentum_and_never_adds_energy():
    spec = quiet(
        physics={"drag": False, "gravity": [0, 0, 0]},
        materials={
            "rock": {
                "restitution": "constant",
                "restitution_value": 0.6,
                "roughness": 0.0,
                "friction": 0.0,
                "split_speed": 3.0,
                "split_spread": 0.5,
            }
        },
        solids=[{"kind": "plane", "material": "rock"}],
    )
    model, state = single_drop(spec, [0, 0, 0.02], [2.0, 0.0, -8.0], 2e-3)
    mass, incoming = state.water.mass[0], np.array([2.0, 0.0, -8.0])
    _, state, events = run(spec, 1, state, model)
    assert len(events[0].splits) == 1 and state.water.count == 2
    water = state.water
    assert np.allclose(water.live("mass"), mass / 2, rtol=1e-15)
    assert water.live("mass").sum() == pytest.approx(mass, rel=1e-15)
    assert np.allclose(water.live("radius"), 2e-3 / 2 ** (1 / 3))
    rebound = np.array([2.0, 0.0, 8.0 * 0.6])
    momentum = (water.live("mass")[:, None] * water.live("velocity")).sum(axis=0)
    assert np.allclose(momentum, mass * rebound, rtol=1e-12, atol=1e-18)
    energy = 0.5 * np.sum(water.live("mass") * np.sum(water.live("velocity") ** 2, axis=1))
    assert energy <= 0.5 * mass * incoming @ incoming
    assert set(water.live("parent_id")) == {events[0].splits.parent_id[0]}
    assert np.all(water.live("state") == sim.ParticleState.SPLIT)


# --- particle-particle -------------------------------------------------------------------------


def _pair(spec, speed, separation=0.01, radius=1e-3):
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    state = sim.spawn_water(
        model,
        state,
        [[-separation / 2, 0, 0], [separation / 2, 0.0002, 0]],
        [[speed / 2, 0, 0], [-speed / 2, 0, 0]],
        radius,
    )
    return model, state


def _momentum(state):
    w = state.water
    return (w.live("mass")[:, None] * w.live("velocity")).sum(axis=0)


def _energy(state):
    w = state.water
    return 0.5 * np.sum(w.live("mass") * np.sum(w.live("velocity") ** 2, axis=1))


FREE = {"physics": {"drag": False, "gravity": [0, 0, 0]}, "mist": {"enabled": False}}


def test_slow_drops_coalesce_conserving_mass_momentum_and_volume():
    spec = scene(collision={"bounce_speed": 1.0}, **FREE)
    model, state = _pair(spec, speed=0.5)
    state = sim.spawn_water(model, state, [[0.0, 0.5, 0.0]], [[0.0, -0.1, 0.0]], 1e-3)  # a bystander
    mass, momentum = state.water.live("mass").sum(), _momentum(state)
    _, state, events = run(spec, 10, state, model)
    assert sum(len(e.pairs) for e in events) == 1
    assert events_outcomes(events) == {sim.PairOutcome.COALESCE: 1}
    assert state.water.count == 2
    assert state.water.live("mass").sum() == pytest.approx(mass, rel=1e-15)
    assert np.allclose(_momentum(state), momentum, rtol=1e-13, atol=1e-20)
    blob = np.flatnonzero(state.water.live("state") == sim.ParticleState.COALESCED)
    assert len(blob) == 1
    assert state.water.radius[blob[0]] == pytest.approx(1e-3 * 2 ** (1 / 3), rel=1e-12)


def events_outcomes(events):
    outcomes = np.concatenate([e.pairs.outcome for e in events])
    values, counts = np.unique(outcomes, return_counts=True)
    return {sim.PairOutcome(v): int(c) for v, c in zip(values, counts)}


def test_fast_drops_bounce_conserving_momentum_without_gaining_energy():
    spec = scene(collision={"bounce_speed": 1.0, "restitution": 0.7}, **FREE)
    model, state = _pair(spec, speed=4.0)
    momentum, energy = _momentum(state), _energy(state)
    _, state, events = run(spec, 5, state, model)
    assert events_outcomes(events) == {sim.PairOutcome.BOUNCE: 1}
    assert state.water.count == 2
    assert np.allclose(_momentum(state), momentum, atol=1e-18)
    assert _energy(state) < energy
    assert state.water.velocity[0, 0] < 0 < state.water.velocity[1, 0]  # moving apart


def test_bounces_in_a_crowd_never_add_energy(rng):
    spec = scene(max_particles=3000, collision={"bounce_speed": 0.0, "restitution": 1.0}, **FREE)
    model, state = sim.build(spec, rng=rng)
    state = sim.spawn_water(model, state, rng.uniform(-0.05, 0.05, (2000, 3)), rng.normal(0, 2, (2000, 3)), 2e-3)
    momentum, energy = _momentum(state), _energy(state)
    _, state, events = run(spec, 5, state, model)
    assert sum(len(e.pairs) for e in events) > 100
    assert np.allclose(_momentum(state), momentum, atol=1e-12)
    assert _energy(state) <= energy * (1 + 1e-12)


def test_chains_of_slow_contacts_merge_into_one_blob():
    spec = scene(collision={"bounce_speed": 5.0}, **FREE)
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    # Five drops in a row, each closing on its neighbour.
    positions = np.column_stack([np.arange(5) * 0.0025, np.zeros(5), np.zeros(5)])
    velocities = np.column_stack([-(np.arange(5) - 2) * 0.3, np.zeros(5), np.zeros(5)])
    state = sim.spawn_water(model, state, positions, velocities, 1e-3)
    mass, momentum = state.water.live("mass").sum(), _momentum(state)
    _, state, events = run(spec, 1, state, model)
    assert state.water.count == 1
    assert events[0].merged_count == 4
    assert state.water.mass[0] == pytest.approx(mass, rel=1e-15)
    assert np.allclose(_momentum(state), momentum, atol=1e-20)


def test_weber_criterion_separates_at_the_critical_weber_number():
    # We = rho U^2 D / sigma; with D = 2 mm the critical We = 19 is U = 0.834 m/s.
    critical_speed = np.sqrt(19 * 0.0728 / (998 * 2e-3))
    for speed, outcome in (
        (0.8 * critical_speed, sim.PairOutcome.COALESCE),
        (1.25 * critical_speed, sim.PairOutcome.BOUNCE),
    ):
        spec = scene(collision={"criterion": "weber", "weber_critical": 19.0}, **FREE)
        model, state = _pair(spec, speed=speed)
        _, _, events = run(spec, 5, state, model)
        assert events_outcomes(events) == {outcome: 1}


def test_localisation_catches_drops_that_cross_within_one_step():
    # Closing at 20 m/s with dt = 4 ms: 8 cm per step against a 1 cm gap. A search bounded
    # only by the start positions would miss this contact.
    spec = scene(collision={"bounce_speed": 1.0}, **FREE)
    model, state = _pair(spec, speed=20.0, separation=0.01)
    _, _, events = run(spec, 1, state, model)
    assert len(events[0].pairs) == 1


def test_mist_does_not_collide_with_mist():
    spec = scene(**FREE)
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    assert state.mist.count == 0  # mist lives in its own arrays, never in the pair search
    _, state, events = run(spec, 3, state, model)
    assert all(len(e.pairs) == 0 for e in events)


# --- wind and mist -----------------------------------------------------------------------------


def test_dense_water_masks_the_wind_and_a_lone_drop_is_blown_away():
    wind = {
        "kind": "uniform",
        "direction": [1, 0, 0],
        "speed": 8.0,
        "shield_width": 0.05,
        "shield_depth": 0.02,
        "shield_count": 4.0,
    }
    spec = quiet(winds=[wind], physics={"gravity": [0, 0, 0]})
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    # A 7 x 7 sheet (1 cm spacing) facing the wind, and a lone drop 1 m away.
    grid = np.stack(np.meshgrid(np.arange(7) * 0.01 + 0.0025, np.arange(7) * 0.01 + 0.0025), -1).reshape(-1, 2)
    sheet = np.column_stack([np.full(len(grid), 0.001), grid])
    state = sim.spawn_water(model, state, np.vstack([sheet, [[0.001, 1.0, 1.0]]]), np.zeros((50, 3)), 1e-3)
    _, state, _ = run(spec, 50, state, model)
    sheet_drift = state.water.position[:49, 0].mean()
    lone_drift = state.water.position[49, 0]
    assert lone_drift > 3 * sheet_drift > 0


def test_shield_factor_follows_the_chosen_law():
    points = np.zeros((9, 3))  # nine drops in one cell: eight neighbours each
    wind = forces.compile_wind(
        sim.SceneSpec.from_dict({"name": "x", "duration": 1, "dt": 0.01, "max_particles": 1, "winds": [{}]}).winds[0],
        1.0,
        rng=np.random.default_rng(0),
    )
    assert np.allclose(forces.shield_factor(wind, points), 1 / (1 + 8 / 4.0))


def test_gusts_vary_smoothly_and_stay_within_their_amplitude():
    spec = scene(winds=[{"kind": "gust", "speed": 10.0, "gust": 0.5, "gust_period": 0.5}], duration=5.0)
    model, _ = sim.build(spec, rng=np.random.default_rng(4))
    times = np.linspace(0, 5, 2001)
    factors = np.array([forces.gust_factor(model.winds[0], t) for t in times])
    assert factors.min() >= 0.5 - 1e-12 and factors.max() <= 1.5 + 1e-12
    assert factors.std() > 0.05
    assert np.abs(np.diff(factors)).max() < 0.02  # no jumps between 2.5 ms samples


def test_region_wind_acts_only_inside_its_box():
    spec = scene(
        winds=[
            {"kind": "region", "direction": [0, 0, 1], "speed": 2.0, "region_min": [0, 0, 0], "region_max": [1, 1, 1]}
        ]
    )
    model, _ = sim.build(spec, rng=np.random.default_rng(0))
    inside_outside = forces.wind_velocity(model.winds[0], np.array([[0.5, 0.5, 0.5], [2.0, 0.5, 0.5]]), 0.0)
    assert np.allclose(inside_outside, [[0, 0, 2.0], [0, 0, 0]])


def test_mist_rises_in_an_updraft():
    # A fast jet sheds mist (speed cause) inside a 3 m/s updraft; mist feels the full wind.
    spec = scene(
        duration=1.5,
        max_particles=5000,
        collision={"enabled": False},
        mist={"speed_threshold": 5.0, "speed_rate": 20.0, "entrainment": 0.0, "turbulence": 0.05, "lifetime": 3.0},
        emitters=[
            {
                "kind": "nozzle",
                "position": [0, 0, 1],
                "direction": [1, 0, 0],
                "speed": 9.0,
                "rate": 400,
                "spread_deg": 1,
            }
        ],
        winds=[
            {
                "kind": "region",
                "direction": [0, 0, 1],
                "speed": 3.0,
                "region_min": [-1, -2, 0],
                "region_max": [20, 2, 6],
                "shield_law": "none",
            }
        ],
    )
    _, state, events = run(spec, 300)
    assert sum(int(np.sum(e.mist.cause == sim.MistCause.SPEED)) for e in events) > 100
    mist = state.mist
    assert mist.count > 100
    assert np.mean(mist.live("velocity")[:, 2]) > 2.0
    old = mist.live("age") > 0.5
    assert np.mean(mist.live("position")[old, 2]) > 1.5  # born near z = 1, carried up


def test_mist_swells_then_contracts_and_expires():
    spec = scene(
        duration=3.0,
        mist={"speed_threshold": 1.0, "speed_rate": 50.0, "lifetime": 1.0, "lifetime_jitter": 0.0, "swell": 2.0},
        collision={"enabled": False},
        emitters=[{"kind": "nozzle", "position": [0, 0, 1], "speed": 3.0, "rate": 100, "stop": 0.1}],
        physics={"gravity": [0, 0, 0]},
        bounds={"min": [-5, -5, -5], "max": [5, 5, 2.3]},  # the water leaves after ~0.43 s
    )
    model, state, events = run(spec, 100)
    mist = state.mist
    base = model.water_radius(mist.live("mass"))
    expected = base * (1 + 2.0 * np.sin(np.pi * mist.live("age") / 1.0))
    assert np.allclose(mist.live("radius"), expected)
    _, state, later = run(spec, 400, state, model)  # to 2 s: every puff has expired
    assert state.mist.count == 0
    assert sum(int(e.removed_count[sim.Removal.EXPIRED]) for e in events + later) > 0
