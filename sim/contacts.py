"""The step's contacts in time order: drops meet drops (bounce, coalesce) and solids (impact,
split, slide, absorb), each at the moment it happens.

After the motion every drop moves on a straight path over the step. Contacts are resolved in
rounds: each drop's earliest coming contact (with a solid or another drop) is found, every
contact that is the earliest for all the drops it involves is resolved at its moment, and the
drops it changes continue from there on new paths, which the next round tests again against
the solids and against the drops near them. So a drop reflected by a rock meets the drops it
flies into in the same step, a drop struck by another one reaches the rock at the right moment,
and a chain of slow drops merges into one blob: outcomes converge as the step shrinks (taking
one contact per drop per step, or pairs before solids, made bounce rates grow by a fifth at
every halving of dt in a splashing jet). After :data:`MAX_ROUNDS` rounds the remaining pair
contacts wait for the next step and the remaining solid contacts stop their drops at the
surface, so that nothing passes through a solid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim import impacts, neighbors, pairs, vec
from sim.events import ImpactEvents, ImpactOutcome, Overflow, PairEvents, PairOutcome, SplitEvents
from sim.model import Model
from sim.motion import Flight
from sim.solids import CONTACT_GAP, first_hits, near_surface
from sim.state import Particles, ParticleState, State

#: Rounds of contacts per step; a drop takes part in at most one contact per round.
MAX_ROUNDS = 16


@dataclass
class Paths:
    """Each water drop's straight path over the rest of the step, and what has happened to it.

    The path runs from ``origin`` at the step's start (extended back, for a drop whose path
    began later) to ``end`` at its end, x(t) = origin + t (end - origin), and is valid for the
    fractions t of the step in [``begin``, 1]; ``end`` is the water's position array, so every
    drop is where its path ends when the contacts are done.

    Attributes:
        origin: (C, 3) m. end: (C, 3) m, the water's positions. begin: (C,).
        start: (C, 3) m where the drop's step started (its flight's start; the mass-weighted
            start of a blob's drops; a split child's parent's): the drawn vector's origin.
        launch: (C,) fraction of the step at which the drop's flight began (0, or its launch).
        braked: (C,) m/s of speed lost to braking (what sheds deceleration mist): the speed drag
            took in the motion if that braking was harder than the scene's
            ``mist.deceleration_threshold``, plus all the speed lost in contacts with other
            drops (where braking is sudden); summed over the drops a blob merged.
        merged, absorbed, struck: (C,) bool: vanished into a blob, taken by a pool, touched a
            solid (impact, not sliding) this step.
    """

    origin: np.ndarray
    end: np.ndarray
    begin: np.ndarray
    start: np.ndarray
    launch: np.ndarray
    braked: np.ndarray
    merged: np.ndarray
    absorbed: np.ndarray
    struck: np.ndarray

    @classmethod
    def after_motion(cls, flight: Flight, water: Particles, braking_threshold: float | None, dt: float) -> Paths:
        """The chords from each flight's start to the drop's position after the motion; drag
        braking counts where it was harder than ``braking_threshold`` m/s^2 on average (None:
        braking is not counted)."""
        n, capacity = flight.count, water.capacity
        origin, begin, braked = vec.empty_rows(capacity), np.empty(capacity), np.empty(capacity)
        start, end = flight.start, water.position
        origin[:n] = start[:n]
        begin[:n] = flight.begin[:n]
        late = np.flatnonzero(begin[:n])  # launched during the step: the path extended back to t = 0
        share = (begin[late] / (1.0 - begin[late]))[:, None]
        origin[late] -= share * (end[late] - start[late])

        def braking(rows: slice) -> None:
            lost = vec.norm(flight.velocity[rows]) - vec.norm(water.velocity[rows])
            braked[rows] = np.where(lost > braking_threshold * (1.0 - begin[rows]) * dt, lost, 0.0)

        if braking_threshold is None:
            braked[:n] = 0.0
        else:
            vec.blockwise(n, braking)
        flags = [np.zeros(capacity, dtype=bool) for _ in range(3)]
        return cls(origin, end, begin, start, flight.begin, braked, *flags)

    def at(self, rows: np.ndarray, time: np.ndarray) -> np.ndarray:
        """(K, 3) m: where drops ``rows`` are at step fractions ``time`` (K,)."""
        origin = self.origin[rows]
        return origin + time[:, None] * (self.end[rows] - origin)

    def restart(self, rows: np.ndarray, position: np.ndarray, velocity: np.ndarray, time: np.ndarray, dt: float):
        """Drops ``rows`` continue from ``position`` (K, 3) at fractions ``time`` (K,) with
        ``velocity`` (K, 3) m/s for the rest of the step."""
        self.origin[rows] = position - (time * dt)[:, None] * velocity
        self.end[rows] = position + ((1.0 - time) * dt)[:, None] * velocity
        self.begin[rows] = time

    def stop(self, rows: np.ndarray, position: np.ndarray, time: np.ndarray) -> None:
        """Drops ``rows`` stay at ``position`` (K, 3) from fractions ``time`` (K,) to the step's end."""
        self.origin[rows] = position
        self.end[rows] = position
        self.begin[rows] = time

    def copy_rows(self, source: np.ndarray, target: np.ndarray) -> None:
        for array in (self.origin, self.end, self.begin, self.start, self.launch, self.braked, self.struck):
            array[target] = array[source]
        self.merged[target] = False
        self.absorbed[target] = False

    def active(self, rows: np.ndarray) -> np.ndarray:
        """(K,) bool: drops that still move and can meet something."""
        return ~self.merged[rows] & ~self.absorbed[rows] & (self.begin[rows] < 1.0)


