"""State bookkeeping: determinism, the mass ledger, emission, removal, capacity, searches."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
from conftest import SCENES, quiet, run, scene

import sim
import sim.events
from pipeline import scenes
from sim import geometry, mist, parallel, vec, wind
from sim.simulation import SORT_INTERVAL, morton_order, stable_argsort
from sim.solids import sweep

JET = {"kind": "nozzle", "position": [0, 0, 1], "direction": [0.3, 0, 1], "speed": 5.0, "rate": 2000, "spread_deg": 8}
POOL = {"kind": "plane", "material": "pool"}
ROCK = {"kind": "sphere", "center": [0.6, 0, 1.0], "radius": 0.25, "material": "rock"}
BUSY = {
    "duration": 2.0,
    "max_particles": 8000,
    "emitters": [JET, {**JET, "position": [0.8, 0, 1], "direction": [-0.3, 0, 1]}],
    "materials": {"pool": {"absorb": True}, "rock": {"split_speed": 2.0, "roughness": 0.3}},
    "solids": [POOL, ROCK],
    "collision": {"bounce_speed": 1.5},
    "mist": {"impact_speed": 1.0, "speed_threshold": 4.0, "lifetime": 0.3},
    "winds": [{"kind": "gust", "speed": 2.0}],
    "bounds": {"min": [-3, -3, -1], "max": [3, 3, 4]},
}


def test_same_seed_gives_bit_identical_state_and_counts():
    spec = scene(**BUSY)
    _, first, first_events = run(spec, 100, seed=5)
    _, second, second_events = run(spec, 100, seed=5)
    for name in sim.Particles.FIELDS:
        assert np.array_equal(first.water.live(name), second.water.live(name)), name
    for name in sim.Mist.FIELDS:
        assert np.array_equal(first.mist.live(name), second.mist.live(name)), name
    for a, b in zip(first_events, second_events):
        assert len(a.impacts) == len(b.impacts) and len(a.pairs) == len(b.pairs) and len(a.mist) == len(b.mist)
        assert np.array_equal(a.impacts.position, b.impacts.position)
    _, other, _ = run(spec, 100, seed=6)
    assert not np.array_equal(other.water.live("position"), first.water.live("position"))


@pytest.mark.parametrize(
    "change",
    [{"mist": {**BUSY["mist"], "speed_threshold": 2.5}}, {"collision": {"bounce_speed": 0.5}}],
    ids=["shedding", "contacts"],
)
def test_a_change_to_contacts_or_mist_does_not_move_the_emitted_water(change):
    # Each mechanism draws from its own stream: with one shared generator, more mist puffs or
    # a different bounce speed change how many numbers a step draws, and so every drop
    # emitted afterwards. Here the emitted mass, step by step, stays exactly the same.
    spec, changed = scene(**BUSY), scene(**{**BUSY, **change})
    _, state, events = run(spec, 120, seed=3)
    _, other, other_events = run(changed, 120, seed=3)
    assert not any(
        any(e[n] for n in sim.events.names(group="overflow")) for e in events + other_events
    )  # a full capacity would couple them
    assert sum(len(e.mist) for e in events) != sum(len(e.mist) for e in other_events)  # the change acts
    assert [e["emitted"] for e in events] == [e["emitted"] for e in other_events]
    assert state.mass_ledger()["emitted"] == other.mass_ledger()["emitted"]


def test_mass_is_conserved_exactly_through_every_mechanism():
    # water + mist + removed = emitted, to float rounding, with coalescence, splits, mist,
    # absorption and bounds removal all happening.
    spec = scene(**BUSY)
    _, state, events = run(spec, 180, seed=2)
    kinds = {
        "coalesce": sum(int(np.sum(e.pairs.outcome == sim.PairOutcome.COALESCE)) for e in events),
        "split": sum(len(e.splits) for e in events),
        "mist": sum(len(e.mist) for e in events),
        "absorbed": sum(e["removed_absorbed"] for e in events),
        "expired": sum(e["removed_expired"] for e in events),
    }
    assert all(count > 0 for count in kinds.values()), kinds
    ledger = state.mass_ledger()
    assert ledger["water"] + ledger["mist"] + ledger["removed"] == pytest.approx(ledger["emitted"], rel=1e-12)
    removed_in_events = sum(e.removed_mass.sum() for e in events)
    assert removed_in_events == pytest.approx(ledger["removed"], rel=1e-12)


def test_every_mist_cause_is_counted():
    spec = scene(**{**BUSY, "mist": {**BUSY["mist"], "deceleration_threshold": 5.0}})
    _, _, events = run(spec, 180, seed=2)
    causes = np.bincount(np.concatenate([e.mist.cause for e in events]), minlength=4)
    assert np.all(causes > 0), dict(zip([c.name for c in sim.MistCause], causes))


def test_emission_is_per_unit_time_whatever_the_step():
    for dt in (0.004, 0.003, 0.0071):
        spec = quiet(dt=dt, duration=1.0, max_particles=5000, emitters=[{**JET, "rate": 1000, "stop": 0.5}])
        _, _, events = run(spec, round(1.0 / dt))
        assert sum(e["emitted"] for e in events) == pytest.approx(500, abs=1)


def test_emitters_respect_their_time_window():
    spec = quiet(max_particles=5000, emitters=[{**JET, "rate": 1000, "start": 0.2, "stop": 0.4}])
    _, _, events = run(spec, 150)
    emitted = np.array([e["emitted"] for e in events])
    times = np.array([e.time for e in events])
    assert emitted[times <= 0.2].sum() == 0 and emitted[times > 0.404].sum() == 0
    assert emitted.sum() == pytest.approx(200, abs=1)


def test_lip_and_area_emitters_launch_where_and_how_they_should():
    lip = {"kind": "lip", "points": [[0, 0, 5], [1, 0, 5]], "speed": 2.0, "jitter": 0.0, "thickness": 0.0, "rate": 2500}
    area = {"kind": "area", "center": [5, 5, 3], "size": [2, 1], "velocity": [0, 0, -3], "jitter": 0.0, "rate": 2500}
    spec = quiet(max_particles=100, emitters=[lip, area], physics={"gravity": [0, 0, 0], "drag": False})
    _, state, _ = run(spec, 1)
    water = state.water
    from_lip = water.live("position")[:, 2] > 4
    assert np.allclose(water.live("velocity")[from_lip], [0, -2, 0])  # right of walking +x is -y
    assert np.all((water.live("position")[from_lip, 0] >= 0) & (water.live("position")[from_lip, 0] <= 1))
    rain = water.live("position")[~from_lip]
    assert np.all(np.abs(rain[:, 0] - 5) <= 1) and np.all(np.abs(rain[:, 1] - 5) <= 0.5)


def test_a_crest_spreads_its_drops_along_its_length_and_thickness():
    # A crest of two segments, 1 m and 3 m long, at z = 5: drops leave each segment in
    # proportion to its length (binomial: 25 % +- 3 sigma), uniformly within +- thickness / 2 of
    # the crest's height, at speed x the outward normal + velocity, with jitter N(0, jitter).
    lip = {
        "kind": "lip",
        "points": [[0, 0, 5], [1, 0, 5], [1, 3, 5]],
        "speed": 2.0,
        "velocity": [0.0, 0.0, -1.0],
        "jitter": 0.1,
        "thickness": 0.2,
        "rate": 4e6,
    }
    spec = quiet(max_particles=20000, emitters=[lip], physics={"gravity": [0, 0, 0], "drag": False})
    _, state, _ = run(spec, 1)
    position, velocity = state.water.live("position"), state.water.live("velocity")
    count = len(position)
    first = velocity[:, 1] < -1.0  # the first segment's drops leave towards -y, the second's +x
    assert first.mean() == pytest.approx(0.25, abs=3 * np.sqrt(0.25 * 0.75 / count))
    # Heights: uniform in [4.9, 5.1] (the velocity moves them 1 m/s down for the flight, at most 4 mm).
    launched = position[:, 2] + state.water.live("age")
    assert launched.min() == pytest.approx(4.9, abs=2e-3) and launched.max() == pytest.approx(5.1, abs=2e-3)
    assert launched.mean() == pytest.approx(5.0, abs=3 * 0.2 / np.sqrt(12 * count))
    outward = np.where(first[:, None], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0])  # right of the walking direction
    jitter = velocity - 2.0 * outward - [0.0, 0.0, -1.0]
    assert np.allclose(jitter.mean(axis=0), 0.0, atol=3 * 0.1 / np.sqrt(count))
    assert np.allclose(jitter.std(axis=0), 0.1, rtol=0.05)


def test_rain_falls_uniformly_over_its_area():
    # Uniform over the 2 x 1 m rectangle about (5, 5, 3): mean the centre, spread size / sqrt(12).
    area = {"kind": "area", "center": [5, 5, 3], "size": [2, 1], "velocity": [0, 0, 0], "jitter": 0.0, "rate": 2e6}
    spec = quiet(max_particles=10000, emitters=[area], physics={"gravity": [0, 0, 0], "drag": False})
    _, state, _ = run(spec, 1)
    xy = state.water.live("position")[:, :2]
    assert np.allclose(xy.mean(axis=0), [5, 5], atol=3 * 1.0 / np.sqrt(12 * len(xy)))
    assert np.allclose(xy.std(axis=0), np.array([2, 1]) / np.sqrt(12), rtol=0.03)
    assert np.allclose(xy.min(axis=0), [4, 4.5], atol=5e-3) and np.allclose(xy.max(axis=0), [6, 5.5], atol=5e-3)


@pytest.mark.parametrize("direction", [[0.3, 0.4, 1.0], [1.0, 0.0, 0.0]])
def test_a_nozzle_launches_from_its_disc_into_its_cone(direction):
    # Drag and gravity off, so a drop's launch point is its position - velocity x age. From a
    # disc of radius R normal to the direction w (uniform: mean squared offset R^2 / 2), into a
    # cone of half-angle 10 deg (uniform on the cap: mean cos = (1 + cos 10) / 2, symmetric about
    # w), at speed * (1 + jitter N(0, 1)). 20 000 drops: 3-sigma statistical tolerances.
    w = np.array(direction) / np.linalg.norm(direction)
    nozzle = {
        "kind": "nozzle",
        "position": [0, 0, 1],
        "direction": direction,
        "speed": 5.0,
        "speed_jitter": 0.1,
        "spread_deg": 10,
        "nozzle_radius": 0.05,
        "rate": 5e6,
    }
    spec = quiet(max_particles=20000, emitters=[nozzle], physics={"gravity": [0, 0, 0], "drag": False})
    _, state, _ = run(spec, 1)
    water = state.water
    n = water.count
    velocity = water.live("velocity")
    offset = water.live("position") - velocity * water.live("age")[:, None] - [0, 0, 1]
    assert np.allclose(offset @ w, 0.0, atol=1e-12)
    squared = np.sum(offset**2, axis=1)
    assert squared.max() <= 0.05**2 * (1 + 1e-9)
    assert squared.mean() == pytest.approx(0.05**2 / 2, rel=3 * np.sqrt(1 / 3) / np.sqrt(n))
    assert np.allclose(offset.mean(axis=0), 0.0, atol=3 * 0.05 / np.sqrt(2 * n))
    speed = np.linalg.norm(velocity, axis=1)
    assert speed.mean() == pytest.approx(5.0, abs=3 * 0.5 / np.sqrt(n))
    assert speed.std() == pytest.approx(0.5, rel=0.03)
    unit = velocity / speed[:, None]
    cosine = unit @ w
    assert cosine.min() >= np.cos(np.radians(10)) - 1e-12
    assert cosine.mean() == pytest.approx((1 + np.cos(np.radians(10))) / 2, abs=1e-4)
    across = unit - cosine[:, None] * w
    assert np.allclose(across.mean(axis=0), 0.0, atol=3 * np.sin(np.radians(10)) / np.sqrt(2 * n))


def test_drop_sizes_are_log_normal_within_their_bounds():
    # radius * exp(spread N(0, 1)), clipped to [radius / 4, 4 radius] or to the given bounds.
    def radii(drops):
        jet = {**JET, "rate": 2e6, "drops": drops}
        spec = quiet(max_particles=20000, emitters=[jet], physics={"gravity": [0, 0, 0]})
        return run(spec, 1)[1].water.live("radius")

    plain = radii({"radius": 1e-3, "spread": 0.3})
    assert np.median(plain) == pytest.approx(1e-3, rel=0.02)
    assert np.log(plain).std() == pytest.approx(0.3, rel=0.03)
    wide = radii({"radius": 1e-3, "spread": 2.0})
    assert wide.min() == pytest.approx(0.25e-3) and wide.max() == pytest.approx(4e-3)
    bounded = radii({"radius": 1e-3, "spread": 2.0, "min_radius": 0.5e-3, "max_radius": 2e-3})
    assert bounded.min() == pytest.approx(0.5e-3) and bounded.max() == pytest.approx(2e-3)


def test_removal_by_bounds_and_absorption_is_counted():
    spec = quiet(
        max_particles=100,
        materials={"pool": {"absorb": True}},
        solids=[POOL],
        bounds={"min": [-1, -1, -1], "max": [1, 1, 2]},
        physics={"drag": False},
    )
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    state = sim.spawn_water(model, state, [[0, 0, 0.01], [0, 0, 1.0]], [[0, 0, -5.0], [20.0, 0, 0]], 1e-3)
    _, state, events = run(spec, 20, state, model)
    assert state.water.count == 0
    assert sum(e["removed_absorbed"] for e in events) == 1
    assert sum(e["removed_bounds"] for e in events) == 1
    assert sum(int(np.sum(e.impacts.outcome == sim.ImpactOutcome.ABSORB)) for e in events) == 1


def test_the_state_counts_its_steps_and_time():
    # After n steps of dt: step_index = n (it paces the spatial re-sort) and time = n dt.
    spec = quiet(emitters=[JET])
    _, state, _ = run(spec, 37)
    assert state.step_index == 37 and state.time == pytest.approx(37 * spec.dt, rel=1e-12)


def test_full_capacity_is_an_overflow_event_not_a_crash():
    spec = quiet(max_particles=50, duration=1.0, emitters=[{**JET, "rate": 2000}])
    _, state, events = run(spec, 50)
    assert state.water.count == 50
    assert sum(e["overflow_emission"] for e in events) > 0


def test_a_full_capacity_is_logged_at_most_twice_a_second():
    # 0.96 s of a jet that overflows nearly every step: one warning per 0.5 s window of simulated
    # time ([0, 0.5) and [0.5, 1)), not one per step.
    from pipeline.sinks.base import notable_events

    spec = quiet(max_particles=50, duration=1.0, dt=0.004, emitters=[{**JET, "rate": 2000}])
    _, _, events = run(spec, 240)
    seen: set[str] = set()
    warnings = [
        line
        for k, e in enumerate(events)
        for level, line in notable_events(e, seen, (), (k + 1) * spec.dt)
        if level == "WARN"
    ]
    assert sum(bool(e["overflow_emission"]) for e in events) > 190
    assert len(warnings) == 2 and all("capacity full" in line and "emission" in line for line in warnings)


def test_sliding_water_is_not_an_impact():
    spec = quiet(solids=[{"kind": "plane", "normal": [0, -0.2, 1]}], physics={"drag": False})
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    state = sim.spawn_water(model, state, [[0, 0, 0.0011]], [[0, 0, 0]], 1e-3)
    _, state, events = run(spec, 100, state, model)
    assert sum(len(e.impacts) for e in events) == 0
    assert state.water.position[0, 1] < -0.1  # it slid downhill (z = 0.2 y falls towards -y)


def test_displacement_is_the_drawn_vector():
    spec = quiet(physics={"drag": False}, emitters=[JET], max_particles=2000)
    _, before, _ = run(spec, 10)
    rng = np.random.default_rng(99)
    model, _ = sim.build(spec, rng=np.random.default_rng(0))
    old = dict(zip(before.water.live("id"), before.water.live("position").copy()))
    after = sim.step(model, before, spec.dt, rng=rng).state  # advances ``before`` in place
    for pid, position, displacement in zip(
        after.water.live("id"), after.water.live("position"), after.water.live("displacement")
    ):
        if pid in old:
            assert np.allclose(position - displacement, old[pid])


def test_step_rejects_a_bad_time_step():
    spec = quiet()
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="dt must be > 0"):
        sim.step(model, state, -0.01, rng=np.random.default_rng(0))


def test_a_simulation_that_copies_leaves_the_states_it_stepped_from():
    spec = scene(**BUSY)
    _, state, _ = run(spec, 100)
    snapshot = state.copy()
    model, _ = sim.build(spec, rng=np.random.default_rng(0))
    simulation = sim.Simulation(model, state, sim.Streams.from_seed(1), donate=False)
    result = simulation.step()
    assert result.state is not state and result.state.step_index == state.step_index + 1
    for name in sim.Particles.FIELDS:
        assert np.array_equal(state.water.live(name), snapshot.water.live(name))
    assert state.time == snapshot.time and state.water.count == snapshot.water.count


def test_a_donated_step_advances_its_input_in_place_to_the_same_result():
    """Donating the state, as a run's loop does, changes where the result lives, not what it is:
    through emission, contacts, splits, mist and the spatial re-sorts of the rows (every
    SORT_INTERVAL steps), every field and event count equals the copying step's, bit for bit."""
    spec = scene(**BUSY)
    steps = 3 * SORT_INTERVAL + 5
    pure_rng, donated_rng = sim.Streams.from_seed(5), sim.Streams.from_seed(5)
    model, pure = sim.build(spec, rng=pure_rng)
    _, donated = sim.build(spec, rng=donated_rng)
    copying = sim.Simulation(model, pure, pure_rng, donate=False)
    donating = sim.Simulation(model, donated, donated_rng)
    for _ in range(steps):
        kept = copying.state
        a = copying.step()
        b = donating.step()
        assert a.state is not kept and b.state is donated  # advanced in place
        pure, donated = a.state, b.state
        assert pure.water.count == donated.water.count and pure.mist.count == donated.mist.count
        for group in ("water", "mist"):
            for name in getattr(pure, group).FIELDS:
                assert np.array_equal(getattr(pure, group).live(name), getattr(donated, group).live(name)), name
        assert (len(a.events.impacts), len(a.events.splits), len(a.events.mist)) == (
            len(b.events.impacts),
            len(b.events.splits),
            len(b.events.mist),
        )
    assert pure.water.count > 100 and len(a.events.impacts) and pure.mist.count  # the mechanisms were busy


