"""Mist: shedding from water, and the motion of the light puffs."""

from __future__ import annotations

import numpy as np

from sim import forces, neighbors, vec
from sim.events import MistEvents, Overflow
from sim.model import Model
from sim.state import Particles, ParticleState, State


def _rank_within(groups: np.ndarray) -> np.ndarray:
    """(K,) position of each entry among the entries with the same value (stable order)."""
    order = np.argsort(groups, kind="stable")
    sorted_groups = groups[order]
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    run = np.repeat(starts, np.diff(np.r_[starts, len(groups)]))
    rank = np.empty(len(groups), dtype=np.int64)
    rank[order] = np.arange(len(groups)) - run
    return rank


def shed(
    model: Model, state: State, parents: np.ndarray, causes: np.ndarray, away: np.ndarray, overflow: np.ndarray, *, rng
) -> MistEvents:
    """Create one mist puff per entry of ``parents`` (K,) water row indices, in place.

    A puff leaves its parent's surface in a random direction, turned into the half-space of
    ``away`` (K, 3) where that is non-zero (the surface normal at an impact). Each puff takes
    ``model.mist_mass`` from its parent (at most ``max_parent_fraction`` of the parent per
    step; requests beyond are dropped), and the parent's radius shrinks to match its volume.
    Puffs beyond the mist capacity are counted in ``overflow``.
    """
    water, mist, spec = state.water, state.mist, model.mist
    if len(parents) == 0 or not spec.enabled:
        return MistEvents.empty()
    allowed = np.floor(spec.max_parent_fraction * water.mass[parents] / model.mist_mass)
    keep = _rank_within(parents) < allowed
    parents, causes, away = parents[keep], causes[keep], away[keep]
    free = mist.capacity - mist.count
    if len(parents) > free:
        overflow[Overflow.MIST] += len(parents) - free
        parents, causes, away = parents[:free], causes[:free], away[:free]
    k = len(parents)
    if k == 0:
        return MistEvents.empty()
    np.subtract.at(water.mass, parents, model.mist_mass)
    touched = np.unique(parents)
    water.radius[touched] = model.water_radius(water.mass[touched])
    direction = rng.standard_normal((k, 3))
    direction = vec.unit(direction)
    direction *= np.where(np.einsum("ij,ij->i", direction, away) < 0, -1.0, 1.0)[:, None]
    rows = slice(mist.count, mist.count + k)
    clearance = (water.radius[parents] + spec.radius)[:, None]
    mist.position[rows] = water.position[parents] + direction * clearance
    mist.velocity[rows] = spec.inherit * water.velocity[parents] + spec.ejection_speed * direction
    mist.displacement[rows] = 0.0
    mist.mass[rows] = model.mist_mass
    mist.radius[rows] = spec.radius
    mist.age[rows] = spec.lifetime * spec.lifetime_jitter * rng.random(k)
    mist.state[rows] = ParticleState.MIST
    mist.id[rows] = state.take_ids(k)
    mist.parent_id[rows] = water.id[parents]
    mist.count += k
    return MistEvents(
        parent_id=water.id[parents].copy(), position=mist.position[rows].copy(), cause=causes.astype(np.uint8)
    )


def swell_radius(model: Model, mist: Particles) -> np.ndarray:
    """(M,) m: puff radius r0 (1 + swell sin(pi age / lifetime)), r0 from the puff's mass."""
    spec = model.mist
    life = np.clip(mist.live("age") / spec.lifetime, 0.0, 1.0)
    return model.water_radius(mist.live("mass")) * (1.0 + spec.swell * np.sin(np.pi * life))


def advance(model: Model, mist: Particles, water: Particles, time: float, dt: float, *, rng) -> None:
    """Move the live mist over one step, in place.

    The air a puff feels: every wind at full strength, plus ``entrainment`` times the mean
    velocity of the water in its grid cell ``entrainment_radius`` wide (fast water drags air
    along), plus a
    random turbulent air velocity of standard deviation turbulence / sqrt(dt) (a random walk
    of turbulence * sqrt(t) metres, independent of dt). Body force: gravity plus ``buoyancy`` up.
    """
    spec = model.mist
    n = mist.count
    if n == 0:
        return
    position, velocity = mist.live("position"), mist.live("velocity")
    air = forces.air_velocity(model.winds, position, time, shielded=False)
    if spec.entrainment > 0 and water.count:
        air = air + spec.entrainment * neighbors.cell_mean(
            position, water.live("position"), water.live("velocity"), spec.entrainment_radius
        )
    if spec.turbulence > 0:
        air = air + (spec.turbulence / np.sqrt(dt)) * rng.standard_normal((n, 3))
    rate = forces.drag_rate(mist.live("radius"), mist.live("mass"), velocity - air, model.physics)
    acceleration = model.gravity + np.array([0.0, 0.0, spec.buoyancy])
    new_position, new_velocity = forces.integrate(position, velocity, air, rate, acceleration, dt)
    mist.displacement[:n] = new_position - position
    mist.position[:n] = new_position
    mist.velocity[:n] = new_velocity
    mist.age[:n] += dt
