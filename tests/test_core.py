"""State bookkeeping: determinism, the mass ledger, emission, removal, capacity, searches."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from conftest import SCENES, quiet, run, scene

import sim
from pipeline import scenes
from sim import geometry, kernels, motion, neighbors, pairs, parallel, vec
from sim.step import SORT_INTERVAL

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
    assert not any(e.overflow.any() for e in events + other_events)  # a full capacity would couple them
    assert sum(len(e.mist) for e in events) != sum(len(e.mist) for e in other_events)  # the change acts
    assert [e.emitted_count for e in events] == [e.emitted_count for e in other_events]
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
        "absorbed": sum(int(e.removed_count[sim.Removal.ABSORBED]) for e in events),
        "expired": sum(int(e.removed_count[sim.Removal.EXPIRED]) for e in events),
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
        assert sum(e.emitted_count for e in events) == pytest.approx(500, abs=1)


def test_emitters_respect_their_time_window():
    spec = quiet(max_particles=5000, emitters=[{**JET, "rate": 1000, "start": 0.2, "stop": 0.4}])
    _, _, events = run(spec, 150)
    emitted = np.array([e.emitted_count for e in events])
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
    assert sum(int(e.removed_count[sim.Removal.ABSORBED]) for e in events) == 1
    assert sum(int(e.removed_count[sim.Removal.BOUNDS]) for e in events) == 1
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
    assert sum(int(e.overflow[sim.Overflow.EMISSION]) for e in events) > 0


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
    assert sum(bool(e.overflow[sim.Overflow.EMISSION]) for e in events) > 190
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
    after = sim.step(model, before, spec.dt, rng=rng).state
    old = dict(zip(before.water.live("id"), before.water.live("position")))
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


def test_step_does_not_modify_its_input():
    spec = scene(**BUSY)
    _, state, _ = run(spec, 100)
    snapshot = state.copy()
    model, _ = sim.build(spec, rng=np.random.default_rng(0))
    sim.step(model, state, spec.dt, rng=np.random.default_rng(1))
    for name in sim.Particles.FIELDS:
        assert np.array_equal(state.water.live(name), snapshot.water.live(name))
    assert state.time == snapshot.time and state.water.count == snapshot.water.count


def test_a_donated_step_advances_its_input_in_place_to_the_same_result():
    """Donating the state, as a run's loop does, changes where the result lives, not what it is:
    through emission, contacts, splits, mist and the spatial re-sorts of the rows (every
    SORT_INTERVAL steps), every field and event count equals the pure step's, bit for bit."""
    spec = scene(**BUSY)
    steps = 3 * SORT_INTERVAL + 5
    pure_rng, donated_rng = sim.Streams.from_seed(5), sim.Streams.from_seed(5)
    model, pure = sim.build(spec, rng=pure_rng)
    _, donated = sim.build(spec, rng=donated_rng)
    for _ in range(steps):
        kept = pure
        a = sim.step(model, pure, spec.dt, rng=pure_rng)
        b = sim.step(model, donated, spec.dt, rng=donated_rng, donate=True)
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


def brute_pairs(points, reach):
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    i, j = np.nonzero(np.triu(d <= reach[:, None] + reach[None], k=1))
    return {(a, b) for a, b in zip(i, j)}


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("far_share", [None, 0.0, 0.01, 0.5])
def test_candidate_pairs_match_brute_force(monkeypatch, rng, threads, far_share):
    """Pairs within the sum of their reaches, whether one reach serves all (None: a scalar),
    a few points reach far (they search their own balls) or many do; one task, or slabs on
    several threads."""
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)  # slabs whenever there are threads
    points = rng.uniform(0, 1, (1500, 3))
    reach = np.full(1500, 0.025)
    if far_share is not None:
        reach[rng.random(1500) < far_share] = rng.uniform(0.03, 0.1)
    found = neighbors.candidate_pairs(points, 0.025 if far_share is None else reach, threads=threads)
    assert len(found) == len({tuple(p) for p in found})  # no duplicates
    assert (found[:, 0] < found[:, 1]).all()
    assert {tuple(p) for p in found} == brute_pairs(points, reach)