@dataclass
class Contacts:
    """What the step's contacts did.

    Attributes:
        impacts, splits, pairs: the events, in the order they were resolved.
        impact_rows: (I,) water row of each impact (rows stay valid until the step's removal).
        split_rows: (S, 2) water rows of each split's two children.
        paths: the drops' paths and flags (merged, absorbed, struck).
        merged_count: drops that vanished into blobs.
        rounds: contact rounds used.
    """

    impacts: ImpactEvents
    splits: SplitEvents
    pairs: PairEvents
    impact_rows: np.ndarray
    split_rows: np.ndarray
    paths: Paths
    merged_count: int
    rounds: int


@dataclass
class _Log:
    impacts: list = field(default_factory=list)
    impact_rows: list = field(default_factory=list)
    splits: list = field(default_factory=list)
    split_rows: list = field(default_factory=list)
    pairs: list = field(default_factory=list)
    merged: int = 0


@dataclass
class _SolidHits:
    """Each drop's earliest coming solid contact on its current path, (H,) each."""

    rows: np.ndarray
    time: np.ndarray
    normal: np.ndarray
    solid: np.ndarray
    contact: np.ndarray

    @classmethod
    def find(cls, model: Model, paths: Paths, rows: np.ndarray, radius: np.ndarray) -> _SolidHits:
        """The solid contacts of drops ``rows`` on their current paths."""
        rows = rows[paths.active(rows)]
        if model.solids.count == 0 or len(rows) == 0:
            return cls(rows[:0], np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int32), np.zeros((0, 3)))
        begin = paths.begin[rows]
        segment_start = paths.at(rows, begin)
        return cls.of(
            first_hits(model.solids, segment_start, paths.end[rows] - segment_start, radius[rows]), rows, begin
        )

    @classmethod
    def first(cls, model: Model, paths: Paths, flight: Flight, radius: np.ndarray) -> _SolidHits:
        """The solid contacts of every drop on its path after the motion (the flight's chord)."""
        n = flight.count
        if model.solids.count == 0 or n == 0:
            return cls(np.zeros(0, np.intp), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int32), np.zeros((0, 3)))
        start = flight.start[:n]
        hits = first_hits(model.solids, start, paths.end[:n] - start, radius[:n])
        return cls.of(hits, np.arange(n), flight.begin[:n])

    @classmethod
    def of(cls, hits, rows: np.ndarray, begin: np.ndarray) -> _SolidHits:
        """From :func:`sim.solids.first_hits` of drops ``rows`` whose paths start at ``begin``."""
        found = begin[hits.rows]
        return cls(rows[hits.rows], found + hits.fraction * (1.0 - found), hits.normal, hits.solid, hits.contact)

    def take(self, keep: np.ndarray) -> _SolidHits:
        return _SolidHits(self.rows[keep], self.time[keep], self.normal[keep], self.solid[keep], self.contact[keep])

    def join(self, other: _SolidHits) -> _SolidHits:
        return _SolidHits(*(np.concatenate([a, b]) for a, b in zip(vars(self).values(), vars(other).values())))


