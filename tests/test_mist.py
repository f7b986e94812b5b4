"""Mist (sim.shedding, sim.mist): the four causes by rate, and the motion, life and swelling of
the puffs."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import run, scene, spawn

import sim
from sim import drag, shedding

G = 9.81
STILL = {
    "entrainment": 0.0,
    "buoyancy": 0.0,
    "turbulence": 0.0,
    "ejection_speed": 0.0,
    "impact_speed": 1e9,
    "swell": 0.0,
}


def puffs_at(spec, count, position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), turbulence=0.0, seed=1):
    """The model of ``spec`` and a state holding ``count`` fresh puffs."""
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    mist = state.mist
    mist.position[:count] = position
    mist.velocity[:count] = velocity
    mist.mass[:count] = model.mist_mass
    mist.radius[:count] = spec.mist.radius
    mist.age[:count] = 0.0
    mist.lifetime[:count] = 100.0
    mist.turbulence[:count] = turbulence * np.random.default_rng(seed).standard_normal((count, 3))
    mist.id[:count] = state.take_ids(count)  # every puff its own: its random kicks are its own
    mist.count = count
    return model, state


def causes(events, cause):
    return sum(int(np.count_nonzero(e.mist.cause == cause)) for e in events)


# --- shedding by rate -------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [0.004, 0.001])
def test_fast_water_sheds_at_its_rate_whatever_the_step(dt):
    # 400 drops faster than speed_threshold for 0.2 s at speed_rate 50 /s: a Poisson count of
    # mean 400 * 50 * 0.2 = 4000 (+- 3 sqrt = 190), the same at any dt, although 50 /s is
    # 0.2 puffs per drop per 4 ms step (and several per step at higher rates).
    spec = scene(
        dt=dt,
        max_particles=500,
        physics={"drag": False, "gravity": [0, 0, 0]},
        collision={"enabled": False},
        mist={**STILL, "speed_threshold": 5.0, "speed_rate": 50.0, "max_particles": 20000},
    )
    position = np.column_stack([np.zeros(400), np.arange(400) * 0.05, np.zeros(400)])
    model, state = spawn(spec, position, np.tile([10.0, 0, 0], (400, 1)), 1e-3)
    _, _, events = run(spec, round(0.2 / dt), state, model)
    assert causes(events, sim.MistCause.SPEED) == pytest.approx(4000, abs=190)


def test_a_fast_drop_can_shed_several_puffs_in_one_step():
    # 1000 puffs/s at dt = 10 ms: Poisson mean 10 per drop per step.
    spec = scene(dt=0.01, physics={"drag": False, "gravity": [0, 0, 0]}, mist={**STILL, "speed_rate": 1000.0})
    model, state = spawn(spec, [0, 0, 0], [10.0, 0, 0], 1e-3)
    _, _, events = run(spec, 1, state, model)
    assert causes(events, sim.MistCause.SPEED) > 1


def drag_braking(dt: float, count: int = 200) -> tuple[int, float]:
    """Puffs shed by drops of 0.3 mm launched at 20 m/s into still air, gravity off, and the
    expected count: deceleration_per_speed x the speed lost while braking harder than
    deceleration_threshold (d|v|/dt = lambda(v) v > 60 m/s^2, from 20 m/s down to v*)."""
    spec = scene(
        dt=dt,
        duration=1.0,
        max_particles=count,
        physics={"gravity": [0, 0, 0]},
        collision={"enabled": False},
        mist={**STILL, "speed_rate": 0.0, "deceleration_per_speed": 2.0, "max_particles": 20000},
    )
    position = np.column_stack([np.zeros(count), np.arange(count) * 0.05, np.zeros(count)])
    model, state = spawn(spec, position, np.tile([20.0, 0, 0], (count, 1)), 0.3e-3)
    _, _, events = run(spec, round(0.3 / dt), state, model)
    radius, mass = np.array([0.3e-3]), model.water_mass(np.array([0.3e-3]))
    speeds = np.linspace(20.0, 0.01, 200001)
    braking = np.array(
        [drag.drag_rate(radius, mass, np.array([[v, 0, 0]]), spec.physics)[0] * v for v in speeds[::100]]
    )
    slowest = speeds[::100][np.argmax(braking < 60.0)]  # where braking falls below the threshold
    return causes(events, sim.MistCause.DECELERATION), 2.0 * count * (20.0 - slowest)


def test_braking_mist_is_a_rate_per_speed_lost_and_converges_with_the_step():
    # Poisson: expected +- 3 sqrt(expected); the step in which braking crosses the threshold
    # counts all or nothing of its speed loss: an O(dt) share, a few per cent at 4 ms.
    counts = {}
    for dt in (0.004, 0.002, 0.001):
        counts[dt], expected = drag_braking(dt)
        assert counts[dt] == pytest.approx(expected, rel=0.05, abs=3 * np.sqrt(expected))
    assert counts[0.001] == pytest.approx(counts[0.004], rel=0.08)


def test_drops_braked_by_a_bounce_shed_for_the_speed_they_lose():
    # 200 equal pairs head-on at 4 m/s with e = 0.5: each drop goes from 2 to 1 m/s, losing
    # 1 m/s: 400 m/s lost, 1 puff per m/s: Poisson 400 +- 60.
    spec = scene(
        max_particles=500,
        physics={"drag": False, "gravity": [0, 0, 0]},
        collision={"bounce_speed": 1.0, "restitution": 0.5},
        mist={**STILL, "speed_rate": 0.0, "deceleration_per_speed": 1.0},
    )
    centres = np.column_stack([np.arange(200) * 1.0, np.zeros(200), np.zeros(200)])
    gap = np.array([0.004, 0, 0])
    position = np.vstack([centres - gap, centres + gap])
    velocity = np.vstack([np.tile([2.0, 0, 0], (200, 1)), np.tile([-2.0, 0, 0], (200, 1))])
    model, state = spawn(spec, position, velocity, 1e-3)
    _, _, events = run(spec, 1, state, model)
    assert sum(len(e.pairs) for e in events) == 200
    assert causes(events, sim.MistCause.DECELERATION) == pytest.approx(400, abs=60)


def test_impacts_and_splits_shed_their_counts():
    # A drop striking a plate at 8 m/s (above impact_speed 2, split_speed 4) sheds impact_count
    # 3 puffs for the impact and split_count 5 for its split; one below impact_speed sheds none.
    spec = scene(
        physics={"drag": False, "gravity": [0, 0, 0]},
        collision={"enabled": False},
        materials={"rock": {"split_speed": 4.0}},
        solids=[{"kind": "plane", "material": "rock"}],
        mist={**STILL, "impact_speed": 2.0, "impact_count": 3, "split_count": 5, "speed_rate": 0.0},
    )
    model, state = spawn(spec, [[0, 0, 0.003], [1, 0, 0.0015]], [[0, 0, -8.0], [0, 0, -1.0]], 1e-3)
    fast, slow = state.water.live("id").tolist()
    _, _, events = run(spec, 1, state, model)
    impacts, splits, mist = events[0].impacts, events[0].splits, events[0].mist
    assert sorted(impacts.particle_id.tolist()) == sorted([fast, slow]) and splits.parent_id.tolist() == [fast]
    assert causes(events, sim.MistCause.IMPACT) == 3
    assert causes(events, sim.MistCause.SPLIT) == 5
    # Per parent: every puff is the fast drop's (shed by it or by its split halves, which carry
    # their own ids), none the slow drop's; totals alone would not see the two swap their puffs.
    drop_of = {fast: fast, slow: slow, **{int(child): fast for child in splits.child_id[0]}}
    shed = {}
    for parent, cause in zip(mist.parent_id.tolist(), mist.cause.tolist(), strict=True):
        shed.setdefault(drop_of[parent], []).append(sim.MistCause(cause).name)
    assert {drop: sorted(names) for drop, names in shed.items()} == {fast: ["IMPACT"] * 3 + ["SPLIT"] * 5}


def test_a_parent_gives_at_most_its_share_of_mass_per_step():
    # Drops of 10 and 20 puff masses with max_parent_fraction 0.2 shed at most 2 and 4 puffs
    # per step (each drop's own share, whatever the others ask).
    spec = scene(dt=0.01, physics={"drag": False, "gravity": [0, 0, 0]}, mist={**STILL, "speed_rate": 1e5})
    radius = spec.mist.radius * np.cbrt([10.0, 20.0])
    model, state = spawn(spec, [[0, 0, 0], [1, 0, 0]], [[10.0, 0, 0], [10.0, 0, 0]], radius)
    _, state, events = run(spec, 1, state, model)
    assert causes(events, sim.MistCause.SPEED) == 6
    assert np.allclose(state.water.live("mass"), np.array([8, 16]) * model.mist_mass, rtol=1e-12)


@pytest.mark.parametrize("ulps", [-4, -1, 0, 1, 4])
def test_a_share_of_whole_puffs_counts_whole_at_the_last_bits(ulps):
    """A share of 2 puff masses counts 2 puffs whatever its last bits (CPUs differ there:
    numpy's cbrt of 10 is 0x1.13c484138704fp+1 with AVX-512 and ...04ep+1 without, and the
    share of a drop of 10 puff masses came out 1.9999999999999996 or 2.0000000000000004).
    Within a relative 1e-9 below a whole number it is that number; further below, one less."""
    puff = 4.18e-12  # kg, a 10 um droplet
    share = 2 * puff
    for _ in range(abs(ulps)):
        share = np.nextafter(share, np.inf if ulps > 0 else 0.0)
    assert shedding.whole_puffs(np.array([share]), puff)[0] == 2
    assert shedding.whole_puffs(np.array([2 * puff * (1 - 1e-7)]), puff)[0] == 1
    assert shedding.whole_puffs(np.array([0.0, 0.999 * puff, 3.5 * puff]), puff).tolist() == [0, 0, 3]


def test_a_puff_inherits_its_share_of_the_parent_velocity():
    # v = inherit * v_parent + ejection_speed * (random unit direction): the mean over many
    # puffs is inherit * v_parent (the direction averages out: 3 / sqrt(3 N) of ejection_speed).
    spec = scene(
        physics={"drag": False, "gravity": [0, 0, 0]},
        mist={**STILL, "speed_rate": 1e6, "inherit": 0.3, "ejection_speed": 0.5, "max_particles": 50000},
    )
    model, state = spawn(spec, [0, 0, 0], [10.0, 0, 0], 4e-3)
    _, state, _ = run(spec, 1, state, model)
    velocity = state.mist.live("velocity")
    assert len(velocity) > 3000
    assert np.allclose(velocity.mean(axis=0), [3.0, 0, 0], atol=3 * 0.5 / np.sqrt(3 * len(velocity)))
    assert np.allclose(np.linalg.norm(velocity - [3.0, 0, 0], axis=1), 0.5)


# --- life and swelling -------------------------------------------------------------------------


def test_puffs_are_born_young_and_live_their_lifetime_plus_minus_the_jitter():
    # lifetime L (1 +- j), uniform: mean L, standard deviation L j / sqrt(3); born at age 0.
    lifetime, jitter = 1.5, 0.3
    spec = scene(
        physics={"drag": False, "gravity": [0, 0, 0]},
        mist={**STILL, "speed_rate": 1e6, "lifetime": lifetime, "lifetime_jitter": jitter, "max_particles": 50000},
    )
    model, state = spawn(spec, [0, 0, 0], [10.0, 0, 0], 4e-3)
    _, state, _ = run(spec, 1, state, model)
    lives = state.mist.live("lifetime")
    assert np.all(state.mist.live("age") == 0.0)
    assert lives.min() >= lifetime * (1 - jitter) and lives.max() <= lifetime * (1 + jitter)
    assert lives.mean() == pytest.approx(lifetime, abs=3 * lifetime * jitter / np.sqrt(3 * len(lives)))
    assert lives.std() == pytest.approx(lifetime * jitter / np.sqrt(3), rel=0.05)


def test_mist_swells_then_contracts_and_expires_at_its_own_lifetime():
    # r = r0 (1 + swell sin(pi age / lifetime)); a puff is removed once its age reaches its lifetime.
    spec = scene(dt=0.01, physics={"drag": False, "gravity": [0, 0, 0]}, mist={**STILL, "swell": 2.0})
    model, state = puffs_at(spec, 100)
    state.mist.lifetime[:100] = np.linspace(0.5, 1.5, 100)
    _, state, events = run(spec, 60, state, model)
    mist = state.mist
    expected = model.water_radius(mist.live("mass")) * (
        1 + 2.0 * np.sin(np.pi * mist.live("age") / mist.live("lifetime"))
    )
    assert np.allclose(mist.live("radius"), expected)
    assert mist.count == np.count_nonzero(np.linspace(0.5, 1.5, 100) > 0.6 + 1e-9)
    assert sum(e["removed_expired"] for e in events) == 100 - mist.count


# --- motion ------------------------------------------------------------------------------------


@pytest.mark.parametrize(("buoyancy", "direction"), [(0.0, -1.0), (2 * G, 1.0)])
def test_buoyancy_lifts_mist_against_its_settling(buoyancy, direction):
    # Stokes drag: a puff drifts at v = rho_w (buoyancy - g) d^2 / (18 mu), 1.2 cm/s for 20 um;
    # down without buoyancy, up at the same speed with buoyancy 2 g.
    spec = scene(dt=0.01, mist={**STILL, "buoyancy": buoyancy})
    model, state = puffs_at(spec, 10)
    _, state, _ = run(spec, 50, state, model)
    stokes = 998 * G * (20e-6) ** 2 / (18 * 1.81e-5)
    assert np.allclose(state.mist.live("velocity")[:, 2], direction * stokes, rtol=0.02)


def test_mist_is_carried_by_the_fast_water_around_it():
    # Entrainment: the air a puff feels includes entrainment x the mean water velocity in its
    # cell; a puff relaxes to it in ~1 ms: v = 0.5 * 6 m/s = 3 m/s.
    spec = scene(
        dt=0.004,
        max_particles=2000,
        physics={"drag": False, "gravity": [0, 0, 0]},
        collision={"enabled": False},
        mist={**STILL, "speed_rate": 0.0, "entrainment": 0.5, "entrainment_radius": 0.2},
    )
    grid = np.stack(np.meshgrid(np.linspace(-2, 2, 40), np.linspace(-0.05, 0.05, 5), [0.0]), -1).reshape(-1, 3)
    model, state = spawn(spec, grid, np.tile([6.0, 0, 0], (len(grid), 1)), 1e-3)
    model, state = model, state
    puffs = state.mist
    puffs.position[:5] = [[0, 0.01 * k, 0.01] for k in range(5)]
    puffs.velocity[:5] = 0.0
    puffs.mass[:5], puffs.radius[:5], puffs.lifetime[:5] = model.mist_mass, 1e-5, 100.0
    puffs.turbulence[:5] = 0.0
    puffs.count = 5
    _, state, _ = run(spec, 10, state, model)
    assert np.allclose(state.mist.live("velocity")[:, 0], 3.0, rtol=1e-3)


@pytest.mark.parametrize("dt", [0.004, 0.001])
def test_turbulence_spreads_velocities_and_positions_as_specified_at_any_step(dt):
    # Ornstein-Uhlenbeck air of correlation time T and spread sigma = K / sqrt(2 T): a puff's
    # velocity spread is sigma whatever dt, and its position spread after t is
    # sqrt(2 sigma^2 T (t - T (1 - e^(-t/T)))) -> K sqrt(t). 5000 puffs: 1 % statistical
    # error on a spread; frozen air over a step adds O(dt / T) = 4 % at most: 6 % allowed.
    turbulence, correlation = 0.1, 0.1
    sigma = turbulence / np.sqrt(2 * correlation)
    spec = scene(
        dt=dt,
        physics={"gravity": [0, 0, 0]},
        mist={**STILL, "turbulence": turbulence, "turbulence_time": correlation, "max_particles": 5000},
    )
    model, state = puffs_at(spec, 5000, turbulence=sigma)
    t = 2.0
    _, state, _ = run(spec, round(t / dt), state, model)
    walk = np.sqrt(2 * sigma**2 * correlation * (t - correlation * (1 - np.exp(-t / correlation))))
    assert np.allclose(state.mist.live("position").std(axis=0), walk, rtol=0.06)
    assert np.allclose(state.mist.live("velocity").std(axis=0), sigma, rtol=0.06)


def test_mist_settles_on_solids_instead_of_passing_through():
    # A puff driven into a plane stops at its surface and keeps only its velocity along it.
    spec = scene(physics={"gravity": [0, 0, 0]}, mist=STILL, solids=[{"kind": "plane"}])
    model, state = puffs_at(spec, 1, position=(0, 0, 0.001), velocity=(1.0, 0, -2.0))
    _, state, _ = run(spec, 1, state, model)
    assert state.mist.position[0, 2] == pytest.approx(1e-5, abs=2e-6)  # its radius above the plane
    assert state.mist.velocity[0, 2] >= 0 and state.mist.velocity[0, 0] > 0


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
    assert causes(events, sim.MistCause.SPEED) > 100
    mist = state.mist
    assert mist.count > 100
    assert np.mean(mist.live("velocity")[:, 2]) > 2.0
    old = mist.live("age") > 0.5
    assert np.mean(mist.live("position")[old, 2]) > 1.5  # born near z = 1, carried up