@pytest.mark.parametrize("threads", [1, 3])
def test_a_pair_list_holds_each_pair_within_reach_once_however_it_was_cut(monkeypatch, rng, threads):
    """A list's pairs are the pairs within twice its half reach, each once, in one search or
    in slabs on several threads (the slab holding a pair's lower point alone reports it); the
    list keeps its trees and holds its pairs only once."""
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)
    points = rng.uniform(0, 1, (1500, 3))
    reach, ids = np.full(1500, 0.02), np.arange(1500)
    tasks, half = neighbors.PairList.tasks(points, reach, ids, threads, 0.25)
    listed = neighbors.PairList.of(parallel.run_all(tasks, threads), points, ids, half, 0.25)
    assert len(listed.parts) == (1 if threads == 1 else max(neighbors.SLABS, threads + 1))
    pairs = {tuple(p) for p in listed.pairs}
    assert len(pairs) == len(listed.pairs)
    assert pairs == brute_pairs(points, np.full(1500, half))
    assert all(len(part.pairs) == 0 and part.tree is not None for part in listed.parts)


def brute_touching(start, path, radius):
    """Pairs whose spheres first touch while approaching along their paths, by brute force."""
    i, j = np.triu_indices(len(start), k=1)
    p0, dp = start[i] - start[j], path[i] - path[j]
    a, b = (dp * dp).sum(1), (p0 * dp).sum(1)
    closest = np.clip(-b / np.where(a > 0, a, 1.0), 0.0, 1.0)
    gap = p0 + closest[:, None] * dp
    touch = (b < 0) & ((gap * gap).sum(1) < (radius[i] + radius[j]) ** 2)
    return {(a, b) for a, b in zip(i[touch], j[touch])}


def touching(candidates, start, path, radius):
    touches = pairs.first_touch(candidates, start, start + path, np.zeros(len(radius)), radius)
    return set(zip(touches.i.tolist(), touches.j.tolist()))


@pytest.mark.parametrize("bend", [0.0, 1e-4, 0.05])
def test_predicted_pair_search_finds_exactly_the_touching_pairs(monkeypatch, rng, bend):
    """Started on drag-free predicted paths, the search finds the pairs that touch along the
    actual paths, whether they bent a little (within the margin) or far (searched again)."""
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)  # slab tasks, as for large sets
    start = rng.uniform(0, 0.3, (1200, 3))
    velocity = rng.normal(0, 2.0, (1200, 3))
    radius = rng.uniform(0.002, 0.006, 1200)
    gravity, dt = np.array([0.0, 0.0, -9.81]), 0.004
    path = velocity * dt + 0.5 * dt * dt * gravity + rng.normal(0, bend, (1200, 3))
    flight = motion.Flight(start, velocity, np.zeros(1200), count=1200)
    search = neighbors.PairSearch(threads=2)
    moved = []
    ids = np.arange(1200)
    search.beside(lambda: moved.append(True), flight, radius, ids, gravity, dt)
    assert moved == [True]
    found = touching(search.candidates(start, path, radius, ids), start, path, radius)
    expected = brute_touching(start, path, radius)
    assert len(expected) > 20
    assert found == expected
    plain = neighbors.PairSearch(threads=1)
    plain.beside(lambda: None, flight, radius, ids, gravity, dt)
    assert touching(plain.candidates(start, path, radius, ids), start, path, radius) == expected


@pytest.mark.parametrize("threads", [1, 2])
def test_a_reused_pair_list_finds_exactly_the_touching_pairs(monkeypatch, rng, threads):
    """A later step reuses the list while few drops stray: rows permuted, drops gone, new
    drops born, some thrown far. The candidates still hold every pair that touches, as brute
    force finds them, and the list served (it was not rebuilt)."""
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)
    monkeypatch.setattr(neighbors, "LIST_POINTS", 100)  # lists kept, as for large sets
    count, dt = 1500, 0.004
    start = rng.uniform(0, 0.3, (count, 3))
    velocity = rng.normal(0, 1.0, (count, 3)) + np.array([0.0, 0.0, -4.0])
    radius = rng.uniform(0.002, 0.006, count)
    ids = np.arange(count)
    first = neighbors.PairSearch(threads=threads)
    first.candidates(start, velocity * dt, radius, ids)
    listed = first.kept()
    assert listed is not None and listed.served == 1
    # The next step: the drops moved on; 30 left, 20 were born, 10 were knocked far off course.
    keep = np.sort(rng.choice(count, count - 30, replace=False))
    order = rng.permutation(len(keep))
    start2 = (start + velocity * dt)[keep][order]
    velocity2 = velocity[keep][order]
    velocity2[:10] += rng.normal(0, 20.0, (10, 3))
    radius2, ids2 = radius[keep][order], ids[keep][order]
    start2 = np.concatenate([start2, rng.uniform(0, 0.3, (20, 3))])
    velocity2 = np.concatenate([velocity2, rng.normal(0, 1.0, (20, 3))])
    radius2, ids2 = np.concatenate([radius2, rng.uniform(0.002, 0.006, 20)]), np.r_[ids2, np.arange(count, count + 20)]
    second = neighbors.PairSearch(threads=threads, listed=listed)
    path2 = velocity2 * dt
    found = touching(second.candidates(start2, path2, radius2, ids2), start2, path2, radius2)
    assert second.listed is listed  # reused, not rebuilt
    assert len(second._view.strays) >= 30  # the new and the knocked drops search for themselves
    expected = brute_touching(start2, path2, radius2)
    assert len(expected) > 20
    assert found == expected


