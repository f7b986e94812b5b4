"""Mist shedding: Howes & Forrest's four causes, each counted separately.

Fast water sheds droplets escaping it, collisions with solids and splits shed spray, and water
braking hard sheds mist. Each cause is a rate (per second of flight, per event, or per m/s of
speed lost), so that the mist a scene makes does not depend on the time step. Each puff takes
its mass from its parent drop.
"""

from __future__ import annotations

import numpy as np

from sim import events, mist, vec
from sim.contacts import Contacts
from sim.events import MistCause, MistEvents
from sim.model import Model
from sim.paths import Paths
from sim.state import ParticleState, State
from sim.streams import Keyed, purpose

#: The counts of puffs shed, by cause.
SHED = {
    cause: events.count(f"mist_{cause.name.lower()}", f"mist puffs shed: {cause.name.lower()}", "mist")
    for cause in MistCause
}
OVERFLOW_MIST = events.count("overflow_mist", "mist puffs asked for that the mist capacity refused", "overflow")
#: A parent's share of spare mass within this relative distance of a whole number of puffs
#: counts as that number: the last bits of a drop's mass differ between CPUs (cbrt, pow), and
#: a share of exactly two puffs must give two puffs on every one of them.
PUFF_TOLERANCE = 1e-9
#: What shedding draws, keyed by drop or puff and step (see :func:`sim.streams.purpose`).
SPEED, DECELERATION, DIRECTION, LIFETIME, TURBULENCE = range(5)


def whole_puffs(share: np.ndarray, puff: float) -> np.ndarray:
    """(N,) the whole numbers of puffs of mass ``puff`` kg in ``share`` (N,) kg: floor(share /
    puff), a share a relative :data:`PUFF_TOLERANCE` short of a whole number counted whole."""
    return np.floor(share / puff * (1.0 + PUFF_TOLERANCE))


def shed_mist(
    model: Model, state: State, paths: Paths, contacts: Contacts, dt: float, *, rng: Keyed
) -> tuple[MistEvents, dict[str, int]]:
    """Shed the step's mist from the water, in place; the causes in a fixed order (speed,
    impact, deceleration, split), which decides who gets a parent's last spare mass. Counts and
    directions are drawn for each drop and puff (keyed by id and step). Returns the puffs and
    the step's counts."""
    spec, water = model.mist, state.water
    if not spec.enabled or water.count == 0:
        return MistEvents.empty(), {}
    count = water.count
    alive = ~paths.merged[:count] & ~paths.absorbed[:count]
    speed = vec.norm(water.velocity[:count])
    flown = (1.0 - paths.launch[:count]) * dt  # s each drop was in flight this step
    allowed = whole_puffs(spec.max_parent_fraction * water.mass[:count], model.mist_mass)
    requests = _Requests(allowed, state.mist.capacity - state.mist.count, water.id[:count])
    step, ids = state.step_index, water.id
    if spec.speed_rate > 0:  # escaping droplets: speed_rate puffs per second of fast flight
        fast = np.flatnonzero(alive & (speed > spec.speed_threshold))
        asked = rng.poisson(step, ids[fast], purpose(SPEED), spec.speed_rate * flown[fast], allowed[fast])
        requests.add(fast, asked, MistCause.SPEED)
    loud = contacts.impacts.speed > spec.impact_speed
    requests.add(contacts.impact_rows[loud], spec.impact_count, MistCause.IMPACT, contacts.impacts.normal[loud])
    if spec.deceleration_per_speed > 0:  # braking: puffs per m/s of speed lost (see Paths.braked)
        braking = np.flatnonzero(alive & (paths.braked[:count] > 0))
        lost = paths.braked[braking]
        asked = rng.poisson(
            step, ids[braking], purpose(DECELERATION), spec.deceleration_per_speed * lost, allowed[braking]
        )
        requests.add(braking, asked, MistCause.DECELERATION)
    requests.add(contacts.split_rows[:, 0], spec.split_count, MistCause.SPLIT, contacts.splits.normal)
    shed = _release(model, state, *requests.arrays(), rng=rng)
    causes = np.bincount(shed.cause, minlength=len(MistCause))
    return shed, {SHED[c]: int(causes[c]) for c in MistCause} | {OVERFLOW_MIST: requests.overflow}


