"""Motion under gravity, air drag and the winds: the exact integrator for frozen drag.

Each step integrates dv/dt = g - lambda (v - u) with the drag rate lambda and the air velocity
u frozen over the step, exactly: stable for any lambda (mist relaxes to the air in ~1 ms) and,
without drag, exactly the parabola.
"""

from __future__ import annotations

import numpy as np

from sim import drag, vec, wind
from sim.jit import F1, F2, kernel, void
from sim.model import Model
from sim.paths import Paths
from sim.state import Particles


def integrate(
    position: np.ndarray,
    velocity: np.ndarray,
    air: np.ndarray,
    rate: np.ndarray,
    acceleration: np.ndarray,
    dt: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact step of dv/dt = acceleration - rate (v - air) with rate frozen over ``dt``.

    With z = rate dt: v' = v e^-z + (a + rate air) phi1, x' = x + v phi1 + (a + rate air) phi2,
    phi1 = (1 - e^-z) / rate, phi2 = (z - 1 + e^-z) / rate^2 (series for small z). With rate 0
    it is the exact parabola x + v dt + a dt^2 / 2. Shapes: position, velocity, air (N, 3);
    rate (N,); acceleration (3,); dt s, scalar or (N,). Returns the new position and
    velocity (N, 3).

    e^-z - 1 is numpy's ``expm1`` (its vectorised one where the CPU has it, as everywhere in
    the model); the rest is one compiled pass (:func:`advance`).
    """
    if len(rate) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    steps = np.asarray(dt, dtype=float).reshape(-1)  # (1,): one dt for all
    decay_minus_one = np.expm1(-(rate * (steps if len(steps) > 1 else steps[0])))
    new_position, new_velocity = np.empty((len(rate), 3)), np.empty((len(rate), 3))
    acceleration = np.asarray(acceleration, dtype=float)
    advance(position, velocity, air, rate, decay_minus_one, acceleration, steps, new_position, new_velocity)
    return new_position, new_velocity


@kernel(void(F2, F2, F2, F1, F1, F1, F1, F2, F2))
def advance(position, velocity, air, rate, decay_minus_one, acceleration, dt, new_position, new_velocity) -> None:
    """:func:`integrate`'s update, given ``decay_minus_one`` = e^-z - 1 (N,) and ``dt`` (N,) or
    (1,) s for all; written to ``new_position`` and ``new_velocity`` (N, 3). The operations of
    the numpy expressions it replaced, in their order (so the same numbers): z = rate dt;
    phi1 = (1 - z (0.5 - z / 6)) dt below z = 1e-3, else (-decay_minus_one / z) dt;
    phi2 = (0.5 - z (1 / 6 - z / 24)) dt^2 below, else ((z + decay_minus_one) / z^2) dt^2;
    forcing = air rate + acceleration; v' = v (1 + decay_minus_one) + forcing phi1;
    x' = (v phi1 + x) + forcing phi2."""
    uniform = len(dt) == 1
    for i in range(len(rate)):
        step = dt[0] if uniform else dt[i]
        z = rate[i] * step
        d = decay_minus_one[i]
        if z < 1e-3:  # series, to avoid cancellation
            phi1 = 1.0 - z * (0.5 - z / 6.0)
            phi2 = 0.5 - z * (1.0 / 6.0 - z / 24.0)
        else:
            phi1 = -d / z
            phi2 = (z + d) / (z * z)
        phi1 *= step
        phi2 *= step * step
        keep = 1.0 + d
        for k in range(3):
            forcing = air[i, k] * rate[i] + acceleration[k]
            new_velocity[i, k] = velocity[i, k] * keep + forcing * phi1
            new_position[i, k] = velocity[i, k] * phi1 + position[i, k] + forcing * phi2


def move_water(model: Model, water: Particles, paths: Paths, time: float, dt: float) -> None:
    """Gravity, drag and the shielded winds move each drop from its flight's start to the end
    of the step (in place on the water's positions, velocities and ages).

    The winds are sampled at the start positions at ``time`` s, the step's start.
    """
    n = paths.count
    if n == 0:
        return
    start, start_velocity = paths.launch_position[:n], paths.launch_velocity[:n]
    position, velocity = water.live("position"), water.live("velocity")
    radius, mass = water.live("radius"), water.live("mass")
    air = wind.air_velocity(model.winds, start, time, shielded=True) if model.winds else np.zeros_like(start)
    duration = paths.duration(dt)

    def move(rows: slice) -> None:
        if model.physics.drag:
            rate = drag.drag_rate(radius[rows], mass[rows], start_velocity[rows] - air[rows], model.physics)
        else:
            rate = np.zeros(len(radius[rows]))
        flown = dt if rows.stop <= paths.launched else duration[rows]  # a whole step, or from the launch
        position[rows], velocity[rows] = integrate(
            start[rows], start_velocity[rows], air[rows], rate, model.gravity, flown
        )

    vec.blockwise(n, move)
    water.age[:n] += duration