# --- searches and geometry ---------------------------------------------------------------------


def test_blocks_cover_every_row_once_and_task_errors_reach_the_caller():
    touched = np.zeros(101, dtype=int)

    def work(rows):
        touched[rows] += 1

    vec.blockwise(101, work, rows=10)
    assert (touched == 1).all()

    def fail():
        raise MemoryError("helper thread")

    assert parallel.run_all([lambda k=k: k * k for k in range(7)], 3) == [k * k for k in range(7)]
    with pytest.raises(MemoryError, match="helper thread"):
        parallel.run_all([lambda: None, fail, lambda: None], 2)
    # One task beside the caller: on a helper thread with two threads, at once with one.
    beside = parallel.Beside(threading.current_thread, 2)
    assert beside.result() is not threading.current_thread()
    assert parallel.Beside(threading.current_thread, 1).result() is threading.current_thread()
    beside = parallel.Beside(fail, 2)
    beside.wait()  # the error waits for the result
    with pytest.raises(MemoryError, match="helper thread"):
        beside.result()
    with pytest.raises(MemoryError, match="helper thread"):
        parallel.Beside(fail, 1)


def test_any_thread_count_gives_the_same_steps(monkeypatch):
    """One thread or several, the same steps: the pair search cut into slabs on helper
    threads, and the mist moved beside the water's contacts (from its first puff here) on
    copies of the water as the motion left it."""
    spec = scene(**BUSY)
    assert parallel.run_all([threading.get_ident, threading.get_ident], 1) == [threading.get_ident()] * 2
    small = sim.SearchPolicy(parallel_points=100)  # the predicted search on slabs
    monkeypatch.setattr(mist, "BESIDE_PUFFS", 1)
    ran_on: set[str] = set()
    move = mist.move

    def seen(model, puffs, water_position, water_velocity, *args, **kwargs):
        beside = threading.current_thread().name == "falls-beside"
        # Beside the contacts, which change the water meanwhile, the mist reads its own copy.
        assert not beside or (water_position.base is None and water_velocity.base is None)
        ran_on.add(threading.current_thread().name)
        return move(model, puffs, water_position, water_velocity, *args, **kwargs)

    monkeypatch.setattr(mist, "move", seen)
    _, one, _ = run(spec, 60, threads=1, policy=small)
    assert one.water.count > 100 and one.mist.count > 100 and ran_on == {threading.current_thread().name}
    for threads in (2, 3):
        ran_on.clear()
        _, other, _ = run(spec, 60, threads=threads, policy=small)
        assert "falls-beside" in ran_on  # (a step without mist moves none, on this thread)
        for name in sim.Particles.FIELDS:
            assert np.array_equal(one.water.live(name), other.water.live(name)), (threads, name)
        for name in sim.Mist.FIELDS:
            assert np.array_equal(one.mist.live(name), other.mist.live(name)), (threads, name)
    with pytest.raises(ValueError, match=">= 1"):
        parallel.run_all([lambda: None], 0)


