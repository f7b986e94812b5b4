"""Mist shedding: Howes & Forrest's four causes, each counted separately.

Fast water sheds droplets escaping it, collisions with solids and splits shed spray, and water
braking hard sheds mist. Each cause is a rate (per second of flight, per event, or per m/s of
speed lost), so that the mist a scene makes does not depend on the time step. Each puff takes
its mass from its parent drop.
"""

from __future__ import annotations

import numpy as np

from sim import mist, vec
from sim.contacts import Contacts
from sim.events import MistCause, MistEvents, Overflow
from sim.model import Model
from sim.state import ParticleState, State


def shed_mist(model: Model, state: State, contacts: Contacts, dt: float, overflow: np.ndarray, *, rng) -> MistEvents:
    """Shed the step's mist from the water, in place; the causes in a fixed order (speed,
    impact, deceleration, split), which decides who gets a parent's last spare mass."""
    spec, water = model.mist, state.water
    if not spec.enabled or water.count == 0:
        return MistEvents.empty()
    paths, count = contacts.paths, water.count
    alive = ~paths.merged[:count] & ~paths.absorbed[:count]
    speed = vec.norm(water.velocity[:count])
    flown = (1.0 - paths.launch[:count]) * dt  # s each drop was in flight this step
    requests = _Requests()
    if spec.speed_rate > 0:  # escaping droplets: speed_rate puffs per second of fast flight
        fast = np.flatnonzero(alive & (speed > spec.speed_threshold))
        requests.add(fast, rng.poisson(spec.speed_rate * flown[fast]), MistCause.SPEED)
    loud = contacts.impacts.speed > spec.impact_speed
    requests.add(contacts.impact_rows[loud], spec.impact_count, MistCause.IMPACT, contacts.impacts.normal[loud])
    if spec.deceleration_per_speed > 0:  # braking: puffs per m/s of speed lost (see Paths.braked)
        braking = np.flatnonzero(alive & (paths.braked[:count] > 0))
        lost = paths.braked[braking]
        requests.add(braking, rng.poisson(spec.deceleration_per_speed * lost), MistCause.DECELERATION)
    requests.add(contacts.split_rows[:, 0], spec.split_count, MistCause.SPLIT, contacts.splits.normal)
    return _release(model, state, *requests.arrays(), overflow, rng=rng)


class _Requests:
    """Puffs asked for: parent rows, cause, and a direction ``away`` (zero: any direction)."""

    def __init__(self) -> None:
        self.parents, self.causes, self.away = [], [], []

    def add(self, rows: np.ndarray, counts, cause: MistCause, away: np.ndarray | None = None) -> None:
        counts = np.broadcast_to(np.asarray(counts, dtype=np.int64), rows.shape)
        total = int(counts.sum())
        if total == 0:
            return
        self.parents.append(np.repeat(rows, counts))
        self.causes.append(np.full(total, cause, dtype=np.uint8))
        self.away.append(np.zeros((total, 3)) if away is None else np.repeat(away, counts, axis=0))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.parents:
            return np.zeros(0, np.intp), np.zeros(0, np.uint8), np.zeros((0, 3))
        return np.concatenate(self.parents), np.concatenate(self.causes), np.concatenate(self.away)


def _rank_within(groups: np.ndarray) -> np.ndarray:
    """(K,) position of each entry among the entries with the same value (stable order)."""
    order = np.argsort(groups, kind="stable")
    sorted_groups = groups[order]
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    run = np.repeat(starts, np.diff(np.r_[starts, len(groups)]))
    rank = np.empty(len(groups), dtype=np.int64)
    rank[order] = np.arange(len(groups)) - run
    return rank


def _release(
    model: Model, state: State, parents: np.ndarray, causes: np.ndarray, away: np.ndarray, overflow, *, rng
) -> MistEvents:
    """Create one puff per entry of ``parents`` (K,) water rows, in place.

    A puff leaves its parent's surface in a random direction, turned into the half-space of
    ``away`` (K, 3) where that is non-zero (the surface normal at an impact), at ``inherit``
    times the parent's velocity plus ``ejection_speed`` along that direction. Each takes
    ``model.mist_mass`` from its parent (at most ``max_parent_fraction`` of the parent per
    step; requests beyond are dropped) and the parent's radius shrinks to match. It is born at
    age 0 with a lifetime uniform in ``lifetime`` (1 +- ``lifetime_jitter``) and a turbulent
    air velocity drawn from the turbulence's stationary spread. Puffs beyond the mist capacity
    are counted in ``overflow``.
    """
    water, puffs, spec = state.water, state.mist, model.mist
    if len(parents) == 0:
        return MistEvents.empty()
    allowed = np.floor(spec.max_parent_fraction * water.mass[parents] / model.mist_mass)
    keep = _rank_within(parents) < allowed
    parents, causes, away = parents[keep], causes[keep], away[keep]
    free = puffs.capacity - puffs.count
    if len(parents) > free:
        overflow[Overflow.MIST] += len(parents) - free
        parents, causes, away = parents[:free], causes[:free], away[:free]
    k = len(parents)
    if k == 0:
        return MistEvents.empty()
    np.subtract.at(water.mass, parents, model.mist_mass)
    touched = np.unique(parents)
    water.radius[touched] = model.water_radius(water.mass[touched])
    direction = vec.unit(rng.standard_normal((k, 3)))
    direction *= np.where(vec.dot(direction, away) < 0, -1.0, 1.0)[:, None]
    rows = slice(puffs.count, puffs.count + k)
    clearance = (water.radius[parents] + spec.radius)[:, None]
    puffs.position[rows] = water.position[parents] + direction * clearance
    puffs.velocity[rows] = spec.inherit * water.velocity[parents] + spec.ejection_speed * direction
    puffs.displacement[rows] = 0.0
    puffs.mass[rows] = model.mist_mass
    puffs.radius[rows] = spec.radius
    puffs.age[rows] = 0.0
    puffs.lifetime[rows] = spec.lifetime * (1.0 + spec.lifetime_jitter * rng.uniform(-1.0, 1.0, k))
    puffs.turbulence[rows] = mist.turbulence_speed(spec) * rng.standard_normal((k, 3))
    puffs.state[rows] = ParticleState.MIST
    puffs.id[rows] = state.take_ids(k)
    puffs.parent_id[rows] = water.id[parents]
    puffs.count += k
    return MistEvents(
        parent_id=water.id[parents].copy(), position=puffs.position[rows].copy(), cause=causes.astype(np.uint8)
    )