def test_a_drop_settles_only_while_its_reach_plus_drift_fits_the_list(rng):
    """Settled drops need reach + drift <= half the list radius (drift: the move since the
    list, less the water's common shift); a drop beyond that searches for itself, as do new
    drops and none of the others."""
    points = rng.uniform(0, 1, (400, 3))
    reach = np.full(400, 0.01)
    ids = np.arange(400)
    tasks, half = neighbors.PairList.tasks(points, reach, ids, 1, 1.0)
    listed = neighbors.PairList.of(parallel.run_all(tasks), points, ids, half, 1.0)
    assert half == pytest.approx(0.02)
    moved = points + np.array([0.3, 0.0, -0.2])  # the common shift: no drift
    wider = reach.copy()
    moved[0, 0] += 0.5 * half  # drift 0.5 half, reach 0.4 half: settled
    wider[0] = 0.4 * half
    moved[1, 0] += 0.5 * half  # drift 0.5 half, reach 0.6 half: strays
    wider[1] = 0.6 * half
    moved[2, 1] += 1.01 * half  # drift beyond half alone: strays
    view = listed.view(moved, wider, np.r_[ids[:-1], 999])  # the last drop is new
    assert view.strays.tolist() == [1, 2, 399]


@pytest.mark.parametrize("spread", [1, 100])  # ids found in a table, or by a binary search
def test_merged_and_split_water_is_matched_to_the_list_under_its_parents_id(rng, spread):
    """A blob (a new id, its heavier drop's id as its parent's) and the halves of a split (new
    ids, their parent's id) settle on their parent's listed row while their drift fits, so
    merging water does not search for itself; two halves cannot both hold one row (the first
    settles, the second strays). The pairs within reach are all found either way:
    |m_i - m_j| <= a_i + a_j, checked against every pair."""
    points = rng.uniform(0, 0.3, (300, 3))
    reach = np.full(300, 0.004)
    ids = np.arange(300) * spread
    tasks, half = neighbors.PairList.tasks(points, reach, ids, 1, 1.0)
    listed = neighbors.PairList.of(parallel.run_all(tasks), points, ids, half, 1.0)
    assert (listed.table is None) == (spread > 1)
    moved = points + np.array([0.0, 0.0, -0.05])  # the common shift
    now_ids, parents = ids.copy(), np.full(300, -1)
    now_ids[10], parents[10] = 10**6, ids[10]  # drop 10 merged into a blob, a little off its path
    moved[10, 0] += 0.2 * half
    now_ids[[7, 20]], parents[[7, 20]] = [10**6 + 1, 10**6 + 2], ids[7]  # drop 7 split: halves in rows 7, 20
    moved[[7, 20]] = moved[7] + np.array([[0.1, 0, 0], [-0.1, 0, 0]]) * half
    alone = listed.view(moved, reach, now_ids)
    assert alone.strays.tolist() == [7, 10, 20]
    view = listed.view(moved, reach, now_ids, parents=parents)
    assert view.strays.tolist() == [20]
    assert view.row_of[[7, 10, 20]].tolist() == [7, 10, -1]
    gap = np.linalg.norm(moved[:, None] - moved[None], axis=-1)
    i, j = np.nonzero(np.triu(gap <= reach[:, None] + reach[None], 1))
    for found in (alone, view):
        assert found.pairs().tolist() == np.column_stack([i, j]).tolist()


def test_reusing_the_pair_list_changes_no_result(monkeypatch):
    """The pair list only saves work: stepping with every step's list thrown away gives the
    same state to the bit, and lists did serve later steps."""
    monkeypatch.setattr(neighbors, "LIST_POINTS", 100)  # lists kept, as for large sets
    spec = scene(**BUSY)
    model, state = sim.build(spec, rng=np.random.default_rng(4))
    fresh = state.copy()
    reused, fresh_rng, served = np.random.default_rng(5), np.random.default_rng(5), []
    for _ in range(120):
        state = sim.step(model, state, spec.dt, rng=reused).state
        served.append(0 if state.pair_list is None else state.pair_list.served)
        fresh.pair_list = None
        fresh = sim.step(model, fresh, spec.dt, rng=fresh_rng).state
    assert sum(s > 0 for s in served) >= 30, served
    for name in sim.Particles.FIELDS:
        assert np.array_equal(state.water.live(name), fresh.water.live(name)), name
    for name in sim.Mist.FIELDS:
        assert np.array_equal(state.mist.live(name), fresh.mist.live(name)), name