def _touches(candidates: np.ndarray, paths: Paths, radius: np.ndarray) -> pairs.Touches:
    if len(candidates) == 0:
        return pairs.Touches(*(np.zeros(0, np.intp),) * 2, np.zeros(0), np.zeros((0, 3)))
    return pairs.first_touch(candidates, paths.origin, paths.end, paths.begin, radius)


def _take(touches: pairs.Touches, keep: np.ndarray) -> pairs.Touches:
    return pairs.Touches(touches.i[keep], touches.j[keep], touches.time[keep], touches.normal[keep])


def _join(a: pairs.Touches, b: pairs.Touches) -> pairs.Touches:
    return pairs.Touches(*(np.concatenate([x, y]) for x, y in zip(vars(a).values(), vars(b).values())))


def earliest(
    hit_rows: np.ndarray, hit_time: np.ndarray, pair_i: np.ndarray, pair_j: np.ndarray, pair_time, count: int
) -> tuple[np.ndarray, np.ndarray]:
    """Which coming contacts happen next: (H,) bool for the solid contacts of ``hit_rows`` at
    ``hit_time`` and (P,) bool for the pair contacts (``pair_i``, ``pair_j``) at ``pair_time``
    (step fractions; rows < ``count``). A contact is taken if it is the earliest of every drop
    it involves (ties: solid contacts first, then in the given order); so each drop takes
    part in at most one, and the earliest of all is always taken."""
    times = np.concatenate([hit_time, pair_time])
    rank = np.empty(len(times), dtype=np.int64)
    rank[np.argsort(times, kind="stable")] = np.arange(len(times))
    hit_rank, pair_rank = rank[: len(hit_time)], rank[len(hit_time) :]
    best = np.full(count, len(times), dtype=np.int64)
    np.minimum.at(best, hit_rows, hit_rank)
    np.minimum.at(best, pair_i, pair_rank)
    np.minimum.at(best, pair_j, pair_rank)
    return best[hit_rows] == hit_rank, (best[pair_i] == pair_rank) & (best[pair_j] == pair_rank)


