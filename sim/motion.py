"""Motion under gravity, air drag and the winds: the exact integrator for frozen drag.

Each step integrates dv/dt = g - lambda (v - u) with the drag rate lambda and the air velocity
u frozen over the step, exactly: stable for any lambda (mist relaxes to the air in ~1 ms) and,
without drag, exactly the parabola.
"""

from __future__ import annotations

import numpy as np

from sim import drag, vec, wind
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
    rate (N,); acceleration (3,) or (N, 3); dt s, scalar or (N,). Returns the new position and
    velocity (N, 3).
    """
    z = rate * dt
    decay_minus_one = np.expm1(-z)
    small = z < 1e-3  # series below, to avoid cancellation
    safe = np.where(small, 1.0, z)
    phi1 = np.where(small, 1.0 - z * (0.5 - z / 6.0), -decay_minus_one / safe)
    phi1 *= dt
    phi2 = np.where(small, 0.5 - z * (1.0 / 6.0 - z / 24.0), (z + decay_minus_one) / (safe * safe))
    phi2 *= dt * dt
    forcing = air * rate[:, None]
    forcing += acceleration
    new_velocity = velocity * (1.0 + decay_minus_one)[:, None]
    new_velocity += forcing * phi1[:, None]
    new_position = velocity * phi1[:, None]
    new_position += position
    new_position += forcing * phi2[:, None]
    return new_position, new_velocity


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