def test_cell_means_match_brute_force_over_a_global_grid(rng):
    points = rng.uniform(-1, 1, (3000, 3))
    values = rng.normal(0, 1, (3000, 3))
    query = rng.uniform(-0.2, 0.3, (200, 3))  # a corner of the cloud: most points are skipped
    size = 0.1
    mean = mist.cell_mean(query, points, values, size)
    query_cell, point_cell = np.floor(query / size), np.floor(points / size)
    for q in range(len(query)):
        same = (point_cell == query_cell[q]).all(axis=1)
        expected = values[same].mean(axis=0) if same.any() else np.zeros(3)
        assert np.allclose(mean[q], expected)


def test_a_kernel_runs_one_compiled_signature_for_arrays_of_every_layout(rng):
    """The water's column-major arrays, row-major copies and strided views, and an int where a
    float is declared, all run the one compiled signature (a fresh install compiles each kernel
    once) and give the same numbers; a type it cannot convert is an error, not a new compile."""
    points = rng.normal(0.0, 1.0, (1000, 3))
    low, high, base = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]), np.array([2.0, 0.0, 1.0])
    results = []
    for layout in (np.ascontiguousarray(points), np.asfortranarray(points), np.repeat(points, 2, axis=0)[::2]):
        total = np.zeros_like(layout)
        wind.add_wind(total, layout, base, low, high, 0.5, True, np.zeros(0))
        results.append(total)
    total = np.zeros((1000, 3))
    wind.add_wind(total, points, base, low, high, 0, True, np.zeros(0))  # falloff given as an int
    assert all(np.array_equal(results[0], other) for other in results[1:])
    assert len(wind.add_wind.dispatcher.signatures) == 1
    with pytest.raises(TypeError):
        wind.add_wind(total, points.astype(np.float32), base, low, high, 0.5, True, np.zeros(0))