def resolve(
    model: Model,
    state: State,
    flight: Flight,
    search: neighbors.PairSearch,
    dt: float,
    overflow: np.ndarray,
    *,
    rng: np.random.Generator,
) -> Contacts:
    """Resolve the water's contacts of the step in time order (in place on ``state.water``),
    from the paths the motion left (``flight`` to the drops' positions); ``search`` supplies
    the candidate pairs. Leaves every drop at its position at the end of the step and its
    displacement the vector from its flight's start."""
    water = state.water
    n = water.count
    sheds = model.mist.enabled and model.mist.deceleration_per_speed > 0
    paths = Paths.after_motion(flight, water, model.mist.deceleration_threshold if sheds else None, dt)
    radius = water.radius
    log = _Log()
    hits = _SolidHits.first(model, paths, flight, radius)
    found = search.candidates(
        paths.origin[:n], paths.end[:n] - paths.origin[:n], radius[:n], water.id[:n], water.parent_id[:n]
    )
    touches = _touches(found, paths, radius)
    moved = np.zeros(0, dtype=np.intp)  # rows whose paths are no longer the ones searched
    rounds = 0
    while len(hits.rows) or len(touches):
        if rounds == MAX_ROUNDS:  # the rest waits; no drop may pass through a solid meanwhile
            _impacts(model, state, paths, hits, dt, overflow, log, rng=rng, final=True)
            break
        rounds += 1
        # The contacts that come first for every drop they involve happen now ...
        take_hit, take_pair = earliest(hits.rows, hits.time, touches.i, touches.j, touches.time, water.count)
        changed = np.concatenate(
            [
                _impacts(model, state, paths, hits.take(take_hit), dt, overflow, log, rng=rng),
                _pair_contacts(model, state, paths, _take(touches, take_pair), dt, log, rng=rng),
            ]
        )
        # ... and the drops they sent on new paths are tested again, against solids and drops.
        changed = np.unique(changed)
        moved = np.union1d(moved, changed)
        kept = ~take_hit & ~np.isin(hits.rows, changed)
        hits = hits.take(kept).join(_SolidHits.find(model, paths, changed, radius))
        kept = ~take_pair & ~np.isin(touches.i, changed) & ~np.isin(touches.j, changed)
        fresh = _candidates_near(search, paths, radius, changed[paths.active(changed)], moved)
        touches = _join(_take(touches, kept), _touches(fresh, paths, radius))
    count = water.count
    water.displacement[:count] = water.position[:count] - paths.start[:count]
    return Contacts(
        impacts=ImpactEvents.concat(log.impacts),
        splits=SplitEvents.concat(log.splits),
        pairs=PairEvents.concat(log.pairs),
        impact_rows=np.concatenate(log.impact_rows) if log.impact_rows else np.zeros(0, np.intp),
        split_rows=np.concatenate(log.split_rows) if log.split_rows else np.zeros((0, 2), np.intp),
        paths=paths,
        merged_count=log.merged,
        rounds=rounds,
    )


def _candidates_near(
    search: neighbors.PairSearch,
    paths: Paths,
    radius: np.ndarray,
    changed: np.ndarray,
    moved: np.ndarray,
) -> np.ndarray:
    """(P, 2) candidate pairs of drops on new paths (``changed``) with any other drop: the
    searched drops near them whose paths are still the searched ones, and the ``moved``
    drops (whose paths changed in this step, split children among them)."""
    if len(changed) == 0 or not search.enabled:
        return np.zeros((0, 2), dtype=np.intp)
    centre, reach = search.frame(*_lines(paths, changed), radius[changed])
    near = search.near(centre, reach)
    mine, other = changed[near[:, 0]], near[:, 1]
    keep = ~np.isin(other, moved) & paths.active(other)
    found = [np.column_stack([mine[keep], other[keep]])]
    moving = moved[paths.active(moved)]
    if len(moving) > 1:
        centre, reach = search.frame(*_lines(paths, moving), radius[moving])
        among = moving[neighbors.candidate_pairs(centre, reach)]
        found.append(among[np.isin(among[:, 0], changed) | np.isin(among[:, 1], changed)])
    return neighbors.unique_pairs(np.concatenate(found))