def tall_fall(count, rng, dt=0.004, height=6.0, splash=0.1):
    """Paths (start, path, radius) of drops in a curtain ``height`` m tall that fell from rest at
    its top: speed sqrt(2 g (top - z)), plus a spread of 0.3 m/s, a share ``splash`` of them
    splashing."""
    z = rng.uniform(0, height, count)
    start = np.column_stack([rng.uniform(0, 0.4, count), rng.normal(0, 0.01, count), z])
    velocity = np.column_stack([np.zeros(count), np.zeros(count), -np.sqrt(2 * 9.81 * (height + 0.05 - z))])
    velocity += rng.normal(0, 0.3, (count, 3))
    splash = rng.uniform(size=count) < splash
    velocity[splash] = rng.normal(0, 3.0, (int(splash.sum()), 3))
    return start, velocity * dt, rng.uniform(0.002, 0.006, count)


def test_the_drift_follows_a_fall_and_bounds_its_own_slope(rng):
    """In a tall fall the common shift follows the height (drops near the crest move less than
    those near the pool), and |c(z1) - c(z2)| <= slope |z1 - z2| for any two heights, the one
    property the searches rely on; water at one height, or too little, gets one shift."""
    start, path, radius = tall_fall(30000, rng, splash=0.002)
    midpoint, reach, drift = neighbors.search_points(start, path, radius)
    assert len(drift.height) > 8 and 0 < drift.slope <= neighbors.DRIFT_SLOPE
    assert drift.at(np.array([5.9]))[0, 2] > 0.5 * drift.at(np.array([0.5]))[0, 2]  # slower high up
    z = rng.uniform(-1, 7, (2, 20000))
    change = vec.norm(drift.at(z[0]) - drift.at(z[1]))
    assert (change <= drift.slope * np.abs(z[0] - z[1]) * (1 + 1e-12) + 1e-18).all()
    # r + |d - c(z)| / 2, widened by 1 / (1 - slope / 2): the motion relative to the height's.
    own = radius + 0.5 * vec.norm(path - drift.at(midpoint[:, 2]))
    np.testing.assert_allclose(reach, own / (1 - 0.5 * drift.slope), rtol=1e-12)
    assert np.median(reach) < np.median(radius + 0.5 * vec.norm(path - np.median(path, axis=0)))
    flat = neighbors.Drift.of(np.zeros(5000), rng.normal(0, 1, (5000, 3)))
    assert flat.slope == 0 and len(flat.height) == 1
    assert neighbors.Drift.of(np.arange(100.0), rng.normal(0, 1, (100, 3))).slope == 0


@pytest.mark.parametrize("threads", [1, 2])
def test_a_tall_fall_finds_exactly_the_touching_pairs_step_after_step(monkeypatch, rng, threads):
    """With the drift following the fall's acceleration, the search, its list over later
    steps and the drops near changed paths still give every pair that touches (brute force)."""
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)
    monkeypatch.setattr(neighbors, "LIST_POINTS", 100)
    monkeypatch.setattr(neighbors, "DRIFT_SAMPLES", 16)  # a drift of several slabs for few drops
    count, dt = 2500, 0.004
    start, path, radius = tall_fall(count, rng, dt, height=1.5, splash=0.002)
    start[:, 0] *= 0.1  # dense: about 500 touching pairs
    ids = np.arange(count)
    listed, served = None, []
    for _ in range(4):
        search = neighbors.PairSearch(threads=threads, listed=listed)
        found = touching(search.candidates(start, path, radius, ids), start, path, radius)
        assert search._drift.slope > 0
        expected = brute_touching(start, path, radius)
        assert len(expected) > 20
        assert found == expected
        changed = rng.choice(count, 40, replace=False)
        begin = rng.uniform(0, 1, 40)
        rate = rng.normal(0, 0.03, (40, 3))
        origin = start[changed] + begin[:, None] * path[changed] - begin[:, None] * rate
        near = {
            (int(changed[k]), int(row)) for k, row in search.near(*search.frame(origin, rate, begin, radius[changed]))
        }
        lines_origin, lines_rate, lines_begin = start.copy(), path.copy(), np.zeros(count)
        lines_origin[changed], lines_rate[changed], lines_begin[changed] = origin, rate, begin
        for row in changed:
            others = np.column_stack([np.full(count, row), np.arange(count)])[np.arange(count) != row]
            hit = pairs.first_touch(others, lines_origin, lines_origin + lines_rate, lines_begin, radius)
            unchanged = ~np.isin(hit.j, changed)
            assert {(int(row), int(j)) for j in hit.j[unchanged]} <= near
        listed = search.kept()
        served.append(0 if listed is None else listed.served)
        start = start + path  # on to the next step, each drop accelerating a little
        path = path + np.array([0.0, 0.0, -9.81 * dt * dt])
        knocked = rng.choice(count, 60, replace=False)  # and some knocked off course: strays
        path[knocked] += rng.normal(0, 0.01, (60, 3))
    assert max(served) >= 2, served  # the list did serve later steps