def test_projections_along_a_direction_are_the_rows_dot_products_in_every_layout(rng):
    """vec.along(a, d) = a @ d (summed in axis order: exactly a0 d0 + a1 d1 + a2 d2) for the
    water's column-major arrays, the mist's row-major ones and strided views."""
    points, direction = rng.normal(0.0, 3.0, (1000, 3)), np.array([0.36, -0.48, 0.8])
    expected = points[:, 0] * direction[0] + points[:, 1] * direction[1] + points[:, 2] * direction[2]
    for layout in (np.ascontiguousarray(points), np.asfortranarray(points), np.repeat(points, 2, axis=0)[::2]):
        assert np.array_equal(vec.along(layout, direction), expected)
    assert np.allclose(vec.along(points, direction), points @ direction, rtol=1e-14, atol=1e-14)


def test_plane_hits_are_the_swept_spheres_that_touch_or_cross_the_plane(rng):
    """A sphere of radius r moving from s by p meets the plane x . n = c if it already touches
    it (h = s . n - (c + r) < 0: fraction 0, contact pushed out by -h along n) or crosses it in
    the move (p . n < 0 and h + p . n < 0: fraction h / -p . n, contact s + fraction p). The
    compiled pass gives exactly these numbers, in row order, for either array layout."""
    count = 4000
    normal = np.array([0.36, -0.48, 0.8])
    start = rng.normal(0.0, 0.05, (count, 3)) + 0.02 * normal
    path = rng.normal(0.0, 0.03, (count, 3))
    radius = rng.uniform(1e-3, 5e-3, count)
    offset = 0.01
    height = start @ normal - (offset + radius)
    rate = path @ normal
    hit = np.flatnonzero((height < 0) | ((rate < 0) & (height + rate < 0)))
    fraction = np.where(height[hit] < 0, 0.0, height[hit] / -rate[hit])
    contact = start[hit] + fraction[:, None] * path[hit] - np.minimum(height[hit], 0.0)[:, None] * normal
    assert 0 < len(hit) < count and (fraction > 0).any() and (fraction == 0).any()  # both kinds of hit
    for layout in (np.ascontiguousarray, np.asfortranarray):
        rows, found_fraction, found_contact = np.empty(count, dtype=np.intp), np.empty(count), np.empty((count, 3))
        found = sweep.plane_hits(
            layout(start), layout(path), radius, offset, normal, rows, found_fraction, found_contact
        )
        assert np.array_equal(rows[:found], hit)
        assert np.allclose(found_fraction[:found], fraction, rtol=1e-12, atol=0)
        assert np.allclose(found_contact[:found], contact, rtol=0, atol=1e-15)
    # Crossing drops end on the plane at their contact: (contact . n - c) = r.
    crossing = fraction > 0
    assert np.allclose(contact[crossing] @ normal - offset, radius[hit][crossing], rtol=0, atol=1e-12)