def _lines(paths: Paths, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Origins, rates (end - origin) and begins of the paths of ``rows``."""
    origin = paths.origin[rows]
    return origin, paths.end[rows] - origin, paths.begin[rows]


def _impacts(
    model: Model, state: State, paths: Paths, hits: _SolidHits, dt: float, overflow, log: _Log, *, rng, final=False
) -> np.ndarray:
    """Answer the solid contacts ``hits`` at their moments (reflect, slide, split, absorb); a
    ``final`` contact leaves its drop at the surface for the rest of the step. Returns the rows
    whose paths changed (children of splits included)."""
    rows = hits.rows
    if len(rows) == 0:
        return rows
    water, materials = state.water, model.materials
    incoming = water.velocity[rows]
    response = impacts.respond(incoming, hits.normal, hits.solid, water.radius[rows], materials, rng=rng)
    split_at = np.flatnonzero(response.outcome == ImpactOutcome.SPLIT)
    room = water.capacity - water.count
    if len(split_at) > room:
        overflow[Overflow.SPLIT] += len(split_at) - room
        response.outcome[split_at[room:]] = ImpactOutcome.REFLECT
        split_at = split_at[:room]
    hit = ~response.sliding
    log.impacts.append(
        ImpactEvents(
            particle_id=water.id[rows[hit]],
            time=state.time + hits.time[hit] * dt,
            position=hits.contact[hit],
            normal=hits.normal[hit],
            speed=vec.norm(incoming[hit]),
            angle=response.angle[hit],
            mass=water.mass[rows[hit]],
            radius=water.radius[rows[hit]],
            solid=hits.solid[hit].astype(np.int32),
            outcome=response.outcome[hit],
        )
    )
    log.impact_rows.append(rows[hit])
    absorb = response.outcome == ImpactOutcome.ABSORB
    paths.struck[rows[hit]] = True
    paths.absorbed[rows[absorb]] = True
    water.state[rows[hit & ~absorb]] = ParticleState.STRUCK
    resting = hits.contact + CONTACT_GAP * hits.normal
    water.velocity[rows] = response.velocity
    if final:
        paths.stop(rows, resting, hits.time)
    else:
        paths.restart(rows, resting, response.velocity, hits.time, dt)
    paths.stop(rows[absorb], hits.contact[absorb], hits.time[absorb])
    changed = [rows[~absorb]]
    if len(split_at):
        children = _split(
            model, state, paths, hits.take(split_at), incoming[split_at], resting[split_at], dt, log, rng=rng
        )
        if final:  # the halves stay where they split off
            every = children.ravel()
            moment = np.repeat(hits.time[split_at], 2)  # children are (row, new row) per split
            paths.stop(every, paths.at(every, moment), moment)
        changed.append(children.ravel())
    return np.concatenate(changed)


def _split(model: Model, state: State, paths: Paths, hits: _SolidHits, incoming, resting, dt, log: _Log, *, rng):
    """Split each drop of ``hits`` (already rebounding) into two halves of equal mass, in
    place: the drop's row holds one, a new row the other. Returns the children rows (K, 2)."""
    water = state.water
    rows, k = hits.rows, len(hits.rows)
    new_rows = np.arange(water.count, water.count + k)
    water.count += k
    spread = model.materials.split_spread[hits.solid]
    velocity_a, velocity_b, tangent = impacts.split_velocities(
        incoming, water.velocity[rows], hits.normal, spread, rng=rng
    )
    parent_id = water.id[rows].copy()
    parent_mass = water.mass[rows].copy()
    half = 0.5 * parent_mass
    for name in Particles.FIELDS:
        array = getattr(water, name)
        array[new_rows] = array[rows]
    paths.copy_rows(rows, new_rows)
    paths.braked[new_rows] = 0.0  # the parent's braking stays with one half
    water.mass[rows], water.mass[new_rows] = half, parent_mass - half
    water.radius[rows], water.radius[new_rows] = model.water_radius(half), model.water_radius(parent_mass - half)
    water.velocity[rows], water.velocity[new_rows] = velocity_a, velocity_b
    water.position[rows] = resting + water.radius[rows, None] * tangent
    water.position[new_rows] = resting - water.radius[new_rows, None] * tangent
    water.state[rows] = water.state[new_rows] = ParticleState.SPLIT
    water.parent_id[rows] = water.parent_id[new_rows] = parent_id
    water.id[rows] = state.take_ids(k)
    water.id[new_rows] = state.take_ids(k)
    for part in (rows, new_rows):
        paths.restart(part, water.position[part], water.velocity[part], hits.time, dt)
    children = np.stack([rows, new_rows], axis=1)
    log.split_rows.append(children)
    log.splits.append(
        SplitEvents(
            parent_id=parent_id,
            child_id=np.stack([water.id[rows], water.id[new_rows]], axis=1),
            time=state.time + hits.time * dt,
            position=resting,
            normal=hits.normal,
            speed=vec.norm(incoming),
            mass=parent_mass,
        )
    )
    return children


def _pair_contacts(
    model: Model, state: State, paths: Paths, touches: pairs.Touches, dt: float, log: _Log, *, rng
) -> np.ndarray:
    """Bounce or coalesce the touching pairs at their moments (in place). Returns the rows
    whose paths changed (the merged-away drops included)."""
    if len(touches) == 0:
        return np.zeros(0, dtype=np.intp)
    water = state.water
    i, j, time, normal = touches.i, touches.j, touches.time, touches.normal
    relative_speed = vec.norm(water.velocity[i] - water.velocity[j])
    at_i, at_j = paths.at(i, time), paths.at(j, time)
    reach = 1.0 + pairs.PRESSED_MARGIN
    pressed = near_surface(model.solids, at_i, reach * water.radius[i])
    pressed |= near_surface(model.solids, at_j, reach * water.radius[j])
    outcome = pairs.outcome(
        relative_speed, water.radius[i], water.radius[j], model.collision, model.physics, pressed, rng=rng
    )
    log.pairs.append(
        PairEvents(
            id_a=water.id[i].copy(),
            id_b=water.id[j].copy(),
            time=state.time + time * dt,
            position=0.5 * (at_i + at_j),
            relative_speed=relative_speed,
            outcome=outcome,
        )
    )
    bouncing = outcome == PairOutcome.BOUNCE
    bi, bj = i[bouncing], j[bouncing]
    if len(bi):
        before = vec.norm(water.velocity[bi]), vec.norm(water.velocity[bj])
        pairs.bounce(water.velocity, water.mass, bi, bj, normal[bouncing], model.collision.restitution)
        paths.braked[bi] += np.maximum(before[0] - vec.norm(water.velocity[bi]), 0.0)
        paths.braked[bj] += np.maximum(before[1] - vec.norm(water.velocity[bj]), 0.0)
        paths.restart(bi, at_i[bouncing], water.velocity[bi], time[bouncing], dt)
        paths.restart(bj, at_j[bouncing], water.velocity[bj], time[bouncing], dt)
    merging = ~bouncing
    if not merging.any():
        return np.concatenate([bi, bj])
    ci, cj, when = i[merging], j[merging], time[merging]
    heavier = water.mass[ci] >= water.mass[cj]  # the blob keeps the heavier drop's row
    keep, gone = np.where(heavier, ci, cj), np.where(heavier, cj, ci)
    total, (velocity, position, start) = pairs.merge(
        water.mass[keep],
        water.mass[gone],
        (water.velocity[keep], water.velocity[gone]),
        (
            np.where(heavier[:, None], at_i[merging], at_j[merging]),
            np.where(heavier[:, None], at_j[merging], at_i[merging]),
        ),
        (paths.start[keep], paths.start[gone]),
    )
    speed = vec.norm(velocity)
    paths.braked[keep] += paths.braked[gone]
    for row in (keep, gone):
        paths.braked[keep] += np.maximum(vec.norm(water.velocity[row]) - speed, 0.0)
    water.parent_id[keep] = water.id[keep]
    water.id[keep] = state.take_ids(len(keep))
    water.mass[keep] = total
    water.radius[keep] = model.water_radius(total)
    water.velocity[keep] = velocity
    water.state[keep] = ParticleState.COALESCED
    paths.start[keep] = start
    paths.restart(keep, position, velocity, when, dt)
    paths.merged[gone] = True
    water.mass[gone] = 0.0
    log.merged += len(gone)
    return np.concatenate([bi, bj, keep, gone])