def falling_sheet(count: int, rng: np.random.Generator, height: float = 0.3):
    """A model and state of ``count`` drops ~1 cm apart in a vertical sheet ``height`` m tall,
    falling at 4 m/s with a little spread, above an absorbing pool, in a crosswind."""
    width = count * 1e-4 / height
    spec = scene(
        duration=1.0,
        max_particles=int(count * 1.2),
        collision={"bounce_speed": 1.0},
        materials={"pool": {"absorb": True}},
        solids=[{"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "pool"}],
        winds=[{"kind": "uniform", "direction": [0, 1, 0], "speed": 3.0}],
        bounds={"min": [-1, -1, -0.5], "max": [width + 1, 1, height + 2]},
    )
    model, state = sim.build(spec, rng=rng)
    position = np.column_stack(
        [rng.uniform(0, width, count), rng.normal(0, 0.01, count), 0.5 + rng.uniform(0, height, count)]
    )
    velocity = np.column_stack([np.zeros(count), rng.normal(0, 0.05, count), rng.normal(-4.0, 0.3, count)])
    radius = np.clip(rng.lognormal(np.log(1.5e-3), 0.2, count), 4e-4, 4e-3)
    return spec, model, sim.spawn_water(model, state, position, velocity, radius)


@pytest.mark.parametrize("height", [0.3, 3.0])
def test_successors_built_in_the_background_change_no_result(monkeypatch, height):
    """On several threads a list that will wear out has a successor built in the background
    for a step LEAD steps on, which takes over before that step. Stepping a falling sheet so
    (a short one, and one tall enough for its drift to follow the height) gives the same state
    to the bit as stepping with every step's list thrown away, and successors did take over."""
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)  # background lists for small sets
    monkeypatch.setattr(neighbors, "LIST_POINTS", 100)
    taken, take_over = [], neighbors.PairSearch._take_over
    monkeypatch.setattr(neighbors.PairSearch, "_take_over", lambda self: taken.append(1) or take_over(self))
    spec, model, state = falling_sheet(4000, np.random.default_rng(4), height)
    fresh = state.copy()
    stepped, fresh_rng = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(40):
        state = sim.step(model, state, spec.dt, rng=stepped, threads=2).state
        fresh.pair_list = None
        fresh = sim.step(model, fresh, spec.dt, rng=fresh_rng).state
    assert len(taken) >= 5, len(taken)
    for name in sim.Particles.FIELDS:
        assert np.array_equal(state.water.live(name), fresh.water.live(name)), name
    for name in sim.Mist.FIELDS:
        assert np.array_equal(state.mist.live(name), fresh.mist.live(name)), name


@pytest.mark.parametrize("ahead", [0, 1, 4])
def test_predicted_search_points_follow_the_drag_free_paths(rng, ahead):
    """A list built ahead holds each drop's search point of the step ``ahead`` steps on: the
    midpoint of its path x0 + v s + g s^2 / 2 over that step (s from its launch at a fraction
    ``begin`` of this step), and a reach covering that path: r + |d - c| / 2 with d the step's
    displacement and c their common part (this step's path of a late drop is its chord,
    extended back to the step's start)."""
    count, dt, gravity = 400, 0.004, np.array([0.0, 0.0, -9.81])
    start, velocity = rng.uniform(0, 1, (count, 3)), rng.normal(0, 3, (count, 3))
    begin = np.where(rng.uniform(size=count) < 0.3, rng.uniform(0, 1, count), 0.0)
    radius = rng.uniform(0.001, 0.003, count)
    flight = motion.Flight(start, velocity, begin, count=count)
    points, reach = neighbors._predicted(flight, radius, gravity, dt, ahead)

    def at(fraction):  # where each drop is at a fraction of this step (extended back: its chord)
        s = (np.maximum(fraction, begin) - begin) * dt
        x = start + velocity * s[:, None] + 0.5 * gravity * (s * s)[:, None]
        if ahead == 0:  # this step: straight chords through the launch point
            end = start + velocity * ((1 - begin) * dt)[:, None] + 0.5 * gravity * (((1 - begin) * dt) ** 2)[:, None]
            chord = (end - start) / (1 - begin)[:, None]
            return start + (fraction - begin)[:, None] * chord
        return x

    first, last = at(np.full(count, float(ahead))), at(np.full(count, ahead + 1.0))
    rounding = 1e-12 * (1 + ahead)
    np.testing.assert_allclose(points, 0.5 * (first + last), atol=rounding)
    step = last - first
    _, expected, _ = neighbors.search_points(first, step, radius)
    np.testing.assert_allclose(reach, expected, atol=1e-9)


def test_dense_water_thins_a_serving_list_skin_to_the_thinnest_but_short_service_to_none(rng):
    """Skin policy (changes the work, never the pairs): a list holding more than
    LIST_PAIRS_PER_POINT pairs per drop passes on half its skin, down to SKIN_RANGE[0] and no
    further while it serves (dense water is where reuse pays most: Niagara's pool stepped in
    about 330 ms on the thinnest skin and 460 ms with none, every step searched afresh); only
    a list that served at most one step after its own passes on none; a sparse list that
    served LONG_SERVICE steps passes on half as much again."""
    points = rng.uniform(0.0, 0.1, (4000, 3))  # dense: thousands of pairs within 2 half
    ids = np.arange(4000)
    tasks, half = neighbors.PairList.tasks(points, np.full(4000, 0.004), ids, 1, neighbors.SKIN)
    dense = neighbors.PairList.of([task() for task in tasks], points, ids, half, neighbors.SKIN)
    assert len(dense.pairs) > neighbors.LIST_PAIRS_PER_POINT * len(points)
    thinnest = neighbors.SKIN_RANGE[0]
    serving = dataclasses.replace(dense, served=3, age=3)
    assert serving.next_skin() == 0.5 * neighbors.SKIN
    assert dataclasses.replace(serving, skin=thinnest).next_skin() == thinnest
    assert dataclasses.replace(serving, skin=1.5 * thinnest).next_skin() == thinnest
    short = dataclasses.replace(dense, skin=thinnest, served=1, age=1)
    assert short.next_skin() == 0.0
    assert short.next_skin(early=True) == thinnest  # a successor started early is not judged
    sparse = dataclasses.replace(dense, pairs=dense.pairs[:10], served=neighbors.LONG_SERVICE, age=4)
    assert sparse.next_skin() == 1.5 * neighbors.SKIN


def test_a_successor_that_predicted_badly_still_finds_exactly_the_touching_pairs(monkeypatch, rng):
    """Built on predictions that all went wrong (the drops were thrown elsewhere), a successor
    that takes over serves with most drops searching for themselves: the candidates still hold
    every pair that touches, as brute force finds them."""
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)
    monkeypatch.setattr(neighbors, "LIST_POINTS", 100)
    count, dt, gravity = 1500, 0.004, np.array([0.0, 0.0, -9.81])
    start = rng.uniform(0, 0.3, (count, 3))
    velocity = rng.normal(0, 1.0, (count, 3))
    radius = rng.uniform(0.002, 0.006, count)
    ids = np.arange(count)
    first = neighbors.PairSearch(threads=2)
    first.candidates(start, velocity * dt, radius, ids)
    listed = dataclasses.replace(first.kept(), prepare=True)
    second = neighbors.PairSearch(threads=2, listed=listed)
    wrong = motion.Flight(start, -velocity + rng.normal(0, 5.0, (count, 3)), np.zeros(count), count=count)
    second.beside(lambda: None, wrong, radius, ids, gravity, dt)  # launches the successor
    assert second._successor is not None
    second.candidates(start, velocity * dt, radius, ids)
    third = neighbors.PairSearch(threads=2, listed=dataclasses.replace(second.kept(), launched=neighbors.LEAD))
    assert third._taken_over and third.listed is not listed
    start3 = start + velocity * dt
    path3 = velocity * dt
    found = touching(third.candidates(start3, path3, radius, ids), start3, path3, radius)
    assert len(third._view.strays) > count // 2
    expected = brute_touching(start3, path3, radius)
    assert len(expected) > 20
    assert found == expected