class _Requests:
    """Puffs asked for, in cause order: parent rows, cause, and a direction ``away`` (zero: any
    direction).

    A parent gives at most ``allowed`` (C,) puffs over all causes in a step (its spare mass:
    ``max_parent_fraction`` of it), and the mist takes at most ``free`` more; what a request
    asks beyond either is never expanded (a drop braking from 1e9 m/s asks for billions), and
    what the capacity refuses is counted in ``overflow``. Entries are granted in order: cause by
    cause, and within a cause by the parents' ``ids`` (C,) (a parent's own entries in the order
    given), so the first puffs asked for are the ones made, wherever the parents are stored.
    """

    def __init__(self, allowed: np.ndarray, free: int, ids: np.ndarray) -> None:
        self.remaining = allowed.copy()
        self.room = int(free)
        self.ids = ids
        self.overflow = 0
        self.parents: list[np.ndarray] = []
        self.causes: list[np.ndarray] = []
        self.away: list[np.ndarray] = []

    def add(self, rows: np.ndarray, counts, cause: MistCause, away: np.ndarray | None = None) -> None:
        counts = np.broadcast_to(np.asarray(counts, dtype=np.int64), rows.shape)
        order = np.argsort(self.ids[rows], kind="stable")
        rows, counts = rows[order], counts[order]
        away = None if away is None else away[order]
        granted = self._grant(rows, counts)
        total = int(granted.sum())
        if total == 0:
            return
        if total > self.room:  # the first ``room`` puffs fit; the rest overflow the capacity
            self.overflow += total - self.room
            granted = np.clip(self.room - (np.cumsum(granted) - granted), 0, granted)
            total = self.room
        self.room -= total
        self.parents.append(np.repeat(rows, granted))
        self.causes.append(np.full(total, cause, dtype=np.uint8))
        self.away.append(np.zeros((total, 3)) if away is None else np.repeat(away, granted, axis=0))

    def _grant(self, rows: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """(K,) int64: each entry's count within what its parent has left, entries of the same
        parent in order; takes the grant off the parents' allowances."""
        if len(rows) == 0:
            return np.zeros(0, dtype=np.int64)
        order = np.argsort(rows, kind="stable")
        sorted_rows = rows[order]
        asked = np.minimum(counts[order], self.remaining[sorted_rows]).astype(np.int64)
        first = np.r_[True, sorted_rows[1:] != sorted_rows[:-1]]
        before = np.cumsum(asked) - asked  # asked by the entries before, over all parents
        start = np.maximum.accumulate(np.where(first, np.arange(len(rows)), 0))
        prior = before - before[start]  # ... by the entries before of the same parent
        granted = np.empty(len(rows), dtype=np.int64)
        granted[order] = np.clip(self.remaining[sorted_rows] - prior, 0, asked).astype(np.int64)
        np.subtract.at(self.remaining, rows, granted)
        return granted

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.parents:
            return np.zeros(0, np.intp), np.zeros(0, np.uint8), np.zeros((0, 3))
        return np.concatenate(self.parents), np.concatenate(self.causes), np.concatenate(self.away)


def _release(
    model: Model, state: State, parents: np.ndarray, causes: np.ndarray, away: np.ndarray, *, rng: Keyed
) -> MistEvents:
    """Create one puff per entry of ``parents`` (K,) water rows, in place.

    A puff leaves its parent's surface in a random direction, turned into the half-space of
    ``away`` (K, 3) where that is non-zero (the surface normal at an impact), at ``inherit``
    times the parent's velocity plus ``ejection_speed`` along that direction. Each takes
    ``model.mist_mass`` from its parent (at most ``max_parent_fraction`` of the parent per
    step; requests beyond are dropped) and the parent's radius shrinks to match. It is born at
    age 0 with a lifetime uniform in ``lifetime`` (1 +- ``lifetime_jitter``) and a turbulent
    air velocity drawn from the turbulence's stationary spread; these draws are its own (keyed
    by its id). The requests are within the parents' spare mass and the mist capacity already
    (:class:`_Requests`).
    """
    water, puffs, spec = state.water, state.mist, model.mist
    k = len(parents)
    if k == 0:
        return MistEvents.empty()
    np.subtract.at(water.mass, parents, model.mist_mass)
    touched = np.unique(parents)
    water.radius[touched] = model.water_radius(water.mass[touched])
    step, born = state.step_index, state.take_ids(k)
    direction = vec.unit(rng.normal(step, born, purpose(DIRECTION), 3))
    direction *= np.where(vec.dot(direction, away) < 0, -1.0, 1.0)[:, None]
    rows = slice(puffs.count, puffs.count + k)
    clearance = (water.radius[parents] + spec.radius)[:, None]
    puffs.position[rows] = water.position[parents] + direction * clearance
    puffs.velocity[rows] = spec.inherit * water.velocity[parents] + spec.ejection_speed * direction
    puffs.displacement[rows] = 0.0
    puffs.mass[rows] = model.mist_mass
    puffs.radius[rows] = spec.radius
    puffs.age[rows] = 0.0
    jitter = 2.0 * rng.uniform(step, born, purpose(LIFETIME))[:, 0] - 1.0
    puffs.lifetime[rows] = spec.lifetime * (1.0 + spec.lifetime_jitter * jitter)
    puffs.turbulence[rows] = mist.turbulence_speed(spec) * rng.normal(step, born, purpose(TURBULENCE), 3)
    puffs.state[rows] = ParticleState.MIST
    puffs.id[rows] = born
    puffs.parent_id[rows] = water.id[parents]
    puffs.count += k
    return MistEvents(
        parent_id=water.id[parents].copy(), position=puffs.position[rows].copy(), cause=causes.astype(np.uint8)
    )