def test_each_drop_keeps_its_earliest_offered_contact(rng):
    """Offers of several solids: each row keeps its earliest fraction, the first offered among
    equal ones, and a NaN only where nothing else was offered; rows come out ascending, with
    the chosen offer's solid, normal and contact."""
    offers = []
    found = sweep._Candidates()
    for solid in (4, 2, 7):
        rows = np.sort(rng.choice(60, 40, replace=False))
        fraction = rng.choice([0.0, 0.25, 0.5, 1.0, np.nan], len(rows))
        normal, contact = rng.normal(size=(len(rows), 3)), rng.normal(size=(len(rows), 3))
        offers.append((rows, fraction, normal, solid, contact))
        found.offer(rows, fraction, normal, solid, contact)
    hits = found.earliest()
    expected_rows = np.unique(np.concatenate([o[0] for o in offers]))
    assert np.array_equal(hits.rows, expected_rows)
    for k, row in enumerate(hits.rows):
        mine = [(o[1][o[0] == row][0], n, o) for n, o in enumerate(offers) if row in o[0]]
        numbers = [m for m in mine if not np.isnan(m[0])]
        best = min(numbers, key=lambda m: (m[0], m[1])) if numbers else mine[0]
        rows, _, normal, solid, contact = best[2]
        at = np.flatnonzero(rows == row)[0]
        assert hits.solid[k] == solid and np.array_equal(hits.normal[k], normal[at])
        assert np.array_equal(hits.contact[k], contact[at])
        assert hits.fraction[k] == best[0] or (np.isnan(best[0]) and np.isnan(hits.fraction[k]))
    assert hits.solid.dtype == np.int32