@pytest.mark.parametrize("threads", [1, 2])
def test_the_search_finds_every_drop_a_changed_path_can_touch(monkeypatch, rng, threads):
    """Later contact rounds ask the search which drops lie near a path part that changed
    (from a fraction begin of the step to its end): a superset of those it can touch."""
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)
    count = 1500
    start = rng.uniform(0, 0.3, (count, 3))
    path = rng.normal(0, 0.01, (count, 3)) + np.array([0.02, 0, -0.03])
    radius = rng.uniform(0.002, 0.006, count)
    search = neighbors.PairSearch(threads=threads)
    ids = np.arange(count)
    flight = motion.Flight(start, path / 0.004, np.zeros(count), count)
    search.beside(lambda: None, flight, radius, ids, np.zeros(3), 0.004)
    search.candidates(start, path, radius, ids)
    # 60 drops continue on new paths from fractions of the step, in new directions.
    changed = rng.choice(count, 60, replace=False)
    begin = rng.uniform(0, 1, 60)
    rate = rng.normal(0, 0.05, (60, 3))
    origin = start[changed] + begin[:, None] * path[changed] - begin[:, None] * rate
    near = search.near(*search.frame(origin, rate, begin, radius[changed]))
    found = {(int(changed[k]), int(row)) for k, row in near}
    lines_origin, lines_rate = start.copy(), path.copy()
    lines_begin = np.zeros(count)
    for k, row in enumerate(changed):
        candidates = np.column_stack([np.full(count, row), np.arange(count)])
        candidates = candidates[candidates[:, 1] != row]
        o, r, b = lines_origin.copy(), lines_rate.copy(), lines_begin.copy()
        o[row], r[row], b[row] = origin[k], rate[k], begin[k]
        candidates = np.sort(candidates, axis=1)
        touches = pairs.first_touch(candidates, o, o + r, b, radius)
        for i, j in zip(touches.i, touches.j):
            other = j if i == row else i
            assert (int(row), int(other)) in found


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


