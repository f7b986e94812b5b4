"""Drops meeting drops (sim.pairs, sim.contacts): fast pairs bounce, slow pairs coalesce, every
contact at its moment within the step."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import quiet, run, scene, spawn

import sim
from sim import pairs

FREE = {"physics": {"drag": False, "gravity": [0, 0, 0]}, "mist": {"enabled": False}}
SIGMA, RHO = 0.0728, 998.0


def head_on_pairs(spec, speed, count=1, separation=0.01, radius=1e-3, offset=0.0002):
    """``count`` pairs 1 m apart, each two drops closing head-on at ``speed``."""
    centres = np.column_stack([np.arange(count) * 1.0, np.zeros(count), np.zeros(count)])
    left = centres + np.array([-separation / 2, 0, 0])
    right = centres + np.array([separation / 2, offset, 0])
    position = np.vstack([left, right])
    velocity = np.vstack([np.tile([speed / 2, 0, 0], (count, 1)), np.tile([-speed / 2, 0, 0], (count, 1))])
    return spawn(spec, position, velocity, radius)


def outcomes(events):
    found = np.concatenate([e.pairs.outcome for e in events])
    values, counts = np.unique(found, return_counts=True)
    return {sim.PairOutcome(v): int(c) for v, c in zip(values, counts)}


def momentum(state):
    w = state.water
    return (w.live("mass")[:, None] * w.live("velocity")).sum(axis=0)


def energy(state):
    w = state.water
    return 0.5 * np.sum(w.live("mass") * np.sum(w.live("velocity") ** 2, axis=1))


def test_slow_drops_coalesce_conserving_mass_momentum_and_volume():
    spec = scene(collision={"bounce_speed": 1.0}, **FREE)
    model, state = head_on_pairs(spec, speed=0.5)
    state = sim.spawn_water(model, state, [[0.0, 0.5, 0.0]], [[0.0, -0.1, 0.0]], 1e-3)  # a bystander
    mass, before = state.water.live("mass").sum(), momentum(state)
    _, state, events = run(spec, 10, state, model)
    assert outcomes(events) == {sim.PairOutcome.COALESCE: 1}
    assert state.water.count == 2
    assert state.water.live("mass").sum() == pytest.approx(mass, rel=1e-15)
    assert np.allclose(momentum(state), before, rtol=1e-13, atol=1e-20)
    blob = np.flatnonzero(state.water.live("state") == sim.ParticleState.COALESCED)
    assert len(blob) == 1
    assert state.water.radius[blob[0]] == pytest.approx(1e-3 * 2 ** (1 / 3), rel=1e-12)


def test_fast_drops_bounce_conserving_momentum_without_gaining_energy():
    # J = -(1 + e) v_rel.n / (1/m_i + 1/m_j) along the line of centres.
    spec = scene(collision={"bounce_speed": 1.0, "restitution": 0.7}, **FREE)
    model, state = head_on_pairs(spec, speed=4.0)
    before_momentum, before_energy = momentum(state), energy(state)
    _, state, events = run(spec, 5, state, model)
    assert outcomes(events) == {sim.PairOutcome.BOUNCE: 1}
    assert np.allclose(momentum(state), before_momentum, atol=1e-18)
    assert energy(state) < before_energy
    assert state.water.velocity[0, 0] < 0 < state.water.velocity[1, 0]  # moving apart


def test_a_bounce_restores_the_restitution_times_the_approach_speed():
    # Equal drops exactly head-on: the normal relative speed after is e times the one before.
    spec = scene(collision={"bounce_speed": 1.0, "restitution": 0.7}, **FREE)
    model, state = head_on_pairs(spec, speed=4.0, offset=0.0)
    _, state, _ = run(spec, 1, state, model)
    assert state.water.velocity[1, 0] - state.water.velocity[0, 0] == pytest.approx(0.7 * 4.0, rel=1e-12)


def test_bounces_in_a_crowd_never_add_energy(rng):
    spec = scene(max_particles=3000, collision={"bounce_speed": 0.0, "restitution": 1.0}, **FREE)
    model, state = spawn(spec, rng.uniform(-0.05, 0.05, (2000, 3)), rng.normal(0, 2, (2000, 3)), 2e-3)
    before_momentum, before_energy = momentum(state), energy(state)
    _, state, events = run(spec, 5, state, model)
    assert sum(len(e.pairs) for e in events) > 100
    assert np.allclose(momentum(state), before_momentum, atol=1e-12)
    assert energy(state) <= before_energy * (1 + 1e-12)


def test_chains_of_slow_contacts_merge_into_one_blob():
    spec = scene(collision={"bounce_speed": 5.0}, **FREE)
    # Five drops in a row, each closing on its neighbour (all four gaps close at 1.7 ms): pairs
    # merge into blobs, and the blobs, still closing, merge in turn.
    positions = np.column_stack([np.arange(5) * 0.0025, np.zeros(5), np.zeros(5)])
    velocities = np.column_stack([-(np.arange(5) - 2) * 0.3, np.zeros(5), np.zeros(5)])
    model, state = spawn(spec, positions, velocities, 1e-3)
    mass, before = state.water.live("mass").sum(), momentum(state)
    _, state, events = run(spec, 3, state, model)
    assert state.water.count == 1
    assert sum(e["merged"] for e in events) == 4
    assert state.water.mass[0] == pytest.approx(mass, rel=1e-15)
    assert np.allclose(momentum(state), before, atol=1e-20)


def test_weber_criterion_uses_the_smaller_diameter():
    # We = rho U^2 D_small / sigma (Ashgriz & Poo 1990); with D_small = 2 mm the critical
    # We = 19 is U = 0.834 m/s, whatever the larger drop.
    critical_speed = np.sqrt(19 * SIGMA / (RHO * 2e-3))
    for speed, outcome in (
        (0.95 * critical_speed, sim.PairOutcome.COALESCE),
        (1.05 * critical_speed, sim.PairOutcome.BOUNCE),
    ):
        spec = scene(collision={"criterion": "weber", "weber_critical": 19.0}, **FREE)
        model, state = sim.build(spec, rng=np.random.default_rng(0))
        state = sim.spawn_water(
            model, state, [[-0.006, 0, 0], [0.006, 0.0002, 0]], [[speed / 2, 0, 0], [-speed / 2, 0, 0]], [1e-3, 2e-3]
        )
        _, _, events = run(spec, 10, state, model)
        assert outcomes(events) == {outcome: 1}


def test_orourke_probability_uses_the_radius_weber_number():
    # E = min(1, 2.4 f(gamma) / We), f = gamma^3 - 2.4 gamma^2 + 2.7 gamma, We = rho U^2 r_small / sigma.
    air = sim.SceneSpec.from_dict({"name": "x", "duration": 1, "dt": 0.01, "max_particles": 1}).physics
    speed = np.array([0.1, 1.0, 3.0, 0.0])
    small, large = np.full(4, 1e-3), np.array([1e-3, 2e-3, 2e-3, 1e-3])
    gamma = large / small
    f = gamma**3 - 2.4 * gamma**2 + 2.7 * gamma
    with np.errstate(divide="ignore"):
        expected = np.minimum(1.0, 2.4 * f / (RHO * speed**2 * small / SIGMA))
    probability = pairs.orourke_merge_probability(speed, small, large, air)
    assert np.allclose(probability, expected)
    assert np.allclose(f, [1.3, 3.8, 3.8, 1.3])
    assert probability[0] == 1.0 and probability[3] == 1.0 and 0 < probability[2] < 1


def test_orourke_criterion_merges_the_predicted_share_of_pairs():
    # Equal 1 mm drops with E = 0.5: We = 2.4 * 1.3 / 0.5 = 6.24, U = sqrt(We sigma / (rho r)).
    # 400 independent pairs: binomial 200 +- 3 sigma (30).
    speed = np.sqrt(6.24 * SIGMA / (RHO * 1e-3))
    spec = scene(max_particles=1000, collision={"criterion": "orourke"}, **FREE)
    model, state = head_on_pairs(spec, speed, count=400, separation=0.003)
    _, _, events = run(spec, 1, state, model)
    counts = outcomes(events)
    assert sum(counts.values()) == 400
    assert counts[sim.PairOutcome.COALESCE] == pytest.approx(200, abs=30)


def test_drops_pass_through_each_other_with_collisions_off():
    spec = scene(collision={"enabled": False}, **FREE)
    model, state = head_on_pairs(spec, speed=4.0)
    _, state, events = run(spec, 5, state, model)
    assert sum(len(e.pairs) for e in events) == 0
    assert state.water.position[0, 0] > state.water.position[1, 0]  # crossed


def test_the_first_touch_is_when_and_where_the_spheres_meet():
    # Two 1 mm drops 10 mm apart along x and 1 mm apart along y close at 4 m/s over a step of
    # 10 mm of relative travel: they touch when the x gap is sqrt(2^2 - 1^2) = 1.732 mm, at
    # t = (10 - 1.732) / 40 of the step, along the unit line of centres (-1.732, -1, 0) / 2 from
    # j to i. A pair already overlapping and closing touches at the start of its path.
    origin = np.array([[0.0, 0, 0], [0.010, 0.001, 0], [1.0, 0, 0], [1.0015, 0, 0]])
    end = origin + np.array([[0.02, 0, 0], [-0.02, 0, 0], [0.001, 0, 0], [0, 0, 0]])
    begin = np.array([0.0, 0.0, 0.3, 0.0])
    touches = pairs.first_touch(np.array([[0, 1], [2, 3]]), origin, end, begin, np.full(4, 1e-3))
    gap = np.sqrt(3.0) * 1e-3
    assert touches.time == pytest.approx([(0.010 - gap) / 0.040, 0.3])
    assert np.allclose(touches.normal[0], [-gap / 2e-3, -0.5, 0])
    assert np.allclose(touches.normal[1], [-1, 0, 0])


def test_the_first_touch_matches_a_fine_sampling_of_many_random_paths(rng):
    # Each pair's gap along its two straight paths, sampled at 2001 times of the span
    # [max(begin_i, begin_j), 1] both drops move in: a pair touches if its gap comes within the
    # sum of radii R at a sample while closing (gap . relative rate < 0), first at the earliest such sample; the exact
    # time lies within one sample interval of it (<= 1/2000 of the step). Pairs whose closest
    # gap lies within 1e-6 R of R (grazing) are left out: rounding decides those.
    count = 1500
    origin = rng.normal(0.0, 0.01, (2 * count, 3))
    origin[count:] = origin[:count] + rng.normal(0.0, 0.004, (count, 3))  # each pair a few mm apart
    end = origin + rng.normal(0.0, 1.0, (2 * count, 3)) * rng.choice([1e-4, 0.01, 0.04], (2 * count, 1))
    begin = np.where(rng.uniform(size=2 * count) < 0.3, rng.uniform(0.0, 0.9, 2 * count), 0.0)
    radius = rng.uniform(5e-4, 3e-3, 2 * count)
    candidates = np.column_stack([np.arange(count), np.arange(count, 2 * count)])
    touches = pairs.first_touch(candidates, origin, end, begin, radius)
    i, j = candidates[:, 0], candidates[:, 1]
    a0 = np.maximum(begin[i], begin[j])
    t = a0[:, None] + (1.0 - a0)[:, None] * np.linspace(0.0, 1.0, 2001)  # (P, S)
    at = lambda rows: origin[rows][:, None] + t[..., None] * (end[rows] - origin[rows])[:, None]  # noqa: E731
    apart = at(i) - at(j)
    gap = np.linalg.norm(apart, axis=2)
    reach = (radius[i] + radius[j])[:, None]
    relative = (end[i] - origin[i]) - (end[j] - origin[j])
    closing = np.einsum("psk,pk->ps", apart, relative) < 0  # d|gap|^2/dt < 0
    inside = (gap <= reach) & closing
    expected = inside.any(axis=1)
    clear = np.abs(gap.min(axis=1) - reach[:, 0]) > 1e-6 * reach[:, 0]
    found = np.zeros(count, dtype=bool)
    found[touches.i] = True
    assert 100 < expected.sum() < count - 100  # both kinds, plenty of each
    assert np.array_equal(found[clear], expected[clear])
    first = t[np.arange(count), np.argmax(inside, axis=1)]
    sure = clear[touches.i]
    step = (1.0 - a0[touches.i]) / 2000
    assert np.all(np.abs(touches.time - first[touches.i])[sure] <= step[sure] * (1 + 1e-9))
    assert np.all((touches.time >= a0[touches.i]) & (touches.time <= 1.0))  # within the step
    # Two drops on paths valid from t = 0.5 that would touch only at t = 1.23 do not touch this step.
    late = pairs.first_touch(
        np.array([[0, 1]]), np.array([[0.0, 0, 0], [0.01, 0, 0]]), np.array([[0.0, 0, 0], [0.0035, 0, 0]]),
        np.array([0.5, 0.5]), np.full(2, 1e-3),
    )  # fmt: skip
    assert len(late) == 0
    # The normal is the unit line of centres from j to i at the touch.
    where = lambda rows: origin[rows] + touches.time[:, None] * (end[rows] - origin[rows])  # noqa: E731
    line = where(touches.i) - where(touches.j)
    assert np.allclose(touches.normal, line / np.linalg.norm(line, axis=1)[:, None], rtol=0, atol=1e-9)


def test_localisation_catches_drops_that_cross_within_one_step():
    # Closing at 20 m/s with dt = 4 ms: 8 cm per step against a 1 cm gap. A search bounded
    # only by the start positions would miss this contact.
    spec = scene(collision={"bounce_speed": 1.0}, **FREE)
    model, state = head_on_pairs(spec, speed=20.0)
    _, _, events = run(spec, 1, state, model)
    assert len(events[0].pairs) == 1


@pytest.mark.parametrize(("speed", "above"), [(4.0, 0.010), (30.0, 0.2)])
def test_a_drop_reflected_by_a_solid_meets_a_drop_in_the_same_step(speed, above):
    # A 1 mm drop 2 mm above a plate falls at ``speed`` and rebounds (e = 1) into a drop
    # resting ``above`` its start: at dt = 10 ms it strikes the plate at t = 2 mm / speed and
    # meets the resting drop at t = (2 mm + above) / speed, both in the first step (at 30 m/s
    # the two were far apart in the search on the paths before the rebound).
    spec = quiet(
        dt=0.01,
        collision={"bounce_speed": 1.0},
        physics={"drag": False, "gravity": [0, 0, 0]},
        materials={"steel": {"restitution": "constant", "restitution_value": 1.0, "roughness": 0.0, "friction": 0.0}},
        solids=[{"kind": "plane", "material": "steel"}],
    )
    model, state = spawn(spec, [[0, 0, 3e-3], [0, 0, 3e-3 + above]], [[0, 0, -speed], [0, 0, 0]], 1e-3)
    _, _, events = run(spec, 1, state, model)
    first = events[0]
    assert len(first.impacts) == 1 and len(first.pairs) == 1
    assert first.impacts.time[0] == pytest.approx(2e-3 / speed, abs=1e-6)
    assert first.pairs.time[0] == pytest.approx((2e-3 + above) / speed, abs=1e-6)


def test_a_drop_can_bounce_several_times_in_one_step():
    # A fast drop runs into two drops at rest, one after the other (Newton's cradle, e = 1):
    # both contacts happen in one step, in time order, and momentum passes down the row.
    spec = scene(dt=0.01, collision={"bounce_speed": 1.0, "restitution": 1.0}, **FREE)
    position = [[0, 0, 0], [0.005, 0, 0], [0.0075, 0, 0]]
    model, state = spawn(spec, position, [[2.0, 0, 0], [0, 0, 0], [0, 0, 0]], 1e-3)
    _, state, events = run(spec, 1, state, model)
    assert len(events[0].pairs) == 2
    assert np.all(np.diff(events[0].pairs.time) > 0)
    assert np.allclose(state.water.live("velocity")[:, 0], [0.0, 0.0, 2.0], atol=1e-12)


def test_a_drop_pressed_against_a_solid_merges_with_the_drop_that_hits_it():
    # A fast pair bounces in free air but merges when one drop lies on a surface: it has
    # nowhere to bounce (else a drop caught between a rock and a heavier drop bounces between
    # them again and again, gaining speed).
    spec = quiet(
        collision={"bounce_speed": 1.0}, physics={"drag": False, "gravity": [0, 0, 0]}, solids=[{"kind": "plane"}]
    )
    resting = [0, 0, 1e-3 + 1e-6]
    for height, outcome in ((0.0, sim.PairOutcome.COALESCE), (0.5, sim.PairOutcome.BOUNCE)):
        position = np.array([resting, [0, 0.0002, 0.004]]) + np.array([0, 0, height])
        model, state = spawn(spec, position, [[0, 0, 0], [0, 0, -3.0]], 1e-3)
        _, _, events = run(spec, 1, state, model)
        assert outcomes(events[:1]) == {outcome: 1}


def test_mist_does_not_collide_with_mist():
    # Two puffs on a head-on course pass through each other: mist is never in the pair search.
    spec = scene(**{**FREE, "mist": {"turbulence": 0.0, "entrainment": 0.0, "buoyancy": 0.0}})
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    puffs = state.mist
    puffs.position[:2] = [[-1e-4, 0, 0], [1e-4, 0, 0]]
    puffs.velocity[:2] = [[0.5, 0, 0], [-0.5, 0, 0]]
    puffs.radius[:2] = puffs.mass[:2] = 0.0
    puffs.radius[:2] = 1e-5
    puffs.mass[:2] = model.mist_mass
    puffs.lifetime[:2] = 10.0
    puffs.count = 2
    _, state, events = run(spec, 1, state, model)
    assert all(len(e.pairs) == 0 for e in events)
    assert state.mist.position[0, 0] > 0 > state.mist.position[1, 0]  # they passed each other


def splash_bounce_rate(dt: float, seeds=(1, 2, 3)) -> float:
    """Bounces per second of a jet splashing on a rock, over seeds."""
    rates = []
    for seed in seeds:
        spec = scene(
            dt=dt,
            duration=0.6,
            max_particles=6000,
            seed=seed,
            collision={"bounce_speed": 1.0, "restitution": 0.5},
            mist={"enabled": False},
            materials={"rock": {"restitution": "bai-gosman", "roughness": 0.25, "friction": 0.1, "split_speed": 4.5}},
            solids=[{"kind": "sphere", "center": [0.0, 0.0, 0.0], "radius": 0.15, "material": "rock"}],
            emitters=[{"kind": "nozzle", "position": [0.02, 0, 0.6], "direction": [0, 0, -1], "speed": 3.0,
                       "spread_deg": 2.0, "nozzle_radius": 0.02, "rate": 3000, "drops": {"radius": 2e-3}}],
            bounds={"min": [-1, -1, -0.3], "max": [1, 1, 1]},
        )  # fmt: skip
        _, _, events = run(spec, spec.step_count, seed=seed)
        rates.append(outcomes(events).get(sim.PairOutcome.BOUNCE, 0) / spec.duration)
    return float(np.mean(rates))


@pytest.mark.slow
def test_bounce_rates_converge_as_the_step_shrinks():
    # Drops rebounding from a rock into the oncoming jet: resolving each contact at its moment
    # (several per drop per step, solids and pairs interleaved) makes the rate independent of
    # dt; taking one contact per drop per step, pairs before solids, gave +19 % at dt / 2.
    # Measured over 8 seeds: 1485 +- 52 bounces/s at dt 4 ms, 1608 +- 73 at 2 ms (+8 %, about
    # 1.4 standard errors of the difference); single seeds range from 780 to 1860. Five seeds
    # keep the test's error near 5 %, so the tolerance sits between that +8 % and the +19 %.
    seeds = (1, 2, 3, 4, 5)
    coarse, fine = splash_bounce_rate(0.004, seeds), splash_bounce_rate(0.002, seeds)
    assert coarse > 200
    assert fine == pytest.approx(coarse, rel=0.15)
