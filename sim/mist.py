"""Mist: the motion of the light puffs, their swelling and their holding at solids.

Mist "is very light, falls slower, is very susceptible to the water body and to wind, may rise
as well as fall, expands and contracts, and is less predictable" (Howes & Forrest). A puff is a
droplet of tens of microns in drag-dominated motion (it relaxes to the air in ~1 ms), so it
goes where the air goes: the full wind (mist is not shielded), the air dragged along by the
water around it, turbulent air, gravity and a buoyant updraft. The turbulent air is an
Ornstein-Uhlenbeck velocity u per puff, du = -u dt / T + sigma sqrt(2 / T) dW with correlation
time T = ``turbulence_time``: its spread sigma does not depend on the step, and a puff riding it
random-walks by sqrt(2 sigma^2 T t) = ``turbulence`` sqrt(t) per axis for t >> T.
"""

from __future__ import annotations

import numpy as np

from sim import drag, neighbors, vec, wind
from sim.model import Model
from sim.motion import integrate
from sim.solids import CONTACT_GAP, first_hits
from sim.spec import MistSpec
from sim.state import Mist, Particles


def turbulence_speed(spec: MistSpec) -> float:
    """m/s per axis: the stationary spread sigma of the turbulent air, turbulence / sqrt(2 T)."""
    return spec.turbulence / np.sqrt(2.0 * spec.turbulence_time)


def advance_turbulence(spec: MistSpec, turbulence: np.ndarray, dt: float, *, rng) -> None:
    """The exact Ornstein-Uhlenbeck update of the turbulent air velocities (N, 3), in place:
    u <- u e^(-dt/T) + sigma sqrt(1 - e^(-2 dt/T)) xi, xi standard normal."""
    decay = np.exp(-dt / spec.turbulence_time)
    turbulence *= decay
    turbulence += (turbulence_speed(spec) * np.sqrt(-np.expm1(-2.0 * dt / spec.turbulence_time))) * rng.standard_normal(
        turbulence.shape
    )


def move(model: Model, puffs: Mist, water: Particles, time: float, dt: float, *, rng) -> None:
    """Move the live mist over one step, in place; puffs reaching a solid stay at its surface.

    The air a puff feels: every wind at full strength, plus ``entrainment`` times the mean
    velocity of the water in its grid cell ``entrainment_radius`` wide (fast water drags air
    along), plus its turbulent air velocity. Body force: gravity plus ``buoyancy`` up.
    """
    spec = model.mist
    n = puffs.count
    if n == 0:
        return
    position, velocity = puffs.live("position"), puffs.live("velocity")
    air = wind.air_velocity(model.winds, position, time, shielded=False)
    if spec.entrainment > 0 and water.count:
        air = air + spec.entrainment * neighbors.cell_mean(
            position, water.live("position"), water.live("velocity"), spec.entrainment_radius
        )
    if spec.turbulence > 0:
        turbulence = puffs.live("turbulence")
        advance_turbulence(spec, turbulence, dt, rng=rng)
        air = air + turbulence
    rate = drag.drag_rate(puffs.live("radius"), puffs.live("mass"), velocity - air, model.physics)
    acceleration = model.gravity + np.array([0.0, 0.0, spec.buoyancy])
    new_position, new_velocity = integrate(position, velocity, air, rate, acceleration, dt)
    puffs.displacement[:n] = new_position - position
    puffs.position[:n] = new_position
    puffs.velocity[:n] = new_velocity
    puffs.age[:n] += dt
    hold_at_solids(model, puffs)


def hold_at_solids(model: Model, puffs: Particles) -> None:
    """Stop mist whose last move touched a solid at the contact, keeping only the part of its
    velocity along the surface (mist drifts over rocks and pools rather than into them)."""
    n = puffs.count
    if n == 0 or model.solids.count == 0:
        return
    end = puffs.position[:n]
    start = end - puffs.displacement[:n]
    hits = first_hits(model.solids, start, end - start, puffs.radius[:n])
    rows = hits.rows
    if len(rows) == 0:
        return
    normal = hits.normal
    resting = hits.contact + CONTACT_GAP * normal
    velocity = puffs.velocity[rows]
    puffs.velocity[rows] = velocity - np.minimum(vec.dot(velocity, normal), 0.0)[:, None] * normal
    puffs.position[rows] = resting
    puffs.displacement[rows] = resting - start[rows]


def swell(model: Model, puffs: Mist) -> None:
    """Puff radii r0 (1 + swell sin(pi age / lifetime)), r0 from each puff's mass (in place)."""
    life = np.clip(puffs.live("age") / puffs.live("lifetime"), 0.0, 1.0)
    puffs.radius[: puffs.count] = model.water_radius(puffs.live("mass")) * (
        1.0 + model.mist.swell * np.sin(np.pi * life)
    )