def test_any_thread_count_gives_the_same_steps(monkeypatch):
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)  # the predicted search on slabs
    spec = scene(**BUSY)
    assert parallel.run_all([threading.get_ident, threading.get_ident], 1) == [threading.get_ident()] * 2
    _, one, _ = run(spec, 60, threads=1)
    assert one.water.count > 100
    for threads in (2, 3):
        _, other, _ = run(spec, 60, threads=threads)
        for name in sim.Particles.FIELDS:
            assert np.array_equal(one.water.live(name), other.water.live(name)), (threads, name)
        for name in sim.Mist.FIELDS:
            assert np.array_equal(one.mist.live(name), other.mist.live(name)), (threads, name)
    with pytest.raises(ValueError, match=">= 1"):
        parallel.run_all([lambda: None], 0)


def test_pair_order_does_not_depend_on_how_the_search_is_cut(monkeypatch, rng):
    points = rng.uniform(0, 1, (3000, 3))
    reach = rng.uniform(0.01, 0.03, 3000)
    whole = neighbors.candidate_pairs(points, reach)
    monkeypatch.setattr(neighbors, "PARALLEL_POINTS", 100)
    for slabs in (2, 3, 7):
        monkeypatch.setattr(neighbors, "SLABS", slabs)
        assert np.array_equal(neighbors.candidate_pairs(points, reach, threads=2), whole)
    assert (whole[:, 0] < whole[:, 1]).all()


def test_cell_means_match_brute_force_over_a_global_grid(rng):
    points = rng.uniform(-1, 1, (3000, 3))
    values = rng.normal(0, 1, (3000, 3))
    query = rng.uniform(-0.2, 0.3, (200, 3))  # a corner of the cloud: most points are skipped
    size = 0.1
    mean = neighbors.cell_mean(query, points, values, size)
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
        kernels.add_wind(total, layout, base, low, high, 0.5, True, np.zeros(0))
        results.append(total)
    total = np.zeros((1000, 3))
    kernels.add_wind(total, points, base, low, high, 0, True, np.zeros(0))  # falloff given as an int
    assert all(np.array_equal(results[0], other) for other in results[1:])
    assert len(kernels.add_wind.dispatcher.signatures) == 1
    with pytest.raises(TypeError):
        kernels.add_wind(total, points.astype(np.float32), base, low, high, 0.5, True, np.zeros(0))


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
        found = kernels.plane_hits(
            layout(start), layout(path), radius, offset, normal, rows, found_fraction, found_contact
        )
        assert np.array_equal(rows[:found], hit)
        assert np.allclose(found_fraction[:found], fraction, rtol=1e-12, atol=0)
        assert np.allclose(found_contact[:found], contact, rtol=0, atol=1e-15)
    # Crossing drops end on the plane at their contact: (contact . n - c) = r.
    crossing = fraction > 0
    assert np.allclose(contact[crossing] @ normal - offset, radius[hit][crossing], rtol=0, atol=1e-12)


