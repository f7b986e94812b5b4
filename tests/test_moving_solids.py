"""Moving solids: prescribed rigid motions, met in the solid's frame and answered relative to
its surface's velocity."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import quiet, run, spawn

import sim
from pipeline.frames import Drawing
from sim.solids.motion import rotate_rows

STILL_AIR = {"gravity": [0, 0, 0], "drag": False}


def plate_material(e: float, roughness: float = 0.0, friction: float = 0.0) -> dict:
    return {"plate": {"restitution": "constant", "restitution_value": e, "roughness": roughness, "friction": friction}}


def plate(speed: float, size: float = 1.0, **motion) -> dict:
    """A square plate in the x = 0 plane sliding along +x at ``speed`` m/s."""
    return {"kind": "rectangle", "center": [0, 0, 0], "u": [0, size, 0], "v": [0, 0, size], "material": "plate",
            "motion": {"translate": {"keys": [[0, [0, 0, 0]], [1, [speed, 0, 0]]]}, **motion}}  # fmt: skip


@pytest.mark.parametrize("e", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("dt", [1e-3, 5e-4])
def test_a_moving_plate_flings_a_resting_drop_at_one_plus_e_times_its_speed(e, dt):
    # In the plate's frame the drop arrives at -u and leaves at +e u: in the world, (1 + e) u.
    spec = quiet(dt=dt, duration=0.05, physics=STILL_AIR, materials=plate_material(e), solids=[plate(5.0)])
    model, state = spawn(spec, np.array([[0.05, 0, 0]]), np.zeros((1, 3)), np.array([1e-3]))
    _, state, events = run(spec, round(0.03 / dt), state=state, model=model)
    velocity = state.water.velocity[: state.water.count]
    impacts = [ev.impacts for ev in events if len(ev.impacts)]
    np.testing.assert_allclose(velocity, [[(1 + e) * 5.0, 0, 0]], atol=1e-9)
    if e > 0:  # a drop left at the plate's own speed rides on it, touching it again
        assert len(impacts) == 1
    first = impacts[0]
    assert first.speed[0] == pytest.approx(5.0)  # the impact speed is relative to the plate
    # The plate's face reaches the drop's surface (x = 0.05 - r) at t = 0.049 / 5.
    assert first.time[0] == pytest.approx(0.049 / 5, abs=1e-12)


def test_nothing_tunnels_through_a_plate_at_20_m_per_s(rng):
    # 10 000 drops at rest in the path of a 1 m plate moving 1 m in 0.05 s (20 mm a step): every
    # one ends in front of it.
    n = 10_000
    position = np.column_stack([rng.uniform(0.01, 0.8, n), rng.uniform(-0.45, 0.45, n), rng.uniform(-0.45, 0.45, n)])
    spec = quiet(dt=1e-3, duration=0.05, max_particles=n, physics=STILL_AIR, materials=plate_material(0.3),
                 solids=[plate(20.0)])  # fmt: skip
    model, state = spawn(spec, position, np.zeros((n, 3)), np.full(n, 5e-4))
    _, state, events = run(spec, 50, state=state, model=model)
    x = state.water.position[: state.water.count, 0]
    assert state.water.count == n
    assert np.all(x >= 20.0 * 0.05 + 5e-4 - 1e-6)  # 0 of 10 000 behind the plate's face
    assert sum(len(ev.impacts) for ev in events) >= n


def test_nothing_tunnels_through_a_wheels_paddle_at_its_tip_speed(rng):
    # A paddle 0.5 m long turning at 40 rad/s about z (tip speed 20 m/s, 2.3 degrees a step of
    # 1 ms) through 10 000 resting drops just ahead of it: in the paddle's frame no drop within
    # its reach ever changes side.
    n = 10_000
    paddle = {"kind": "rectangle", "center": [0.25, 0, 0], "u": [0.5, 0, 0], "v": [0, 0, 0.2], "material": "plate",
              "motion": {"axis": [0, 0, 1], "angular_velocity_deg": float(np.degrees(40.0))}}  # fmt: skip
    spec = quiet(dt=8e-4, duration=0.05, max_particles=n, physics=STILL_AIR, materials=plate_material(0.2),
                 solids=[paddle])  # fmt: skip
    radius, angle = rng.uniform(0.05, 0.45, n), rng.uniform(0.02, 1.2, n)  # ahead of the paddle (+y side)
    position = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-0.08, 0.08, n)])
    model, state = spawn(spec, position, np.zeros((n, 3)), np.full(n, 5e-4))
    simulation = sim.Simulation(model, state, sim.Streams.from_seed(0))
    axis = np.array([0.0, 0.0, 1.0])
    for k in range(round(0.025 / spec.dt)):  # a quarter turn and more
        simulation.step()
        water = simulation.state.water
        n = water.count  # into the paddle's frame
        body = rotate_rows(water.position[:n], np.tile(axis, (n, 1)), np.full(n, -40.0 * (k + 1) * spec.dt))
        reach = (body[:, 0] > 0) & (body[:, 0] < 0.5) & (np.abs(body[:, 2]) < 0.1)
        assert np.all(body[reach, 1] > 0), f"step {k}: {np.sum(body[reach, 1] <= 0)} drops behind the paddle"


def test_energy_never_rises_in_the_plates_frame(rng):
    # Drops of every direction against a rough plate with friction moving at 3 m/s: each
    # impact's outgoing speed relative to the plate is at most its incoming one.
    n = 4000
    position = np.column_stack([rng.uniform(6e-4, 4e-3, n), rng.uniform(-0.4, 0.4, n), rng.uniform(-0.4, 0.4, n)])
    velocity = rng.normal(0.0, 2.0, (n, 3))
    spec = quiet(dt=1e-3, duration=0.001, max_particles=n, physics=STILL_AIR, solids=[plate(3.0)],
                 materials=plate_material(0.7, roughness=0.3, friction=0.4))  # fmt: skip
    model, state = spawn(spec, position, velocity, np.full(n, 5e-4))
    _, state, (events,) = run(spec, 1, state=state, model=model)
    ids, counts = np.unique(events.impacts.particle_id, return_counts=True)
    once = np.isin(events.impacts.particle_id, ids[counts == 1])
    assert once.sum() > 300
    rows = {int(i): r for r, i in enumerate(state.water.id[: state.water.count])}
    after = state.water.velocity[[rows[int(i)] for i in events.impacts.particle_id[once]]]
    incoming = np.linalg.norm(events.impacts.velocity[once], axis=1)
    outgoing = np.linalg.norm(after - [3.0, 0.0, 0.0], axis=1)
    assert np.all(outgoing <= incoming * (1 + 1e-12))
    assert np.any(outgoing < 0.9 * incoming)


def test_a_slab_sliding_sideways_drags_water_with_friction():
    # A drop resting on a horizontal slab that moves at 1 m/s along x: Coulomb friction
    # accelerates it at friction g = 0.5 x 9.81 m/s^2 until it moves with the slab (0.2 s),
    # never faster.
    slab = {"kind": "rectangle", "center": [0, 0, 0], "u": [20, 0, 0], "v": [0, 20, 0], "material": "plate",
            "motion": {"translate": {"keys": [[0, [0, 0, 0]], [10, [10, 0, 0]]]}}}  # fmt: skip
    spec = quiet(dt=1e-3, duration=1.0, physics={"drag": False}, materials=plate_material(0.0, friction=0.5),
                 solids=[slab])  # fmt: skip
    model, state = spawn(spec, np.array([[0, 0, 1e-3 + 1e-6]]), np.zeros((1, 3)), np.array([1e-3]))
    simulation = sim.Simulation(model, state, sim.Streams.from_seed(0))
    speeds = []
    for _ in range(400):
        simulation.step()
        speeds.append(simulation.state.water.velocity[0, 0])
    speeds = np.array(speeds)
    assert np.all(speeds <= 1.0 + 1e-9)
    t_half = (np.argmax(speeds > 0.5) + 1) * spec.dt
    assert t_half == pytest.approx(0.5 / (0.5 * 9.81), abs=3 * spec.dt)
    assert speeds[-1] == pytest.approx(1.0, abs=1e-6)
    assert abs(simulation.state.water.position[0, 2] - 1e-3) < 1e-4  # it stays on the slab


def test_a_pose_places_the_solid_where_its_motion_says():
    spec = quiet(solids=[{"kind": "sphere", "center": [1, 0, 0], "radius": 0.1, "motion": {
        "axis": [0, 0, 2], "pivot": [0, 0, 0], "angle_deg": [[0, 0], [1, 90]], "translate": [[0, [0, 0, 0]],
        [1, [0, 0, 3]]]}}])  # fmt: skip
    model, _ = sim.build(spec, rng=np.random.default_rng(0))
    rotation, offset = model.solids.pose(0, 1.0)
    np.testing.assert_allclose(rotation @ [1, 0, 0] + offset, [0, 1, 3], atol=1e-12)
    rotation, offset = model.solids.pose(0, 0.5)
    np.testing.assert_allclose(rotation @ [1, 0, 0] + offset, [np.sqrt(0.5), np.sqrt(0.5), 1.5], atol=1e-12)


@pytest.mark.parametrize(
    ("solid", "field", "message"),
    [
        ({"kind": "sphere", "center": [0, 0, 0], "radius": 0.1, "motion": {"axis": [0, 0, 0], "angle_deg": 10}},
         "solids.0.motion.axis", "a rotation axis must have a length"),
        ({"kind": "sphere", "center": [0, 0, 0], "radius": 0.1, "motion": {"angular_velocity_deg": 1000}},
         "solids.0.motion", "turns up to 4 degrees in a step"),
        ({"kind": "pool", "level": 0, "min": [-1, -1], "max": [1, 1], "motion": {"translate": [0, 0, 1]}},
         "solids.0.motion", "a pool cannot move"),
        ({"kind": "sphere", "center": [0, 0, 0], "radius": 0.1, "motion": {"translate": [[0, [0, 0, 0]],
          [1, [0, 0, "up"]]]}}, "solids.0.motion.translate", "expected a number"),
    ],
)  # fmt: skip
def test_a_bad_motion_is_refused_with_its_field(solid, field, message):
    with pytest.raises(sim.SpecError) as caught:
        quiet(solids=[solid])
    assert caught.value.path.startswith(field), caught.value
    assert message in caught.value.message, caught.value


def test_a_pool_whose_level_rises_takes_a_drop_resting_above_it():
    # The level climbs 0 -> 0.5 m over 1 s (linear): a drop held at z = 0.3 m (no gravity)
    # enters when the surface reaches its lowest point, 0.3 - r, at t = (0.3 - r) / 0.5, to
    # within a step (the surface a step meets is the one at its middle).
    pool = {"kind": "pool", "level": [[0, 0.0], [1, 0.5]], "min": [-1, -1], "max": [1, 1], "depth": 1.0}
    spec = quiet(dt=2e-3, duration=1.0, physics=STILL_AIR, solids=[pool])
    r = 1e-3
    model, state = spawn(spec, np.array([[0.0, 0.0, 0.3]]), np.zeros((1, 3)), np.array([r]))
    _, state, events = run(spec, 400, state=state, model=model)
    entered = [e.time for e in events if e["pool_entries"]]
    assert len(entered) == 1 and state.water.count == 0
    assert entered[0] == pytest.approx((0.3 - r) / 0.5, abs=1.5 * spec.dt)
    # Drawn where it stands: a still surface at t = 0.5 s lies at the level's 0.25 m.
    basin = model.solids.pools[0]
    grid = Drawing(None, None, pool_modes=(np.zeros(basin.shape),), time=0.5).surfaces(model.solids.pools)[0]
    assert grid.level == pytest.approx(0.25) and np.allclose(grid.vertices[:, 2], 0.25)
    rejected = dict(pool, level=[[0, 0.0], [1, 60.0]])
    with pytest.raises(sim.SpecError, match="at level 0 to 60 m must lie inside the bounds"):
        quiet(solids=[rejected])


def test_the_movers_broad_phase_finds_every_pair_a_brute_force_finds(rng):
    # balls_near bins many movers' swept balls in a grid: it must find exactly the (drop, ball)
    # pairs with |middle - centre| - half < ball + r (the bound's 1e-9 slack aside), for balls
    # of very different sizes and moves from slow to far longer than a cell.
    from sim.solids.sweep import balls_near

    n, b = 3000, 60
    centre = rng.uniform(-5, 5, (b, 3))
    ball = np.exp(rng.uniform(np.log(0.01), np.log(1.5), b))
    start = rng.uniform(-7, 7, (n, 3))
    path = rng.normal(0, 1, (n, 3)) * np.exp(rng.uniform(np.log(1e-3), np.log(4.0), n))[:, None]
    radius = rng.uniform(1e-4, 0.05, n)
    index = np.flatnonzero(rng.random(n) < 0.8)
    row, mover = np.empty(1, dtype=np.int64), np.empty(1, dtype=np.int64)
    found = balls_near(centre, ball, index, start, path, radius, row, mover)  # counted beyond the room
    row, mover = np.empty(found, dtype=np.int64), np.empty(found, dtype=np.int64)
    assert balls_near(centre, ball, index, start, path, radius, row, mover) == found
    middle, half = start[index] + 0.5 * path[index], 0.5 * np.linalg.norm(path[index], axis=1)
    gap = np.linalg.norm(middle[:, None] - centre[None], axis=2) - half[:, None] - ball - radius[index][:, None]
    got = set(zip(row.tolist(), mover.tolist()))
    assert len(got) == found  # each pair once
    inside = {(int(index[i]), int(j)) for i, j in zip(*np.nonzero(gap < -1e-6))}
    outside = {(int(index[i]), int(j)) for i, j in zip(*np.nonzero(gap > 1e-6))}
    assert inside <= got and not (got & outside)
    assert len(inside) > 300 and len(outside) > 100_000  # both sides of the bound are tried
