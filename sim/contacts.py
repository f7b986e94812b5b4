"""The step's contacts in time order: drops meet drops (:mod:`sim.pairs`: bounce, coalesce) and
solids (:mod:`sim.impacts`: impact, split, slide; :mod:`sim.absorption`), each at the moment it
happens.

After the motion every drop moves on a straight path over the step. Contacts are resolved in
rounds: each drop's earliest coming contact (with a solid or another drop) is found, every
contact that is the earliest for all the drops it involves is resolved at its moment, and the
drops it changes continue from there on new paths, which the next round tests again against
the solids and against the drops near them. So a drop reflected by a rock meets the drops it
flies into in the same step, a drop struck by another one reaches the rock at the right moment,
and a chain of slow drops merges into one blob: outcomes converge as the step shrinks (taking
one contact per drop per step, or pairs before solids, made bounce rates grow by a fifth at
every halving of dt in a splashing jet). After :data:`MAX_ROUNDS` rounds the remaining pair
contacts wait for the next step (counted) and the drops go on meeting solids alone, up to
:data:`MAX_SOLID_ROUNDS` rounds in all: a drop flung between two walls meets each of them as
often as its path does, and is slowed by every impact. Whatever contacts are left then stop
their drops at the surface (counted), so that nothing passes through a solid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import events, impacts, pairs, vec
from sim.events import ImpactEvents, PairEvents, SplitEvents
from sim.impacts import SolidHits, Struck
from sim.model import Model
from sim.pairs import Met, Touches
from sim.paths import Paths
from sim.search import StepSearch, unique_pairs
from sim.solids import CONTACT_GAP, first_hits
from sim.state import State

#: Rounds of contacts per step; a drop takes part in at most one contact per round.
MAX_ROUNDS = 16
#: Rounds in all, the last ones of solid contacts only (a drop rattling between two rocks).
MAX_SOLID_ROUNDS = 256

PAIRS_DEFERRED = events.count(
    "pairs_deferred", f"touching pairs left for the next step after {MAX_ROUNDS} contact rounds"
)
CONTACTS_CAPPED = events.count(
    "contacts_capped", f"drops stopped at a solid's surface: their contacts outnumbered {MAX_SOLID_ROUNDS} rounds"
)


@dataclass
class Contacts:
    """What the step's contacts did.

    Attributes:
        impacts, splits, pairs: the events, in the order they were resolved.
        impact_rows: (I,) water row of each impact (rows stay valid until the step's removal).
        split_rows: (S, 2) water rows of each split's two children.
        counts: the declared counts of impacts, splits and pairs.
        rounds: contact rounds used.
    """

    impacts: ImpactEvents
    splits: SplitEvents
    pairs: PairEvents
    impact_rows: np.ndarray
    split_rows: np.ndarray
    counts: dict[str, int]
    rounds: int


def _solid_hits(model: Model, paths: Paths, rows: np.ndarray, radius: np.ndarray) -> SolidHits:
    """The solid contacts of drops ``rows`` on their current paths (the part from ``begin``)."""
    rows = rows[paths.active(rows)]
    if model.solids.count == 0 or len(rows) == 0:
        return SolidHits.empty()
    begin = paths.begin[rows]
    segment_start = paths.at(rows, begin)
    hits = first_hits(model.solids, segment_start, paths.end[rows] - segment_start, radius[rows], span=(begin, 1.0))
    return _found(hits, rows, begin)


def _first_solid_hits(model: Model, paths: Paths, radius: np.ndarray) -> SolidHits:
    """The solid contacts of every drop on its path after the motion (its flight's chord)."""
    n = paths.count
    if model.solids.count == 0 or n == 0:
        return SolidHits.empty()
    start = paths.launch_position[:n]
    hits = first_hits(model.solids, start, paths.end[:n] - start, radius[:n], span=(paths.launch[:n], 1.0))
    return _found(hits, np.arange(n), paths.launch[:n])


def _found(hits, rows: np.ndarray, begin: np.ndarray) -> SolidHits:
    """From :func:`sim.solids.first_hits` of drops ``rows`` whose paths start at ``begin``."""
    found = begin[hits.rows]
    return SolidHits(rows[hits.rows], found + hits.fraction * (1.0 - found), hits.normal, hits.solid, hits.contact)


def _touches(candidates: np.ndarray, paths: Paths, radius: np.ndarray) -> Touches:
    if len(candidates) == 0:
        return Touches.empty()
    return pairs.first_touch(candidates, paths.origin, paths.end, paths.begin, radius)


def earliest(
    hit_rows: np.ndarray,
    hit_time: np.ndarray,
    pair_i: np.ndarray,
    pair_j: np.ndarray,
    pair_time: np.ndarray,
    ids: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Which coming contacts happen next: (H,) bool for the solid contacts of ``hit_rows`` at
    ``hit_time`` and (P,) bool for the pair contacts (``pair_i``, ``pair_j``) at ``pair_time``
    (step fractions; rows of the drops whose particle ids are ``ids``). A contact is taken if
    it is the earliest of every drop it involves; ties go to solid contacts first, then to the
    lower ids (a pair by its lower id, then its higher), never to the rows: so each drop takes
    part in at most one, the earliest of all is always taken, and where drops are stored
    changes nothing."""
    times = np.concatenate([hit_time, pair_time])
    order = np.argsort(times, kind="stable")
    ranked = times[order]
    tie = np.flatnonzero(ranked[1:] == ranked[:-1])
    if len(tie):  # equal times: solids first, then by the ids involved
        a, b = ids[pair_i], ids[pair_j]
        kind = np.r_[np.zeros(len(hit_time), np.int64), np.ones(len(pair_time), np.int64)]
        first = np.r_[ids[hit_rows], np.minimum(a, b)]
        second = np.r_[ids[hit_rows], np.maximum(a, b)]
        tied = np.zeros(len(times), dtype=bool)
        tied[tie] = tied[tie + 1] = True
        rows = order[tied]  # grouped by time, the groups in time order
        order[tied] = rows[np.lexsort((second[rows], first[rows], kind[rows], times[rows]))]
    rank = np.empty(len(times), dtype=np.int64)
    rank[order] = np.arange(len(times))
    hit_rank, pair_rank = rank[: len(hit_time)], rank[len(hit_time) :]
    best = np.full(len(ids), len(times), dtype=np.int64)
    np.minimum.at(best, hit_rows, hit_rank)
    np.minimum.at(best, pair_i, pair_rank)
    np.minimum.at(best, pair_j, pair_rank)
    return best[hit_rows] == hit_rank, (best[pair_i] == pair_rank) & (best[pair_j] == pair_rank)


class _Log:
    """The events of the step's rounds, in order."""

    def __init__(self) -> None:
        self.struck: list[Struck] = []
        self.met: list[Met] = []
        #: Per row, the solid its latest contact slid on (-1: none, or its latest contact was
        #: not a slide) and that surface's unit normal (valid where the solid is >= 0).
        self.slid_on = np.full(0, -1, dtype=np.int32)
        self.slid_normal = np.zeros((0, 3))

    def record(self, struck: Struck, met: Met | None = None) -> None:
        """Log a round's solid contacts and pair contacts (a row takes one contact a round)."""
        self.struck.append(struck)
        changed = struck.changed if met is None else np.concatenate([struck.changed, met.changed])
        if met is not None:
            self.met.append(met)
        if len(changed) == 0:
            return
        size = int(changed.max()) + 1
        if size > len(self.slid_on):  # rows new since (split children): grow
            grown = max(size, 2 * len(self.slid_on))
            self.slid_on = np.r_[self.slid_on, np.full(grown - len(self.slid_on), -1, np.int32)]
            self.slid_normal = np.r_[self.slid_normal, np.zeros((grown - len(self.slid_normal), 3))]
        self.slid_on[changed] = -1
        self.slid_on[struck.slid] = struck.slid_solid
        self.slid_normal[struck.slid] = struck.slid_normal

    def last_slides(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Of ``rows`` (K,): the indices of those whose last contact of the step was a slide,
        with that surface's unit normal (S, 3) and solid."""
        known = rows[rows < len(self.slid_on)]
        solid = np.full(len(rows), -1, dtype=np.int32)
        solid[: len(known)] = self.slid_on[known]  # rows ascending: the known ones come first
        last = np.flatnonzero(solid >= 0)
        return last, self.slid_normal[rows[last]], solid[last]

    def contacts(self, rounds: int, deferred: int, capped: int) -> Contacts:
        impact_events = ImpactEvents.concat([s.impacts for s in self.struck])
        split_events = SplitEvents.concat([s.splits for s in self.struck])
        pair_events = PairEvents.concat([m.pairs for m in self.met])
        counts = impacts.counts(impact_events, split_events, sum(s.refused for s in self.struck))
        counts |= pairs.counts(pair_events, sum(m.merged for m in self.met))
        counts |= {PAIRS_DEFERRED: deferred, CONTACTS_CAPPED: capped}
        return Contacts(
            impacts=impact_events,
            splits=split_events,
            pairs=pair_events,
            impact_rows=np.concatenate([np.zeros(0, np.intp), *(s.impact_rows for s in self.struck)]),
            split_rows=np.concatenate([np.zeros((0, 2), np.intp), *(s.split_rows for s in self.struck)]),
            counts=counts,
            rounds=rounds,
        )


def resolve(model: Model, state: State, paths: Paths, search: StepSearch, dt: float, *, rng) -> Contacts:
    """Resolve the water's contacts of the step in time order (in place on ``state.water``),
    from the paths the motion left (the flights' chords); ``search`` supplies the candidate
    pairs. A drop meets its first contact with its velocity of that moment, and after its last
    one gravity acts on it for the rest of the step (:func:`_fall_on`). Leaves every drop at
    its position at the end of the step and its displacement the vector from its flight's
    start."""
    water = state.water
    n = water.count
    radius = water.radius
    sheds = model.mist.enabled and model.mist.deceleration_per_speed > 0
    paths.after_motion(water, model.mist.deceleration_threshold if sheds else None, dt)
    log = _Log()
    hits = _first_solid_hits(model, paths, radius)
    found = search.candidates(
        paths.origin[:n], paths.end[:n] - paths.origin[:n], radius[:n], water.id[:n], water.parent_id[:n]
    )
    touches = _touches(found, paths, radius)
    moved = np.zeros(0, dtype=np.intp)  # rows whose paths are no longer the ones searched
    stopped = np.zeros(0, dtype=np.intp)
    rounds = deferred = capped = 0
    while len(hits.rows) or len(touches):
        if rounds == MAX_ROUNDS and len(touches):  # the pairs left wait for the next step
            deferred, touches = len(touches), Touches.empty()
        if rounds == MAX_SOLID_ROUNDS:  # no drop may pass through a solid meanwhile
            _arrive(paths, water, hits.rows, hits.time)
            final = impacts.strike(model, state, paths, hits, dt, rng=rng, round=rounds, final=True)
            capped, stopped = len(hits.rows), np.concatenate([hits.rows, final.split_rows.ravel()])
            log.record(final)
            break
        # The contacts that come first for every drop they involve happen now ...
        take_hit, take_pair = earliest(
            hits.rows, hits.time, touches.i, touches.j, touches.time, water.id[: water.count]
        )
        struck_now, meeting = hits.take(take_hit), touches.take(take_pair)
        _arrive(paths, water, struck_now.rows, struck_now.time)
        _arrive(paths, water, meeting.i, meeting.time)
        _arrive(paths, water, meeting.j, meeting.time)
        struck = impacts.strike(model, state, paths, struck_now, dt, rng=rng, round=rounds)
        met = pairs.meet(model, state, paths, meeting, dt, rng=rng, round=rounds)
        rounds += 1
        log.record(struck, met)
        # ... and the drops they sent on new paths are tested again, against solids and drops.
        is_changed = np.zeros(water.count, dtype=bool)  # a mask, not isin: one gather per test
        is_changed[struck.changed] = True
        is_changed[met.changed] = True
        changed = np.flatnonzero(is_changed)
        paths.moved[changed] = True
        moved = np.flatnonzero(paths.moved[: water.count])  # every row a contact changed this step
        kept = ~take_hit & ~is_changed[hits.rows]
        hits = hits.take(kept).join(_solid_hits(model, paths, changed, radius))
        if rounds < MAX_ROUNDS:
            kept = ~take_pair & ~is_changed[touches.i] & ~is_changed[touches.j]
            kept &= ~paths.absorbed[touches.i] & ~paths.absorbed[touches.j]  # a drop taken meets no other
            fresh = _candidates_near(search, paths, radius, changed[paths.active(changed)], moved, is_changed)
            touches = touches.take(kept).join(_touches(fresh, paths, radius))
    _fall_on(model, water, paths, log, np.setdiff1d(moved, stopped), dt)
    count = water.count
    water.displacement[:count] = water.position[:count] - paths.start[:count]
    return log.contacts(rounds, deferred, capped)


def _arrive(paths: Paths, water, rows: np.ndarray, time: np.ndarray) -> None:
    """Drops ``rows`` meet a contact at step fractions ``time`` (K,): those still on their
    flight (not ``paths.moved``) meet it with their velocity of that moment, between the
    flight's start and end velocities in proportion to the time flown (exact under gravity),
    not with the velocity the whole step would have given them."""
    flying = ~paths.moved[rows]
    rows, time = rows[flying], time[flying]
    if len(rows) == 0:
        return
    launch = paths.launch[rows]
    flown = np.clip((time - launch) / np.maximum(1.0 - launch, 1e-300), 0.0, 1.0)
    start = paths.launch_velocity[rows]
    water.velocity[rows] = start + flown[:, None] * (water.velocity[rows] - start)


def _fall_on(model: Model, water, paths: Paths, log: _Log, rows: np.ndarray, dt: float) -> None:
    """Gravity over the rest of the step for the drops ``rows`` whose paths a contact changed:
    a drop leaving its last contact at fraction t moved straight on from there (the contacts
    are found on straight paths), so it gains g (1 - t) dt of velocity and falls
    g ((1 - t) dt)^2 / 2 further, swept against the solids (it stops at a surface it would
    reach; the next step answers the contact). A drop whose last contact was a slide rests on
    that surface: the surface takes the part of gravity into it, with Coulomb friction, as in
    :func:`sim.impacts.slide` (relative to the surface's velocity if it moves), and it moves only
    along it."""
    rows = rows[~paths.merged[rows] & ~paths.absorbed[rows]]
    if len(rows) == 0 or not np.any(model.gravity):
        return
    rest = (1.0 - paths.begin[rows]) * dt
    velocity = water.velocity[rows] + rest[:, None] * model.gravity
    fall = (0.5 * rest * rest)[:, None] * model.gravity
    last, normal, solid = log.last_slides(rows)
    if len(last):
        n = normal
        # On a moving surface the slide is relative to it (a sliding slab drags its water along).
        carried = model.solids.surface_velocity(solid, water.position[rows[last]], np.ones(len(last)))
        if carried is None:
            velocity[last] = impacts.slide(velocity[last], n, model.materials.friction[solid])
        else:
            velocity[last] = impacts.slide(velocity[last] - carried, n, model.materials.friction[solid]) + carried
        fall[last] -= np.minimum(vec.dot(fall[last], n), 0.0)[:, None] * n
    end = water.position[rows]
    solids = model.solids
    hits = first_hits(solids, end, fall, water.radius[rows], span=(1.0, 1.0)) if solids.count else None
    moved_to = end + fall
    if hits is not None and len(hits.rows):
        moved_to[hits.rows] = hits.contact + CONTACT_GAP * hits.normal
    water.position[rows] = moved_to
    water.velocity[rows] = velocity


def _candidates_near(
    search: StepSearch, paths: Paths, radius: np.ndarray, changed: np.ndarray, moved: np.ndarray, is_changed
) -> np.ndarray:
    """(P, 2) candidate pairs of drops on new paths (``changed``; ``is_changed`` (N,) bool
    marks the round's changed rows) with any other drop: the searched drops near them whose
    paths are still the searched ones, and the ``moved`` drops (whose paths changed in this
    step, split children among them)."""
    if len(changed) == 0 or not search.enabled:
        return np.zeros((0, 2), dtype=np.intp)
    centre, reach = search.frame(*paths.lines(changed), radius[changed])
    near = search.near(centre, reach)
    mine, other = changed[near[:, 0]], near[:, 1]
    keep = ~paths.moved[other] & paths.active(other)
    found = [np.column_stack([mine[keep], other[keep]])]
    moving = moved[paths.active(moved)]
    if len(moving) > 1:
        centre, reach = search.frame(*paths.lines(moving), radius[moving])
        among = moving[search.among(centre, reach)]
        found.append(among[is_changed[among[:, 0]] | is_changed[among[:, 1]]])
    return unique_pairs(np.concatenate(found))