@pytest.mark.parametrize("spread", [1.0, 1e5])
def test_cell_counts_match_brute_force_in_a_table_and_in_a_hash(rng, spread):
    """Points sharing a cell are counted exactly, whether the occupied box is small enough for
    a table or so wide (clusters 100 km apart) that a hash table counts them."""
    centres = rng.uniform(-spread, spread, (20, 3))
    points = centres[rng.integers(0, 20, 4000)] + rng.normal(0, 0.05, (4000, 3))
    columns = [points[:, 0] / 0.03, points[:, 1] / 0.02, points[:, 2] / 0.05]
    counts = np.empty(4000, dtype=np.int64)
    kernels.cell_counts(*columns, counts)
    _, inverse, sizes = np.unique(np.floor(np.column_stack(columns)), axis=0, return_inverse=True, return_counts=True)
    assert np.array_equal(counts, sizes[inverse.ravel()] - 1)
    assert counts.max() > 5


@pytest.mark.parametrize("crowd", [0.02, 0.08])
def test_ball_searches_find_every_point_within_each_radius(rng, crowd):
    """``within`` returns every (centre, point) pair closer than the centre's radius and none
    farther than a relative 1e-9 beyond, for centres in sparse water (nearest-neighbour
    queries, some asked again for more) and in crowded water (lists)."""
    points = rng.uniform(0, 1, (20000, 3))
    tree = neighbors.build_tree(points)
    centre = rng.uniform(0, 1, (500, 3))
    radius = rng.uniform(0.5, 1.5, 500) * crowd
    radius[:20] *= 4  # a few reach far: more than 8 neighbours
    k, j = neighbors.within(tree, centre, radius)
    distance = vec.norm(centre[k] - points[j])
    assert (distance <= radius[k] * (1 + 1e-9)).all()
    gap = np.linalg.norm(centre[:, None, :] - points[None, :, :], axis=2)
    expected = set(zip(*np.nonzero(gap <= radius[:, None])))
    assert expected <= set(zip(k.tolist(), j.tolist())) and len(expected) > 100


def test_wind_cell_counts_and_cell_means(rng):
    points = np.array([[0.001, 0.01, 0.01], [0.002, 0.02, 0.03], [0.003, 0.04, 0.04], [0.5, 0.0, 0.0]])
    counts = neighbors.count_in_wind_cells(points, np.array([1.0, 0, 0]), width=0.05, depth=0.02)
    assert list(counts) == [2, 2, 2, 0]
    query = np.array([[0.01, 0.01, 0.01], [3.0, 3.0, 3.0]])
    values = np.array([[1.0, 0, 0], [3.0, 0, 0], [5.0, 0, 0], [100.0, 0, 0]])
    mean = neighbors.cell_mean(query, points, values, 0.1)
    assert np.allclose(mean, [[3.0, 0, 0], [0, 0, 0]])


def test_unique_pairs_are_the_distinct_unordered_pairs_sorted_by_i_then_j(rng):
    """Each pair once, as (min, max), in lexicographic order, however the input held it."""
    a, b = rng.integers(0, 300, 4000), rng.integers(0, 300, 4000)
    pairs = np.column_stack([a, b])[a != b]
    expected = sorted({(min(i, j), max(i, j)) for i, j in pairs.tolist()})
    assert neighbors.unique_pairs(pairs).tolist() == [list(p) for p in expected]


@pytest.mark.parametrize("distinct", [1, 7, 500, 10**9])
def test_the_fast_stable_argsort_is_numpys_stable_argsort(rng, distinct):
    """Equal keys keep their index order (as numpy's stable sort), however many ties there
    are: all keys equal, a few values, some ties, almost none."""
    keys = rng.integers(0, distinct, 5000).astype(np.uint64)
    assert np.array_equal(neighbors.stable_argsort(keys), np.argsort(keys, kind="stable"))


def test_morton_order_is_a_permutation_that_groups_neighbours(rng):
    points = rng.uniform(0, 1, (4096, 3))
    order = neighbors.morton_order(points)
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
    # Arrays are sized to the capacity but only live rows may be touched each step.
    import time

    spec = scene(
        max_particles=20_000_000,
        mist={"max_particles": 20_000_000},
        emitters=[JET],
        solids=[POOL],
        materials={"pool": {"absorb": True}},
    )
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    begin = time.perf_counter()
    _, state, _ = run(spec, 25, state, model)
    assert state.water.count > 0
    assert time.perf_counter() - begin < 3.0  # 25 steps of ~200 drops; touching 20M rows takes minutes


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
    mean = neighbors.cell_mean(query, points, values, 0.5)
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
