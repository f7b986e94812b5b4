"""Motion under gravity and air drag (sim.motion, sim.drag) against analytic results and
published measurements."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import quiet, run, spawn

import sim
from sim import drag, motion

G = 9.81
AIR = sim.SceneSpec.from_dict({"name": "x", "duration": 1, "dt": 0.01, "max_particles": 1}).physics


@pytest.mark.parametrize("dt", [0.01, 0.002])
def test_free_fall_without_drag_follows_the_parabola(dt):
    # x(t) = x0 + v0 t + g t^2 / 2. The integrator is exact for constant acceleration, so the
    # error is rounding only.
    spec = quiet(dt=dt, physics={"drag": False})
    x0, v0 = np.array([0.0, 0.0, 10.0]), np.array([3.0, -1.0, 4.0])
    model, state = spawn(spec, x0, v0, 1e-3)
    steps = round(1.0 / dt)
    _, state, _ = run(spec, steps, state, model)
    t = steps * dt
    assert np.allclose(state.water.position[0], x0 + v0 * t + 0.5 * np.array([0, 0, -G]) * t**2, atol=1e-9)
    assert np.allclose(state.water.velocity[0], v0 + np.array([0, 0, -G]) * t, atol=1e-9)


# Gunn & Kinzer (1949), terminal speeds of water drops in still air at 1013 hPa and 20 C:
# equivalent diameter (mm) -> speed (m/s).
GUNN_KINZER = {
    0.1: 0.27, 0.2: 0.72, 0.3: 1.17, 0.4: 1.62, 0.5: 2.06, 0.6: 2.47, 0.7: 2.87, 0.8: 3.27, 0.9: 3.67,
    1.0: 4.03, 1.2: 4.64, 1.4: 5.17, 1.6: 5.65, 1.8: 6.09, 2.0: 6.49, 2.2: 6.90, 2.4: 7.27, 2.6: 7.57,
    2.8: 7.82, 3.0: 8.06, 3.2: 8.26, 3.4: 8.44, 3.6: 8.60, 3.8: 8.72, 4.0: 8.83, 4.2: 8.92, 4.4: 8.98,
    4.6: 9.03, 4.8: 9.07, 5.0: 9.09, 5.2: 9.12, 5.4: 9.14, 5.6: 9.16, 5.8: 9.17,
}  # fmt: skip


def fall_from_rest(diameters_mm, seconds: float = 6.0, dt: float = 0.005) -> np.ndarray:
    """Speeds (m/s) of drops of ``diameters_mm`` after falling from rest for ``seconds``."""
    spec = quiet(dt=dt, duration=seconds, max_particles=64, bounds={"min": [-50, -1, -500], "max": [50, 1, 10]})
    count = len(diameters_mm)
    position = np.column_stack([np.arange(count) - count / 2, np.zeros(count), np.zeros(count)])
    model, state = spawn(spec, position, np.zeros((count, 3)), np.asarray(diameters_mm) / 2000)
    _, state, _ = run(spec, round(seconds / dt), state, model)
    order = np.argsort(state.water.live("id"))
    return -state.water.live("velocity")[order, 2]


@pytest.fixture(scope="module")
def terminal():
    """Simulated terminal speeds of the drops of Gunn & Kinzer's table. After 6 s every size
    is within 1e-4 of its terminal speed (the slowest to settle, 5.8 mm, has a time constant
    of v_t / g ~ 0.9 s)."""
    return dict(zip(GUNN_KINZER, fall_from_rest(list(GUNN_KINZER))))


@pytest.mark.parametrize("diameter_mm", sorted(GUNN_KINZER))
def test_terminal_speed_matches_gunn_kinzer(terminal, diameter_mm):
    # The deformed-drop drag law (sim.drag) against the measured table: within 5 % for every
    # size from 0.2 to 5.8 mm (a rigid sphere falls 12 % too fast at 4 mm and 30 % at 5.8).
    # At 0.1 mm (Re = 1.7) every sphere drag law, Beard's (1976) fit among them, gives 0.25 m/s,
    # 7.5 % below the tabulated 0.27 (see the Beard test below): we allow 10 % there.
    tolerance = 0.10 if diameter_mm < 0.15 else 0.05
    assert terminal[diameter_mm] == pytest.approx(GUNN_KINZER[diameter_mm], rel=tolerance)


def beard_regime_2(diameter: float) -> float:
    """Terminal speed (m/s) of a water drop of ``diameter`` m from Beard (1976), regime 2
    (19 um to 1.07 mm): Y = sum b_n X^n, X = ln(C_D Re^2), Re = C_sc exp(Y)."""
    rho_a, mu, rho_w = AIR.air_density, AIR.air_viscosity, AIR.water_density
    davies = 4.0 * rho_a * (rho_w - rho_a) * G * diameter**3 / (3.0 * mu**2)
    b = [-0.318657e1, 0.992696, -0.153193e-2, -0.987059e-3, -0.578878e-3, 0.855176e-4, -0.327815e-5]
    x = np.log(davies)
    slip = 1.0 + 2.51 * 6.62e-8 / diameter
    reynolds = slip * np.exp(sum(c * x**n for n, c in enumerate(b)))
    return mu * reynolds / (rho_a * diameter)


def test_small_drops_fall_at_beards_speeds():
    # Beard's semi-empirical regime-2 formula, an independent reference for small drops, from
    # drizzle to 1 mm: within 4 % (measured: -3.2 % at 1 mm, within 3 % elsewhere).
    diameters = [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0]
    speeds = fall_from_rest(diameters, seconds=2.0, dt=0.002)
    for d, v in zip(diameters, speeds):
        assert v == pytest.approx(beard_regime_2(d / 1000), rel=0.04), d


def test_deformation_raises_drag_only_for_large_fast_drops():
    # shape(We) = min(1 + 0.027 We^1.65, 3.632): 1 for a sphere at rest, within 3 % below We 0.5,
    # and at most the drag of a disc (Liu & Reitz 1993).
    weber = np.array([0.0, 0.1, 0.5, 5.16, 1e4])
    factor = drag.shape_factor(weber)
    assert factor[0] == 1.0 and factor[2] < 1.03
    assert factor[3] == pytest.approx(1 + 0.027 * 5.16**1.65)
    assert factor[4] == drag.DISC_FACTOR


def test_mist_settles_at_the_stokes_velocity():
    # v = rho_w g d^2 / (18 mu) = 1.20 cm/s for d = 20 um; Re ~ 0.013, so drag corrections
    # are < 1 %: tolerance 2 %.
    radius, mass = np.array([10e-6]), np.array([998 * 4 / 3 * np.pi * 1e-15])
    velocity, air, position = np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3))
    for _ in range(200):
        rate = drag.drag_rate(radius, mass, velocity - air, AIR)
        position, velocity = motion.integrate(position, velocity, air, rate, np.array([0, 0, -G]), 0.01)
    stokes = 998 * G * (20e-6) ** 2 / (18 * 1.81e-5)
    assert -velocity[0, 2] == pytest.approx(stokes, rel=0.02)


def test_drag_integrator_is_exact_and_stable_for_very_stiff_drag():
    # dv/dt = -lambda v: v(dt) = v0 e^(-lambda dt), x(dt) = v0 (1 - e^(-lambda dt)) / lambda;
    # a mist droplet relaxes in ~1 ms, so a 10 ms step must not blow up or overshoot.
    position, velocity = np.zeros((1, 3)), np.array([[50.0, 0, 0]])
    new_position, new_velocity = motion.integrate(
        position, velocity, np.zeros((1, 3)), np.array([1e4]), np.zeros(3), 0.01
    )
    assert 0.0 <= new_velocity[0, 0] < 1e-12  # 50 e^-100 = 2e-42
    assert new_position[0, 0] == pytest.approx(50.0 / 1e4 * -np.expm1(-100.0), rel=1e-12)


def test_the_integrator_follows_the_closed_form_on_both_sides_of_its_series(rng):
    # v' = v e^-z + (a + lambda u) (1 - e^-z) / lambda and x' = x + v (1 - e^-z) / lambda +
    # (a + lambda u) (z - 1 + e^-z) / lambda^2, z = lambda dt, here in extended precision; the
    # integrator switches to the series below z = 1e-3, whose truncation is z^3 / 24 of phi2
    # there (4e-11): relative tolerance 1e-10. Each row has its own dt (a drop launched
    # within the step flies only part of it); rows and layouts give the same numbers.
    count = 6000
    dt = rng.uniform(0.0005, 0.004, count)
    z = np.exp(rng.uniform(np.log(1e-5), np.log(30.0), count))
    z[:200] = 1e-3 * (1.0 + rng.uniform(-1e-3, 1e-3, 200))  # either side of the switch
    rate = z / dt
    position, velocity, air = (rng.normal(0.0, 3.0, (count, 3)) for _ in range(3))
    acceleration = np.array([0.5, -0.2, -G])
    new_position, new_velocity = motion.integrate(position, velocity, air, rate, acceleration, dt)
    L = np.longdouble
    zl, rl, dl = z.astype(L), rate.astype(L), dt.astype(L)
    zl = rl * dl
    decay = np.exp(-zl)
    forcing = air.astype(L) * rl[:, None] + acceleration.astype(L)
    phi1 = (-np.expm1(-zl) / rl)[:, None]
    phi2 = ((zl + np.expm1(-zl)) / (rl * rl))[:, None]
    expected_velocity = velocity.astype(L) * decay[:, None] + forcing * phi1
    expected_position = position.astype(L) + velocity.astype(L) * phi1 + forcing * phi2
    scale = 1.0 + np.abs(velocity).max(axis=1, keepdims=True) + np.abs(forcing).max(axis=1, keepdims=True).astype(float)
    assert np.all(np.abs(new_velocity - expected_velocity.astype(float)) <= 1e-10 * scale)
    assert np.all(np.abs(new_position - expected_position.astype(float)) <= 1e-10 * scale * dt[:, None])
    flipped = motion.integrate(np.asfortranarray(position), np.asfortranarray(velocity), air, rate, acceleration, dt)
    assert np.array_equal(flipped[0], new_position) and np.array_equal(flipped[1], new_velocity)
    order = rng.permutation(count)
    shuffled = motion.integrate(position[order], velocity[order], air[order], rate[order], acceleration, dt[order])
    assert np.array_equal(shuffled[0], new_position[order]) and np.array_equal(shuffled[1], new_velocity[order])


def test_drag_moves_a_drop_towards_the_air_velocity():
    # With air at u and no gravity, v -> u exponentially: v(t) - u = (v0 - u) e^(-lambda t) for
    # frozen lambda; the drop never overshoots the air speed, whatever the step.
    for dt in (0.004, 0.05):
        spec = quiet(dt=dt, physics={"gravity": [0, 0, 0]}, winds=[{"speed": 6.0, "shield_law": "none"}])
        model, state = spawn(spec, [0, 0, 0], [0, 0, 0], 0.2e-3)
        later = [run(spec, round(t / dt), state, model)[1] for t in (0.1, 0.3, 5.0)]
        speeds = [s.water.velocity[0, 0] for s in later]
        assert 0 < speeds[0] < speeds[1] < speeds[2] <= 6.0 + 1e-12
        assert speeds[2] == pytest.approx(6.0, rel=1e-4)  # e^(-5 s / 0.49 s) = 4e-5 left


def sphere_terminal(diameter, air_density, air_viscosity, water_density, g=G):
    """Terminal speed (m/s) of a rigid sphere with Brown & Lawler's (2003) drag, by bisection:
    0.5 rho_a Cd(Re) (pi D^2 / 4) v^2 = rho_w (pi D^3 / 6) g."""
    low, high = 1e-6, 100.0
    for _ in range(200):
        v = 0.5 * (low + high)
        re = air_density * v * diameter / air_viscosity
        cd = 24 / re * (1 + 0.15 * re**0.681) + 0.407 / (1 + 8710 / re)
        drag_force = 0.5 * air_density * cd * np.pi * diameter**2 / 4 * v * v
        low, high = (v, high) if drag_force < water_density * np.pi * diameter**3 / 6 * g else (low, v)
    return v


@pytest.mark.parametrize(
    "physics",
    [
        {},
        {"air_density": 2.4},
        {"air_viscosity": 3.6e-5},
        {"water_density": 500.0},
        {"gravity": [0, 0, -20.0]},
    ],
    ids=lambda p: ",".join(p) or "defaults",
)
def test_terminal_speed_follows_the_physical_constants(physics):
    # With a surface tension so high that nothing deforms, a 2 mm drop falls at the terminal
    # speed of a rigid sphere in that air, of that water, under that gravity (bisection: exact
    # to 1e-12; the simulation settles to 1e-6 in 6 s).
    constants = {"air_density": 1.204, "air_viscosity": 1.81e-5, "water_density": 998.0, "surface_tension": 1e3}
    constants.update({k: v for k, v in physics.items() if k != "gravity"})
    g = -physics.get("gravity", [0, 0, -G])[2]
    spec = quiet(
        dt=0.005, physics={**constants, **physics}, max_particles=4, bounds={"min": [-1, -1, -900], "max": [1, 1, 1]}
    )
    model, state = spawn(spec, [0, 0, 0], [0, 0, 0], 1e-3)
    _, state, _ = run(spec, 1200, state, model)
    expected = sphere_terminal(
        2e-3, constants["air_density"], constants["air_viscosity"], constants["water_density"], g
    )
    assert -state.water.velocity[0, 2] == pytest.approx(expected, rel=1e-4)


def test_surface_tension_holds_a_large_drop_round():
    # The deformation factor depends on We = rho_a U^2 D / sigma: water's surface tension lets
    # a 4 mm drop flatten (8.8 m/s, Gunn & Kinzer), a stiffer surface keeps it a sphere (9.9).
    speeds = {}
    for sigma in (0.0728, 1e3):
        spec = quiet(dt=0.005, physics={"surface_tension": sigma}, bounds={"min": [-1, -1, -900], "max": [1, 1, 1]})
        model, state = spawn(spec, [0, 0, 0], [0, 0, 0], 2e-3)
        speeds[sigma] = -run(spec, 1200, state, model)[1].water.velocity[0, 2]
    assert speeds[0.0728] == pytest.approx(8.83, rel=0.02)
    assert speeds[1e3] == pytest.approx(sphere_terminal(4e-3, 1.204, 1.81e-5, 998.0), rel=1e-4)