def test_sphere_hits_are_the_swept_spheres_that_reach_the_sphere(rng):
    """A drop of radius r moving from s by p meets a sphere of radius R0 at c when its centre
    comes within R = R0 + r: at once if |s - c| < R (fraction 0), else at the first t in
    [0, 1] with |s + t p - c| = R while approaching, found here from the closest approach
    (t* = -o.p / p.p, d_min = |o + t* p|, t = t* - sqrt(R^2 - d_min^2) / |p|) rather than the
    pass's quadratic; the contact lies on the grown sphere, R from c, along the unit normal.
    Moves grazing the sphere or ending on it (within 1e-9 of R or of t = 1) are left out:
    rounding decides those. The same numbers for either array layout."""
    count = 20000
    center, sphere_radius = np.array([0.3, -0.1, 1.2]), 0.3
    start = center + rng.normal(0.0, 0.3, (count, 3))
    path = rng.normal(0.0, 1.0, (count, 3)) * rng.choice([1e-3, 0.05, 0.4], (count, 1))
    radius = rng.uniform(1e-4, 3e-3, count)
    reach = sphere_radius + radius
    offset = start - center
    a = np.einsum("ij,ij->i", path, path)
    closest = np.clip(-np.einsum("ij,ij->i", offset, path) / a, 0.0, None)
    miss = np.linalg.norm(offset + closest[:, None] * path, axis=1)
    entry = closest - np.sqrt(np.maximum(reach**2 - miss**2, 0.0)) / np.sqrt(a)
    inside = np.linalg.norm(offset, axis=1) < reach
    expected = inside | ((closest > 0) & (miss <= reach) & (entry <= 1.0))
    clear = (
        (np.abs(miss - reach) > 1e-9)
        & (np.abs(entry - 1.0) > 1e-9)
        & (np.abs(np.linalg.norm(offset, axis=1) - reach) > 1e-9)
    )
    results = []
    for layout in (np.ascontiguousarray, np.asfortranarray):
        rows, fraction = np.empty(count, dtype=np.intp), np.empty(count)
        normal, contact = np.empty((count, 3)), np.empty((count, 3))
        found = sweep.sphere_hits(
            layout(start), layout(path), radius, center, sphere_radius, rows, fraction, normal, contact
        )
        results.append((rows[:found], fraction[:found], normal[:found], contact[:found]))
    (rows, fraction, normal, contact), other = results
    assert all(np.array_equal(x, y) for x, y in zip(results[0], other))
    hit = np.zeros(count, dtype=bool)
    hit[rows] = True
    assert np.array_equal(hit[clear], expected[clear])
    assert (fraction == 0).sum() == inside.sum() and 0 < (fraction > 0).sum() < count // 2  # both kinds
    crossing = fraction > 0
    assert np.allclose(fraction[crossing], entry[rows[crossing]], rtol=1e-7, atol=1e-9)
    # On the grown sphere, along its unit normal; a crossing drop's contact is on its path.
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0, rtol=0, atol=1e-14)
    assert np.allclose(contact, center + normal * reach[rows][:, None], rtol=0, atol=1e-15)
    assert np.allclose(np.linalg.norm(contact - center, axis=1), reach[rows], rtol=1e-13, atol=0)
    on_path = start[rows] + fraction[:, None] * path[rows]
    assert np.allclose(contact[crossing], on_path[crossing], rtol=0, atol=1e-12)


