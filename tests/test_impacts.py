"""Drops meeting solids (sim.impacts, sim.solids): restitution by angle, the perturbed normal,
Coulomb friction, sliding, splitting, and swept tests that nothing escapes."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import quiet, run, scene, spawn

import sim
from sim import contacts, impacts, solids

G = 9.81
NORMAL_UP = np.array([[0.0, 0.0, 1.0]])


def materials(**fields) -> impacts.Materials:
    spec = scene(materials={"m": fields}, solids=[{"kind": "plane", "material": "m"}])
    return impacts.compile_materials([spec.material("m")])


def reflect(velocity, material, rng, normal=NORMAL_UP):
    velocity = np.atleast_2d(np.asarray(velocity, dtype=float))
    normal = np.broadcast_to(normal, velocity.shape)
    return impacts.reflect(
        velocity, normal, np.zeros(len(velocity), dtype=int), material, rng.standard_normal(normal.shape)
    )


# --- restitution by incidence angle ----------------------------------------------------------


def test_smooth_restitution_falls_from_grazing_to_head_on():
    # e(theta) = head_on + (grazing - head_on) cos^2(theta).
    material = materials(restitution="smooth", restitution_grazing=0.9, restitution_head_on=0.1)
    angle = np.array([0.0, np.pi / 4, np.pi / 2])
    e = impacts.restitution(angle, np.zeros(3, dtype=int), material)
    assert np.allclose(e, 0.1 + 0.8 * np.cos(angle) ** 2)


def test_bai_gosman_and_constant_restitution():
    # Bai & Gosman: 0.993 - 1.76 theta + 1.56 theta^2 - 0.49 theta^3 (0.993 grazing, ~0.18 head-on).
    angle = np.array([0.0, 0.5, np.pi / 2])
    e = impacts.restitution(angle, np.zeros(3, dtype=int), materials(restitution="bai-gosman"))
    assert np.allclose(e, 0.993 - 1.76 * angle + 1.56 * angle**2 - 0.49 * angle**3)
    assert 0.15 < e[2] < 0.2
    constant = impacts.restitution(
        angle, np.zeros(3, dtype=int), materials(restitution="constant", restitution_value=0.4)
    )
    assert np.allclose(constant, 0.4)


def test_head_on_impact_loses_nearly_all_normal_energy_and_grazing_almost_none(rng):
    for law in ("smooth", "bai-gosman"):
        material = materials(restitution=law, roughness=0.0, friction=0.0)
        head_on, _ = reflect([0.0, 0.0, -5.0], material, rng)
        assert np.sum(head_on**2) / 25.0 < 0.04  # <= 4 % of the energy left (e = 0.05 or 0.18)
        grazing_angle = np.radians(2.0)
        grazing, angle = reflect(5.0 * np.array([np.cos(grazing_angle), 0.0, -np.sin(grazing_angle)]), material, rng)
        assert angle[0] == pytest.approx(grazing_angle)
        assert np.sum(grazing**2) / 25.0 > 0.99


def test_zero_roughness_gives_a_mirror_reflection(rng):
    material = materials(restitution="constant", restitution_value=1.0, roughness=0.0, friction=0.0)
    normal = np.tile([[0.0, 0.6, 0.8]], (100, 1))
    incoming = rng.normal(size=(100, 3))
    incoming -= 2 * np.maximum(np.sum(incoming * normal, 1), 0)[:, None] * normal  # all approaching
    out, _ = reflect(incoming, material, rng, normal)
    assert np.allclose(out, incoming - 2 * np.sum(incoming * normal, 1)[:, None] * normal, atol=1e-12)


def test_kinetic_energy_never_rises_in_an_impact(rng):
    for law in ("smooth", "bai-gosman", "constant"):
        material = materials(restitution=law, restitution_value=1.0, roughness=0.8, friction=0.3)
        normal = rng.normal(size=(5000, 3))
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        incoming = rng.normal(size=(5000, 3)) * 8
        incoming -= 2 * np.maximum(np.sum(incoming * normal, 1), 0)[:, None] * normal
        out, _ = reflect(incoming, material, rng, normal)
        assert np.all(np.sum(out**2, 1) <= np.sum(incoming**2, 1) * (1 + 1e-12))
        assert np.all(np.sum(out * normal, 1) >= -1e-12)  # nothing left heading into the surface


def test_roughness_scatters_reflections(rng):
    material = materials(restitution="constant", restitution_value=1.0, roughness=0.3, friction=0.0)
    out, _ = reflect(np.tile([[0.0, 0.0, -4.0]], (2000, 1)), material, rng)
    spread = np.degrees(np.arccos(np.clip(out[:, 2] / np.linalg.norm(out, axis=1), -1, 1)))
    assert 10 < np.median(spread) < 60


def test_a_perturbed_normal_never_turns_too_far_or_along_the_drop(rng):
    # Tilted normals that lean more than acos(0.2) ~ 78 deg off the true one, or face along the
    # incoming velocity, are replaced by the true normal; the rest are kept as drawn.
    normal = np.tile(NORMAL_UP, (20000, 1))
    velocity = np.tile([[3.0, 0.0, -1.0]], (20000, 1))
    tilted = impacts.perturbed_normals(normal, np.full(20000, 2.0), velocity, rng.standard_normal(normal.shape))
    kept = ~np.all(tilted == normal, axis=1)
    assert 0.2 < kept.mean() < 0.9  # both happen at this roughness
    assert np.all(tilted[kept, 2] >= impacts.SMALLEST_TILT_COSINE)
    assert np.all(np.sum(tilted[kept] * velocity[kept], axis=1) < 0)
    assert tilted[kept, 2].min() < impacts.SMALLEST_TILT_COSINE + 0.05  # the guard is no stricter
    assert np.allclose(np.linalg.norm(tilted, axis=1), 1.0)


# --- friction and sliding --------------------------------------------------------------------


@pytest.mark.parametrize(("friction", "tangential"), [(0.1, 4.0 - 0.1 * 1.5 * 2.0), (2.0, 0.0)])
def test_coulomb_friction_at_an_impact(rng, friction, tangential):
    # Tangential impulse <= friction x normal impulse (1 + e) v_n: here v_t = 4, v_n = 2,
    # e = 0.5, so v_t' = 4 - friction * 3 (and it stops, never reverses, when friction * 3 > 4).
    material = materials(restitution="constant", restitution_value=0.5, roughness=0.0, friction=friction)
    out, _ = reflect([4.0, 0.0, -2.0], material, rng)
    assert out[0] == pytest.approx([tangential, 0.0, 1.0])


def slope(angle_deg: float, friction: float, dt: float, seconds: float):
    """A drop let go at rest on a plane sloping down towards +x; returns (model, state, steps)."""
    theta = np.radians(angle_deg)
    normal = np.array([np.sin(theta), 0.0, np.cos(theta)])
    spec = quiet(
        dt=dt,
        physics={"drag": False},
        materials={"rock": {"friction": friction}},
        solids=[{"kind": "plane", "point": [0, 0, 0], "normal": normal.tolist(), "material": "rock"}],
    )
    model, state = spawn(spec, normal * (1e-3 + 2e-6), [0, 0, 0], 1e-3)
    steps = round(seconds / dt)
    _, state, events = run(spec, steps, state, model)
    return state, events, steps * dt


@pytest.mark.parametrize("friction", [0.0, 0.3, 0.5])
@pytest.mark.parametrize("dt", [0.004, 0.002])
def test_friction_brakes_a_drop_sliding_down_a_slope(friction, dt):
    # Sliding on a slope of 30 deg: each step the surface removes the normal speed g cos(a) dt
    # that gravity added and friction takes friction times that from the tangential speed, so
    # v(t) = g (sin a - friction cos a) t, exactly at every step (no O(dt) error in the speed).
    state, events, t = slope(30.0, friction, dt, 1.0)
    theta = np.radians(30.0)
    expected = G * (np.sin(theta) - friction * np.cos(theta)) * t
    assert np.linalg.norm(state.water.velocity[0]) == pytest.approx(expected, rel=1e-9)
    assert sum(len(e.impacts) for e in events) == 0  # sliding is not an impact


@pytest.mark.parametrize(("slide_speed", "impacts"), [(0.25, 0), (0.1, 1)])
def test_slow_contacts_slide_and_faster_ones_impact(slide_speed, impacts):
    # A drop meeting a plate at 0.2 m/s along the normal slides below slide_speed (its normal
    # velocity removed, no impact) and impacts above it.
    spec = quiet(
        physics={"drag": False, "gravity": [0, 0, 0]},
        materials={"m": {"slide_speed": slide_speed}},
        solids=[{"kind": "plane", "material": "m"}],
    )
    model, state = spawn(spec, [0, 0, 1e-3 + 2e-4], [1.0, 0, -0.2], 1e-3)
    _, state, events = run(spec, 1, state, model)
    assert len(events[0].impacts) == impacts
    if not impacts:
        assert state.water.velocity[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_friction_holds_a_drop_on_a_gentle_slope():
    # friction cos(a) > sin(a): the drop never starts to slide (and is not pushed uphill).
    state, _, _ = slope(10.0, 0.5, 0.004, 1.0)
    assert np.linalg.norm(state.water.velocity[0]) < 1e-12


# --- swept tests: nothing passes through a solid ----------------------------------------------


THIN_SOLIDS = [
    {"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1]},
    {"kind": "rectangle", "center": [0, 0, 0], "u": [2, 0, 0], "v": [0, 2, 0]},
    {"kind": "polygon", "vertices": [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [0, 1.5, 0], [-1, 1, 0]]},
    {"kind": "mesh", "vertices": [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], "triangles": [[0, 1, 2], [0, 2, 3]]},
    {"kind": "heightfield", "origin": [-1, -1, 0], "cell": [0.1, 0.1], "heights": [[0.0] * 21] * 21},
    {"kind": "sphere", "center": [0, 0, -0.5], "radius": 0.5},
]


def crossed_footprint(water):
    """Rows whose last move crossed z = 0 inside the unit square |x|, |y| < 1."""
    end = water.live("position")
    start = end - water.live("displacement")
    crossing = (start[:, 2] > 0) & (end[:, 2] < 0)
    t = start[:, 2] / np.where(crossing, start[:, 2] - end[:, 2], 1.0)
    at = start + t[:, None] * (end - start)
    return crossing & (np.abs(at[:, 0]) < 1) & (np.abs(at[:, 1]) < 1)


def below_footprint(water, solid):
    position = water.live("position")
    if solid["kind"] == "sphere":
        return np.linalg.norm(position - [0, 0, -0.5], axis=1) < 0.5 + water.live("radius") - 1e-9
    return (position[:, 2] < 0) & (np.abs(position[:, 0]) < 0.9) & (np.abs(position[:, 1]) < 0.9)


@pytest.mark.parametrize("solid", THIN_SOLIDS, ids=lambda s: s["kind"])
def test_fast_drops_never_tunnel_through_a_thin_solid(solid):
    # 300 m/s at dt = 10 ms is 3 m per step, far more than any solid's thickness (zero).
    spec = quiet(dt=0.01, solids=[solid], physics={"drag": False}, materials={"default": {"split_speed": 1e9}})
    rng = np.random.default_rng(3)
    count = 200
    position = np.column_stack([rng.uniform(-0.3, 0.3, count), rng.uniform(-0.3, 0.3, count), np.full(count, 0.05)])
    velocity = np.column_stack([rng.normal(0, 20, count), rng.normal(0, 20, count), np.full(count, -300.0)])
    model, state = spawn(spec, position, velocity, 1e-3)
    impacts_seen = 0
    for _ in range(20):
        _, state, events = run(spec, 1, state, model)
        impacts_seen += len(events[0].impacts)
        assert not below_footprint(state.water, solid).any()
        if solid["kind"] != "sphere":
            assert not crossed_footprint(state.water).any()
    assert impacts_seen >= count


@pytest.mark.parametrize("rounds", [0, 1])
def test_when_the_contact_rounds_run_out_drops_stop_at_the_surface(monkeypatch, rounds):
    # The last contacts of a step leave their drops (and split halves) at the surface for the
    # rest of the step rather than letting them move on untested.
    monkeypatch.setattr(contacts, "MAX_ROUNDS", rounds)
    plate = {"kind": "rectangle", "center": [0, 0, 0], "u": [2, 0, 0], "v": [0, 2, 0], "material": "rock"}
    spec = quiet(
        dt=0.01,
        physics={"drag": False},
        materials={"rock": {"split_speed": 10.0}},
        solids=[plate, {**plate, "center": [0, 0, 0.5]}],
    )
    rng = np.random.default_rng(5)
    position = np.column_stack([rng.uniform(-0.3, 0.3, 100), rng.uniform(-0.3, 0.3, 100), np.full(100, 0.25)])
    velocity = np.column_stack([rng.normal(0, 5, 100), rng.normal(0, 5, 100), rng.choice([-300.0, 300.0], 100)])
    model, state = spawn(spec, position, velocity, 1e-3)
    for _ in range(10):
        _, state, _ = run(spec, 1, state, model)
        z = state.water.live("position")[:, 2]
        inside = (np.abs(state.water.live("position")[:, :2]) < 0.9).all(axis=1)
        assert np.all((z[inside] > 0) & (z[inside] < 0.5)), z[inside].min()
    assert state.water.count > 100  # split halves among them


@pytest.mark.parametrize("speed", [30.0, 300.0])
def test_new_drops_meet_the_solids_in_their_first_flight(speed):
    # A nozzle 0.1 m above a plate: a drop launched during a step flies only from its launch
    # moment, and that first flight is swept against the solids like any other. At 300 m/s a
    # drop needs 0.33 ms, so those launched in the first 1 - 0.1 / (300 dt) = 92 % of the step
    # strike in it (binomial, 500 drops: 458 +- 3 sigma = 19).
    plate = {"kind": "rectangle", "center": [0, 0, 0], "u": [2, 0, 0], "v": [0, 2, 0]}
    nozzle = {"kind": "nozzle", "position": [0, 0, 0.1], "direction": [0, 0, -1], "speed": speed, "spread_deg": 5}
    dt = 0.004
    spec = quiet(dt=dt, max_particles=1000, solids=[plate], emitters=[{**nozzle, "rate": 500 / dt, "stop": dt}])
    _, state, events = run(spec, 30)
    assert sum(e["emitted"] for e in events) == 500
    assert state.water.count == 500 and not below_footprint(state.water, plate).any()
    assert sum(len(e.impacts) for e in events) >= 500
    if speed > 100:
        assert len(events[0].impacts) == pytest.approx(500 * (1 - 0.1 / (speed * dt)), abs=19)


def test_a_new_drop_is_where_its_launch_flight_takes_it():
    # Launched at a moment inside the step with velocity v0, a drop flies for the rest of the
    # step T (its age): x = x0 + v0 T + g T^2 / 2, so its drawn displacement is v T - g T^2 / 2
    # with v = v0 + g T its velocity at the end of the step (drag off: exact).
    spec = quiet(
        physics={"drag": False}, max_particles=500, emitters=[{"kind": "nozzle", "position": [0, 0, 1], "rate": 1e5}]
    )
    _, state, _ = run(spec, 1)
    water, g = state.water, np.array([0, 0, -G])
    flight = water.live("age")[:, None]
    assert 0 < flight.min() and flight.max() <= spec.dt
    expected = water.live("velocity") * flight - 0.5 * g * flight**2
    assert np.allclose(water.live("displacement"), expected, atol=1e-12)


def test_a_drop_glancing_off_a_sphere_reflects_about_its_surface_normal():
    # A 1 mm drop moving along -z, 0.1 m off the axis of a sphere of radius 0.5 at the origin:
    # it touches where its centre is R + r from the sphere's centre, and (e = 1, no roughness,
    # no friction) leaves mirrored about the normal there.
    spec = quiet(
        dt=0.01,
        physics={"drag": False, "gravity": [0, 0, 0]},
        materials={"m": {"restitution": "constant", "restitution_value": 1.0, "roughness": 0.0, "friction": 0.0}},
        solids=[{"kind": "sphere", "center": [0, 0, 0], "radius": 0.5, "material": "m"}],
    )
    model, state = spawn(spec, [0.1, 0, 0.51], [0, 0, -3.0], 1e-3)
    _, state, events = run(spec, 1, state, model)
    reach = 0.5 + 1e-3
    contact = np.array([0.1, 0.0, np.sqrt(reach**2 - 0.01)])
    normal = contact / reach
    assert np.allclose(events[0].impacts.position[0], contact, atol=1e-9)
    assert np.allclose(events[0].impacts.normal[0], normal, atol=1e-9)
    incoming = np.array([0, 0, -3.0])
    assert np.allclose(state.water.velocity[0], incoming - 2 * incoming.dot(normal) * normal, atol=1e-9)


SLOPE, LIFT = 0.3, 0.1  # the flat solids below lie in the plane z = LIFT + SLOPE x
L_SHAPE = [[-1, -1], [1, -1], [1, 0], [0, 0], [0, 1], [-1, 1]]  # concave: no surface where x, y > 0
TILTED = {
    "plane": {"kind": "plane", "point": [0, 0, LIFT], "normal": [-SLOPE, 0, 1]},
    "rectangle": {"kind": "rectangle", "center": [0, 0, LIFT], "u": [2, 0, 2 * SLOPE], "v": [0, 2, 0]},
    "polygon": {"kind": "polygon", "vertices": [[x, y, LIFT + SLOPE * x] for x, y in L_SHAPE]},
    "mesh": {
        "kind": "mesh",
        "vertices": [[x, y, LIFT + SLOPE * x] for x, y in [[-1, -1], [1, -1], [1, 1], [-1, 1]]],
        "triangles": [[0, 1, 2], [0, 2, 3]],
    },
    "heightfield": {  # 21 x 21 nodes: 800 triangles, culled through a tree over their centroids
        "kind": "heightfield",
        "origin": [-1, -1, LIFT],
        "cell": [0.1, 0.1],
        "heights": [[SLOPE * (-1 + 0.1 * col) for col in range(21)] for _ in range(21)],
    },
}


@pytest.mark.parametrize("name", sorted(TILTED))
def test_swept_tests_find_the_exact_contact_on_flat_solids(name):
    # A drop of radius r at height h above the plane z = LIFT + SLOPE x (h measured along the
    # unit normal n) moving by d touches it when h + f d.n = r: f = (h - r) / (-d.n), at
    # x0 + f d, with the normal facing the drop; from below too, for two-sided solids. Paths
    # that stop short, or pass outside the outline (and the notch of the L-shaped polygon),
    # touch nothing.
    compiled = solids.compile_solids(quiet(solids=[TILTED[name]]))
    normal = np.array([-SLOPE, 0.0, 1.0]) / np.hypot(SLOPE, 1.0)
    rng = np.random.default_rng(7)
    count, radius = 200, np.full(200, 2e-3)
    xy = rng.uniform(-0.9, 0.9, (count, 2))
    if name == "polygon":
        xy = xy[~((xy[:, 0] > -0.02) & (xy[:, 1] > -0.02))][:100]  # clear of the notch
        radius = radius[: len(xy)]
    on_plane = np.column_stack([xy, LIFT + SLOPE * xy[:, 0]])
    height = rng.uniform(0.01, 0.05, len(xy))
    sides = [1.0] if name == "plane" else [1.0, -1.0]
    for side in sides:
        start = on_plane + side * height[:, None] * normal
        path = -side * rng.uniform(1.2, 3.0, len(xy))[:, None] * height[:, None] * normal
        drift = rng.normal(0, 0.005, path.shape)
        path += drift - (drift @ normal)[:, None] * normal  # along the surface: the approach is as set
        hits = solids.first_hits(compiled, start, path, radius)
        assert list(hits.rows) == list(range(len(xy)))
        approach = -side * path @ normal
        fraction = (height - radius) / approach
        assert np.allclose(hits.fraction, fraction, atol=1e-9)
        assert np.allclose(hits.contact, start + fraction[:, None] * path, atol=1e-9)
        assert np.allclose(hits.normal, side * normal, atol=1e-9)
        short = solids.first_hits(compiled, start, 0.9 * fraction[:, None] * path, radius)
        assert len(short.rows) == 0
    if name != "plane":
        outside = np.column_stack([rng.uniform(1.05, 1.5, 50), rng.uniform(-0.9, 0.9, 50)])
        if name == "polygon":
            outside = np.vstack([outside, rng.uniform(0.05, 0.95, (50, 2))])  # over the notch
        start = np.column_stack([outside, LIFT + SLOPE * outside[:, 0] + 0.05])
        path = np.tile([0.0, 0.0, -0.1], (len(start), 1))
        assert len(solids.first_hits(compiled, start, path, np.full(len(start), 2e-3)).rows) == 0


def test_a_triangle_is_met_inside_its_outline_only_even_by_paths_ending_above_it():
    # One triangle (0, 0), (1, 0), (0, 1) at z = 0, drops of r = 2 mm falling 8.5 mm from
    # z = 10 mm: their paths end 1.5 mm above the plane, yet touch it (at 8 / 8.5 of the path)
    # where the centre is over the triangle, and not over the other half of its bounding box.
    mesh = {"kind": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "triangles": [[0, 1, 2]]}
    compiled = solids.compile_solids(quiet(solids=[mesh]))
    over = np.array([[0.2, 0.2, 0.01], [0.45, 0.45, 0.01], [0.8, 0.8, 0.01], [0.55, 0.55, 0.01]])
    hits = solids.first_hits(compiled, over, np.tile([0.0, 0.0, -0.0085], (4, 1)), np.full(4, 2e-3))
    assert list(hits.rows) == [0, 1]
    assert np.allclose(hits.fraction, 8.0 / 8.5)


def test_a_drop_already_touching_a_surface_is_met_at_once_and_put_back_on_it():
    # A drop whose centre starts within r of a surface (or past it) touches it at fraction 0,
    # at the point r from the surface along the normal.
    for spec in (TILTED["plane"], TILTED["rectangle"], {"kind": "sphere", "center": [0, 0, 0], "radius": 0.5}):
        compiled = solids.compile_solids(quiet(solids=[spec]))
        if spec["kind"] == "sphere":
            normal, surface = np.array([0.0, 0.6, 0.8]), 0.5 * np.array([0.0, 0.6, 0.8])
        else:
            normal = np.array([-SLOPE, 0.0, 1.0]) / np.hypot(SLOPE, 1.0)
            surface = np.array([0.2, 0.1, LIFT + SLOPE * 0.2])
        start = surface + 0.5e-3 * normal  # r = 2 mm: 1.5 mm too deep
        hits = solids.first_hits(compiled, start[None], np.array([[0.0, 0.0, -0.01]]), np.array([2e-3]))
        assert hits.fraction[0] == 0.0
        assert np.allclose(hits.contact[0], surface + 2e-3 * normal, atol=1e-9)
        assert np.allclose(hits.normal[0], normal, atol=1e-9)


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


def test_each_drop_keeps_its_earliest_offered_hit_and_ties_go_to_the_first_solid(rng):
    """Of the hits several solids offer a drop, the earliest fraction wins; among equal
    fractions the solid offered first (solids are tested in the scene's order); a drop no
    solid offered is not hit. Checked against every drop's offers one by one."""
    found = solids.sweep._Candidates()
    offers: dict[int, list[tuple[float, int]]] = {}
    for solid in range(4):
        rows = np.sort(rng.choice(200, 120, replace=False))
        fraction = rng.choice([0.0, 0.25, 0.5, 0.75], len(rows))  # many ties
        found.offer(rows, fraction, rng.normal(size=(len(rows), 3)), solid, rng.normal(size=(len(rows), 3)))
        for row, f in zip(rows, fraction):
            offers.setdefault(int(row), []).append((float(f), solid))
    hits = found.earliest()
    assert list(hits.rows) == sorted(offers)
    for row, f, solid in zip(hits.rows, hits.fraction, hits.solid):
        first = min(offers[int(row)], key=lambda offer: offer[0])  # min keeps the first of equals
        assert (f, solid) == first
        part = found.parts[solid]
        assert np.array_equal(hits.contact[hits.rows == row][0], part[4][part[0] == row][0])


# --- splitting ---# --- splitting -------------------------------------------------------------------------------


def split_once(incoming, *, restitution=0.6, spread=0.5, split_speed=3.0, radius=2e-3, min_radius=2.5e-4):
    spec = quiet(
        physics={"drag": False, "gravity": [0, 0, 0]},
        materials={
            "rock": {
                "restitution": "constant",
                "restitution_value": restitution,
                "roughness": 0.0,
                "friction": 0.0,
                "split_speed": split_speed,
                "split_spread": spread,
                "split_min_radius": min_radius,
            }
        },
        solids=[{"kind": "plane", "material": "rock"}],
    )
    model, state = spawn(spec, [0, 0, radius + 1e-3], incoming, radius)
    _, after, events = run(spec, 1, state, model)
    return state, after, events[0]


def test_split_halves_mass_conserves_momentum_and_never_adds_energy():
    before, state, events = split_once([2.0, 0.0, -8.0])
    mass = before.water.mass[0]
    assert len(events.splits) == 1 and state.water.count == 2
    water = state.water
    assert np.allclose(water.live("mass"), mass / 2, rtol=1e-15)
    assert water.live("mass").sum() == pytest.approx(mass, rel=1e-15)
    assert np.allclose(water.live("radius"), 2e-3 / 2 ** (1 / 3))
    rebound = np.array([2.0, 0.0, 8.0 * 0.6])
    momentum = (water.live("mass")[:, None] * water.live("velocity")).sum(axis=0)
    assert np.allclose(momentum, mass * rebound, rtol=1e-12, atol=1e-18)
    energy = 0.5 * np.sum(water.live("mass") * np.sum(water.live("velocity") ** 2, axis=1))
    assert energy <= 0.5 * mass * 68.0
    assert set(water.live("parent_id")) == {events.splits.parent_id[0]}
    assert np.all(water.live("state") == sim.ParticleState.SPLIT)


@pytest.mark.parametrize(
    ("restitution", "spread", "separation"),
    # |v_a - v_b| = 2 min(spread |v_out|, sqrt(|v_in|^2 - |v_out|^2)) with v_in = (2, 0, -8):
    # e = 0.6: v_out = (2, 0, 4.8), |v_out| = 5.2, spare sqrt(68 - 27.04) = 6.4;
    # e = 0.95: v_out = (2, 0, 7.6), spare sqrt(68 - 61.76) = 2.498 (energy-limited).
    # e = 0.997: spare sqrt(68 - 4 - 63.617...) = 0.619 (energy-limited, below 1 m/s).
    [
        (0.6, 0.5, 2 * 2.6),
        (0.6, 1.0, 2 * 5.2),
        (0.95, 0.5, 2 * np.sqrt(68 - 61.76)),
        (0.997, 0.5, 2 * np.sqrt(64 - (8 * 0.997) ** 2)),
    ],
)
def test_split_children_separate_along_the_surface_at_the_split_spread(restitution, spread, separation):
    before, state, events = split_once([2.0, 0.0, -8.0], restitution=restitution, spread=spread)
    a, b = state.water.live("velocity")
    assert np.linalg.norm(a - b) == pytest.approx(separation, rel=1e-12)
    assert (a - b)[2] == pytest.approx(0.0, abs=1e-12)  # along the surface
    # They split off at the impact (its moment and place), a child radius either side of it.
    assert events.splits.time[0] == pytest.approx(events.impacts.time[0], abs=1e-15)
    moment = events.splits.time[0]
    child = 2e-3 / 2 ** (1 / 3)
    at_split = state.water.live("position") - (before.time + 0.004 - moment) * state.water.live("velocity")
    assert np.linalg.norm(at_split[0] - at_split[1]) == pytest.approx(2 * child, rel=1e-9)
    assert np.allclose(at_split.mean(axis=0), events.splits.position[0], atol=1e-12)


def test_only_fast_impacts_of_large_enough_drops_split():
    # split_speed 3 m/s and split_min_radius 0.25 mm.
    assert len(split_once([0.0, 0.0, -2.9])[2].splits) == 0
    assert len(split_once([0.0, 0.0, -3.1])[2].splits) == 1
    assert len(split_once([0.0, 0.0, -8.0], radius=0.2e-3)[2].splits) == 0
    assert len(split_once([0.0, 0.0, -8.0], radius=0.3e-3)[2].splits) == 1


def between_two_walls(restitution: float, speed: float = 20.0):
    """A 1 mm drop at 20 m/s between two walls 1 cm apart (no gravity, no drag), at dt = 10 ms:
    its centre crosses the 8 mm between the walls' reaches 25 times a step."""
    walls = {"restitution": "constant", "restitution_value": restitution, "roughness": 0.0, "friction": 0.0}
    spec = quiet(
        dt=0.01,
        duration=0.5,
        physics={"gravity": [0, 0, 0], "drag": False},
        materials={"wall": walls},
        solids=[
            {"kind": "plane", "point": [-0.005, 0, 0], "normal": [1, 0, 0], "material": "wall"},
            {"kind": "plane", "point": [0.005, 0, 0], "normal": [-1, 0, 0], "material": "wall"},
        ],
    )
    return spec, *spawn(spec, [[0.0, 0, 0]], [[speed, 0, 0]], 1e-3)


def test_a_drop_between_two_walls_meets_them_as_often_as_its_path_does():
    """More contacts in a step than the step's rounds of pairs: the drop goes on meeting the
    walls alone. At 20 m/s over 0.5 s its centre travels 10 m, the first wall 4 mm away and
    then one every 8 mm: floor((10 - 0.004) / 0.008) + 1 = 1250 impacts, none cut short, and
    with restitution 1 it keeps its speed and stays between the walls."""
    spec, model, state = between_two_walls(1.0)
    _, state, events = run(spec, 50, state, model)
    assert sum(e["impacts"] for e in events) == 1250
    assert sum(e["contacts_capped"] for e in events) == 0
    assert state.water.count == 1 and abs(state.water.position[0, 0]) <= 0.004 + 1e-9
    assert np.linalg.norm(state.water.velocity[0]) == pytest.approx(20.0, rel=1e-9)


def test_every_contact_of_a_drop_between_two_walls_slows_it():
    """With restitution 0.98 the drop loses 2 % of its speed at every impact: after the n
    impacts of its first step, more than the step's rounds of pairs, it moves at
    20 x 0.98^n m/s, as if every contact had happened."""
    spec, model, state = between_two_walls(0.98)
    _, state, events = run(spec, 1, state, model)
    n = events[0]["impacts"]
    assert n > contacts.MAX_ROUNDS
    assert np.linalg.norm(state.water.velocity[0]) == pytest.approx(20.0 * 0.98**n, rel=1e-9)


def test_contacts_beyond_the_last_round_stop_the_drop_at_the_surface_and_are_counted(monkeypatch):
    """Beyond the step's last round a drop still meeting a solid stops at its surface for the
    rest of the step (it never passes through), and the count says so."""
    monkeypatch.setattr(contacts, "MAX_SOLID_ROUNDS", 20)
    spec, model, state = between_two_walls(1.0)
    _, state, events = run(spec, 3, state, model)
    assert [e["contacts_capped"] for e in events] == [1, 1, 1]
    assert [e["impacts"] for e in events] == [21, 21, 21]  # 20 rounds and the final contact
    assert abs(state.water.position[0, 0]) <= 0.004 + 1e-9