@pytest.mark.parametrize("spread", [1.0, 1e5])
def test_cell_counts_match_brute_force_in_a_table_and_in_a_hash(rng, spread):
    """Points sharing a cell are counted exactly, whether the occupied box is small enough for
    a table or so wide (clusters 100 km apart) that a hash table counts them."""
    centres = rng.uniform(-spread, spread, (20, 3))
    points = centres[rng.integers(0, 20, 4000)] + rng.normal(0, 0.05, (4000, 3))
    columns = [points[:, 0] / 0.03, points[:, 1] / 0.02, points[:, 2] / 0.05]
    counts = np.empty(4000, dtype=np.int64)
    wind.cell_counts(*columns, counts)
    _, inverse, sizes = np.unique(np.floor(np.column_stack(columns)), axis=0, return_inverse=True, return_counts=True)
    assert np.array_equal(counts, sizes[inverse.ravel()] - 1)
    assert counts.max() > 5


def test_wind_cell_counts_and_cell_means(rng):
    points = np.array([[0.001, 0.01, 0.01], [0.002, 0.02, 0.03], [0.003, 0.04, 0.04], [0.5, 0.0, 0.0]])
    counts = wind.count_in_wind_cells(points, np.array([1.0, 0, 0]), width=0.05, depth=0.02)
    assert list(counts) == [2, 2, 2, 0]
    query = np.array([[0.01, 0.01, 0.01], [3.0, 3.0, 3.0]])
    values = np.array([[1.0, 0, 0], [3.0, 0, 0], [5.0, 0, 0], [100.0, 0, 0]])
    mean = mist.cell_mean(query, points, values, 0.1)
    assert np.allclose(mean, [[3.0, 0, 0], [0, 0, 0]])


@pytest.mark.parametrize("distinct", [1, 7, 500, 10**9])
def test_the_fast_stable_argsort_is_numpys_stable_argsort(rng, distinct):
    """Equal keys keep their index order (as numpy's stable sort), however many ties there
    are: all keys equal, a few values, some ties, almost none."""
    keys = rng.integers(0, distinct, 5000).astype(np.uint64)
    assert np.array_equal(stable_argsort(keys), np.argsort(keys, kind="stable"))


def test_morton_order_is_a_permutation_that_groups_neighbours(rng):
    points = rng.uniform(0, 1, (4096, 3))
    order = morton_order(points)
    assert sorted(order) == list(range(4096))
    steps = np.linalg.norm(np.diff(points[order], axis=0), axis=1)
    assert np.median(steps) < 0.5 * np.median(np.linalg.norm(np.diff(points, axis=0), axis=1))


def test_concave_polygon_triangulation_preserves_area():
    vertices = np.array([[0, 0, 0], [4, 0, 0], [4, 3, 0], [2, 1, 0], [0, 3, 0]], dtype=float)  # a notch
    triangles = geometry.triangulate_polygon(vertices)
    corners = vertices[triangles]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1).sum()
    assert len(triangles) == 3
    assert area == pytest.approx(12 - 0.5 * 4 * 2)  # 4x3 box minus the notch triangle


@pytest.mark.parametrize("tilt", [(0.3, -0.5, 1.2), (1.0, 0.2, 0.1), (0.0, 1.0, 0.0)])
def test_a_polygon_in_any_plane_keeps_its_normal_and_area(tilt):
    # The notched 4 x 3 rectangle of the test above, turned into the plane normal to ``tilt``:
    # the Newell normal is that plane's, and the triangles cover 12 - 4 = 8 m^2.
    normal = np.array(tilt) / np.linalg.norm(tilt)
    u = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    flat = np.array([[0, 0], [4, 0], [4, 3], [2, 1], [0, 3]], dtype=float)
    vertices = np.array([5.0, -2.0, 1.0]) + flat[:, :1] * u + flat[:, 1:] * v
    assert np.allclose(geometry.polygon_normal(vertices), normal)
    corners = vertices[geometry.triangulate_polygon(vertices)]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    assert area.sum() == pytest.approx(8.0)


def test_horseshoe_river_bed_band_triangulates():
    run_spec = scenes.load(SCENES / "horseshoe.toml")
    bed = next(s for s in run_spec.scene.solids if s.name == "river_bed")
    assert len(geometry.triangulate_polygon(np.array(bed.vertices))) == len(bed.vertices) - 2


def test_a_huge_capacity_costs_nothing_until_used():
    # Arrays are sized to the capacity but only live rows may be touched each step: 25 steps of
    # ~200 drops in a capacity of 20 million grow the resident memory by far less than one
    # touched column of it (160 MB).
    spec = scene(
        max_particles=20_000_000,
        mist={"max_particles": 20_000_000},
        emitters=[JET],
        solids=[POOL],
        materials={"pool": {"absorb": True}},
    )
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    run(spec, 1, state, model)  # kernels and first allocations

    def resident() -> int:
        return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    before = resident()
    _, state, _ = run(spec, 25, state, model)
    assert state.water.count > 0
    assert resident() - before < 100e6


def test_particle_vectors_stay_column_major_through_steps():
    """The step's numpy work is laid out for column-major vectors (see sim.vec)."""
    spec = scene(emitters=[JET], solids=[POOL], materials={"pool": {"absorb": True}})
    _, state, _ = run(spec, 5)
    for particles in (state.water, state.mist):
        for name in ("position", "velocity", "displacement"):
            assert getattr(particles, name).flags.f_contiguous, name


def test_cell_means_of_a_huge_box_use_the_sorted_search(rng):
    points = rng.uniform(0, 1, (500, 3))
    values = rng.normal(0, 1, (500, 3))
    query = np.vstack([points[:5], [[5000.0, 5000.0, 5000.0]]])  # a box of ~10^17 cells
    mean = mist.cell_mean(query, points, values, 0.5)
    cell = np.floor(points / 0.5)
    for q in range(5):
        same = (cell == np.floor(query[q] / 0.5)).all(axis=1)
        assert np.allclose(mean[q], values[same].mean(axis=0))
    assert np.allclose(mean[5], 0.0)


def brute_triangle_hits(group, start, path, radius):
    """Each drop's earliest hit on the group's triangles, testing every (drop, triangle) pair:
    the swept sphere crosses the plane lifted by r (facing the drop) at fraction
    f = h / -w in [0, 1] with its foot inside the triangle (barycentric u, v >= 0, u + v <= 1)."""
    offset = start[:, None, :] - group.a[None]
    side = np.where(np.einsum("ptk,tk->pt", offset, group.normal) >= 0, 1.0, -1.0)
    normal = group.normal[None] * side[..., None]
    height = np.einsum("ptk,ptk->pt", offset, normal) - radius[:, None]
    rate = np.einsum("pk,ptk->pt", path, normal)
    crossing = (rate < 0) & (height + rate < 0)
    fraction = np.clip(height / np.where(crossing, -rate, 1.0), 0.0, 1.0)
    q = offset + fraction[..., None] * path[:, None, :]
    u, v = np.einsum("ptk,tk->pt", q, group.dual1), np.einsum("ptk,tk->pt", q, group.dual2)
    hit = crossing & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9)
    earliest = np.where(hit, fraction, np.inf).min(axis=1)
    return np.flatnonzero(np.isfinite(earliest)), earliest[np.isfinite(earliest)]


def _mixed_mesh():
    """A fine rough grid (800 small triangles) and two cliff faces a hundred times larger."""
    heights = np.sin(np.arange(21 * 21).reshape(21, 21)).round(3) * 0.05
    vertices, triangles = geometry.heightfield_mesh(np.array([-1.0, -1.0, 0.0]), np.array([0.1, 0.1]), heights)
    cliff = np.array([[-1.2, 1.1, -1.0], [1.2, 1.1, -1.0], [1.2, 1.1, 1.2], [-1.2, 1.1, 1.2]])
    faces = np.array([[0, 1, 2], [0, 2, 3]]) + len(vertices)
    return {"vertices": np.vstack([vertices, cliff]).tolist(), "triangles": np.vstack([triangles, faces]).tolist()}


@pytest.mark.parametrize("kind", ["box", "heightfield", "mixed"])
def test_triangle_culling_and_kernels_find_every_earliest_hit(kind):
    # Against brute force over every triangle: the same drops hit, at the same fraction (to
    # rounding), for a small solid (boxes, tested in full) and large ones (culled by trees of
    # triangle centroids, one per size class: a few large faces among small ones).
    solid = (
        {"kind": "mesh", **_box_mesh()}
        if kind == "box"
        else {"kind": "heightfield", "origin": [-1, -1, 0], "cell": [0.1, 0.1],
              "heights": np.sin(np.arange(21 * 21).reshape(21, 21)).round(3).tolist()}
        if kind == "heightfield"
        else {"kind": "mesh", **_mixed_mesh()}
    )  # fmt: skip
    model, _ = sim.build(quiet(solids=[solid]), rng=np.random.default_rng(0))
    rng = np.random.default_rng(3)
    start = rng.uniform(-1.2, 1.2, (3000, 3))
    path, radius = rng.normal(0, 0.2, (3000, 3)), rng.uniform(1e-4, 5e-3, 3000)
    found = sim.solids.first_hits(model.solids, start, path, radius)
    (group,) = model.solids.triangle_groups
    assert (not group.trees) == (kind == "box")
    if kind == "mixed":
        assert len(group.trees) >= 2  # the cliff faces have their own tree
    rows, fraction = brute_triangle_hits(group, start, path, radius)
    assert len(rows) > 100 and np.array_equal(found.rows, rows)
    assert np.allclose(found.fraction, fraction, rtol=0, atol=1e-12)
    # Points near a face (|height| < reach along its normal, foot inside) by brute force.
    reach = rng.uniform(0.0, 0.05, 3000)
    offset = start[:, None, :] - group.a[None]
    height = np.einsum("ptk,tk->pt", offset, group.normal)
    foot = offset - height[..., None] * group.normal[None]
    u, v = np.einsum("ptk,tk->pt", foot, group.dual1), np.einsum("ptk,tk->pt", foot, group.dual2)
    near = ((np.abs(height) < reach[:, None]) & (u >= 0) & (v >= 0) & (u + v <= 1)).any(axis=1)
    assert near.sum() > 50 and np.array_equal(sim.solids.near_surface(model.solids, start, reach), near)


def _box_mesh():
    corners = [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
    faces = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
             [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]  # fmt: skip
    return {"vertices": corners, "triangles": faces}
