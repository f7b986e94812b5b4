"""One pure simulation step: ``step(model, state, dt, rng=...) -> StepResult``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import contacts, emit, forces, mist, neighbors, parallel, vec
from sim.events import (
    ImpactEvents,
    ImpactOutcome,
    MistCause,
    MistEvents,
    Overflow,
    PairEvents,
    PairOutcome,
    SplitEvents,
    StepEvents,
)
from sim.model import Model
from sim.solids import CONTACT_GAP, first_hits, reflect
from sim.state import Particles, ParticleState, Removal, State

#: Solid contacts resolved per particle per step; the last one stops the particle at contact.
MAX_SOLID_CONTACTS = 3
#: Steps between spatial re-sorts of the water rows (keeps neighbour searches cache-friendly).
SORT_INTERVAL = 16


@dataclass(frozen=True)
class StepResult:
    state: State
    events: StepEvents


@dataclass
class _Scratch:
    """Per-row working arrays for one step, sized to the water capacity."""

    start: np.ndarray  # (C, 3) m, position at the start of the step (for the drawn vector)
    merged: np.ndarray  # (C,) bool, vanished into a coalesced blob
    absorbed: np.ndarray  # (C,) bool, absorbed by a pool
    struck: np.ndarray  # (C,) bool, touched a solid this step

    @classmethod
    def for_capacity(cls, capacity: int) -> _Scratch:
        return cls(
            vec.empty_rows(capacity), np.zeros(capacity, bool), np.zeros(capacity, bool), np.zeros(capacity, bool)
        )


def step(model: Model, state: State, dt: float, *, rng: np.random.Generator) -> StepResult:
    """Advance ``state`` by ``dt`` seconds; the input state is not modified.

    Order: winds and drag move water and mist; water-water contacts bounce or coalesce; swept
    solid contacts reflect, split or absorb; water sheds mist; emitters release new drops;
    particles leaving the bounds, expired mist and absorbed water are removed.
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt}")
    # Every few steps the rows are re-sorted spatially on the way. The motion rewrites positions
    # and velocities from their start values, and displacements are rewritten at the end.
    if state.step_index % SORT_INTERVAL == 0:
        water = state.water.copy(neighbors.morton_order(state.water.live("position")), fresh=("displacement",))
        begin = water  # the start values, in the new row order
    else:
        water = state.water.copy(fresh=("position", "velocity", "displacement"))
        begin = state.water
    out = state.copy(water=water)
    t0 = out.time
    overflow = np.zeros(len(Overflow), dtype=np.int64)
    scratch = _Scratch.for_capacity(water.capacity)
    n = water.count
    scratch.start[:n] = begin.position[:n]
    start, start_velocity = scratch.start[:n], begin.velocity[:n]
    start_speed = vec.norm(start_velocity)

    def move() -> None:
        _move_water(model, water, start, start_velocity, t0, dt)
        _move_mist(model, out.mist, water, t0, dt, rng=rng)

    if model.collision.enabled and neighbors.in_slabs(n):
        # A large pair search runs on predicted paths beside the motion (tree work releases the GIL).
        search = contacts.PairSearch.predict(start, start_velocity, water.radius[:n], model.gravity, dt)
        found = parallel.run_all([move, *search.tasks])[1:]
    else:  # a small one (or any, on one thread) runs after it: a thread would cost more than it saves
        search = None
        move()
    path = water.position[:n] - start
    if search is not None:
        pairs = search.touching(found, path)
    elif model.collision.enabled:
        pairs = contacts.touching_pairs(start, path, water.radius[:n])
    else:
        pairs = np.zeros((0, 2), dtype=np.intp)
    pair_events, merged_count = _resolve_pairs(model, out, scratch, pairs, path, t0, dt, rng=rng)
    impacts, splits, impact_rows, split_rows = _resolve_solids(model, out, scratch, t0, dt, overflow, rng=rng)
    mist_events = _shed_mist(
        model, out, scratch, n, start_speed, impacts, impact_rows, split_rows, dt, overflow, rng=rng
    )
    water.displacement[: water.count] = water.position[: water.count] - scratch.start[: water.count]
    emitted = _emit(model, out, t0, dt, overflow, rng=rng)
    removed_count, removed_mass = _remove(model, out, scratch, emitted)
    out.mist.radius[: out.mist.count] = mist.swell_radius(model, out.mist)
    out.time = t0 + dt
    out.step_index += 1
    events = StepEvents(
        time=out.time,
        impacts=impacts,
        pairs=pair_events,
        splits=splits,
        mist=mist_events,
        removed_count=removed_count,
        removed_mass=removed_mass,
        merged_count=merged_count,
        overflow=overflow,
        emitted_count=emitted,
    )
    return StepResult(out, events)


def _move_water(
    model: Model, water: Particles, start: np.ndarray, start_velocity: np.ndarray, time: float, dt: float
) -> None:
    """Gravity, drag and the shielded winds, integrated exactly for frozen drag, from the
    ``start`` positions (count, 3) m and velocities m/s into the water's (which they may be)."""
    n = water.count
    if n == 0:
        return
    position, velocity = water.live("position"), water.live("velocity")
    radius, mass = water.live("radius"), water.live("mass")
    if model.winds:
        air = forces.air_velocity(model.winds, start, time, shielded=True)
    else:
        air = np.zeros_like(start)

    def move(rows: slice) -> None:
        if model.physics.drag:
            rate = forces.drag_rate(radius[rows], mass[rows], start_velocity[rows] - air[rows], model.physics)
        else:
            rate = np.zeros(len(radius[rows]))
        position[rows], velocity[rows] = forces.integrate(
            start[rows], start_velocity[rows], air[rows], rate, model.gravity, dt
        )

    vec.blockwise(n, move)
    water.age[:n] += dt


def _resolve_pairs(
    model: Model, state: State, scratch: _Scratch, pairs: np.ndarray, path: np.ndarray, t0: float, dt: float, *, rng
) -> tuple[PairEvents, int]:
    """Water-water contacts of the touching ``pairs`` (P, 2) along the straight paths
    start -> start + ``path`` (in place)."""
    water = state.water
    n = water.count
    if len(pairs) == 0:
        return PairEvents.empty(), 0
    start = scratch.start[:n]
    found = contacts.find_contacts(
        pairs, start, path, water.velocity[:n], water.radius[:n], model.collision, model.physics, rng=rng
    )
    if len(found.i) == 0:
        return PairEvents.empty(), 0
    coalescing = found.outcome == PairOutcome.COALESCE
    grouped = np.zeros(n, dtype=bool)
    if coalescing.any():
        members, group = contacts.coalescence_groups(found.i[coalescing], found.j[coalescing])
        grouped[members] = True
    chosen = contacts.bounce_matching(found, ~coalescing & ~grouped[found.i] & ~grouped[found.j], n)
    recorded = np.sort(np.concatenate([chosen, np.flatnonzero(coalescing)]))
    touch_i = start[found.i[recorded]] + found.fraction[recorded, None] * path[found.i[recorded]]
    touch_j = start[found.j[recorded]] + found.fraction[recorded, None] * path[found.j[recorded]]
    events = PairEvents(
        id_a=water.id[found.i[recorded]].copy(),
        id_b=water.id[found.j[recorded]].copy(),
        time=t0 + found.fraction[recorded] * dt,
        position=0.5 * (touch_i + touch_j),
        relative_speed=found.relative_speed[recorded],
        outcome=found.outcome[recorded],
    )
    if len(chosen):
        contacts.apply_bounces(water.velocity, water.mass, found, chosen, model.collision.restitution)
        rows = np.concatenate([found.i[chosen], found.j[chosen]])
        fraction = np.concatenate([found.fraction[chosen], found.fraction[chosen]])[:, None]
        water.position[rows] = start[rows] + fraction * path[rows] + (1.0 - fraction) * dt * water.velocity[rows]
    merged_count = 0
    if coalescing.any():
        merged_count = _merge(model, state, scratch, members, group)
    return events, merged_count


def _merge(model: Model, state: State, scratch: _Scratch, members: np.ndarray, group: np.ndarray) -> int:
    """Replace each group by one blob: mass and momentum summed, centre of mass kept, radius
    from the total volume. The heaviest member's row holds the blob; the rest are merged."""
    water = state.water
    groups = int(group.max()) + 1
    mass = water.mass[members]
    total = np.bincount(group, weights=mass, minlength=groups)

    def weighted_mean(values: np.ndarray) -> np.ndarray:
        return (
            np.stack([np.bincount(group, weights=mass * values[:, k], minlength=groups) for k in range(3)], 1)
            / total[:, None]
        )

    velocity = weighted_mean(water.velocity[members])
    position = weighted_mean(water.position[members])
    start = weighted_mean(scratch.start[members])
    order = np.lexsort((members, -mass, group))
    heads = order[np.r_[True, group[order][1:] != group[order][:-1]]]
    keep = members[heads]
    blob = group[heads]
    water.parent_id[keep] = water.id[keep]
    water.id[keep] = state.take_ids(len(keep))
    water.mass[keep] = total[blob]
    water.radius[keep] = model.water_radius(total[blob])
    water.velocity[keep] = velocity[blob]
    water.position[keep] = position[blob]
    scratch.start[keep] = start[blob]
    water.state[keep] = ParticleState.COALESCED
    gone = np.setdiff1d(members, keep, assume_unique=True)
    scratch.merged[gone] = True
    water.mass[gone] = 0.0
    return len(gone)


def _resolve_solids(model: Model, state: State, scratch: _Scratch, t0: float, dt: float, overflow, *, rng):
    """Swept solid contacts along start -> position: reflect, split or absorb (in place).

    Up to :data:`MAX_SOLID_CONTACTS` contacts per particle; after the last one the particle
    stays at the contact point, so nothing passes through a solid.

    Returns impacts, splits, and the water rows of each impact and of each split's children.
    """
    water = state.water
    solids = model.solids
    n = water.count
    if solids.count == 0 or n == 0:
        return ImpactEvents.empty(), SplitEvents.empty(), np.zeros(0, np.intp), np.zeros((0, 2), np.intp)
    capacity = water.capacity
    segment_start = vec.empty_rows(capacity)
    segment_start[:n] = scratch.start[:n]
    path = vec.empty_rows(capacity)
    path[:n] = water.position[:n] - scratch.start[:n]
    remaining = np.empty(capacity)  # untouched pages cost nothing: capacities can be huge
    remaining[:n] = 1.0
    active = np.zeros(capacity, dtype=bool)
    active[:n] = ~scratch.merged[:n]
    materials = solids.materials
    impact_parts, split_parts, impact_rows, split_rows = [], [], [], []
    for contact_index in range(MAX_SOLID_CONTACTS):
        count = water.count
        hits = first_hits(solids, segment_start[:count], path[:count], water.radius[:count], active[:count])
        rows = hits.rows
        if len(rows) == 0:
            break
        fraction, solid, normal, contact = hits.fraction, hits.solid, hits.normal, hits.contact
        incoming = water.velocity[rows]
        speed = vec.norm(incoming)
        elapsed = (1.0 - remaining[rows]) + fraction * remaining[rows]
        outgoing, angle = reflect(incoming, normal, solid, materials, rng=rng)
        absorb = materials.absorb[solid]
        approach = -vec.dot(incoming, normal)
        sliding = ~absorb & (approach < materials.slide_speed[solid])
        outgoing[sliding] = incoming[sliding] + np.maximum(approach[sliding], 0.0)[:, None] * normal[sliding]
        split = ~absorb & ~sliding & (speed > materials.split_speed[solid])
        split &= water.radius[rows] > materials.split_min_radius[solid]
        split_at = np.flatnonzero(split)
        room = capacity - count
        if len(split_at) > room:
            overflow[Overflow.SPLIT] += len(split_at) - room
            split[split_at[room:]] = False
            split_at = split_at[:room]
        outcome = np.where(absorb, ImpactOutcome.ABSORB, np.where(split, ImpactOutcome.SPLIT, ImpactOutcome.REFLECT))
        hit = ~sliding
        impact_parts.append(
            ImpactEvents(
                particle_id=water.id[rows[hit]],
                time=t0 + elapsed[hit] * dt,
                position=contact[hit],
                normal=normal[hit],
                speed=speed[hit],
                angle=angle[hit],
                mass=water.mass[rows[hit]],
                radius=water.radius[rows[hit]],
                solid=solid[hit].astype(np.int32),
                outcome=outcome[hit].astype(np.uint8),
            )
        )
        impact_rows.append(rows[hit])
        scratch.struck[rows[hit]] = True
        left = remaining[rows] * (1.0 - fraction)
        if contact_index == MAX_SOLID_CONTACTS - 1:
            left[:] = 0.0
        resting = contact + CONTACT_GAP * normal
        water.velocity[rows] = outgoing
        water.state[rows[hit & ~absorb]] = ParticleState.STRUCK
        water.position[rows] = resting
        segment_start[rows] = resting
        path[rows] = outgoing * (left * dt)[:, None]
        remaining[rows] = left
        active[:count] = False
        active[rows] = ~absorb & (left > 0)
        absorbed_rows = rows[absorb]
        scratch.absorbed[absorbed_rows] = True
        if len(split_at):
            children, part = _split(
                model,
                state,
                scratch,
                rows[split_at],
                solid[split_at],
                incoming[split_at],
                normal[split_at],
                resting[split_at],
                t0 + elapsed[split_at] * dt,
                rng=rng,
            )
            split_parts.append(part)
            split_rows.append(children)
            every = children.ravel()
            segment_start[every] = water.position[every]
            path[every] = water.velocity[every] * (np.repeat(left[split_at], 2) * dt)[:, None]
            remaining[every] = np.repeat(left[split_at], 2)
            active[every] = np.repeat(left[split_at] > 0, 2)
            scratch.struck[every] = True
        moving = np.flatnonzero(active[: water.count])
        water.position[moving] = segment_start[moving] + path[moving]
    impacts = ImpactEvents.concat(impact_parts)
    splits = SplitEvents.concat(split_parts)
    rows_hit = np.concatenate(impact_rows) if impact_rows else np.zeros(0, np.intp)
    rows_split = np.concatenate(split_rows) if split_rows else np.zeros((0, 2), np.intp)
    return impacts, splits, rows_hit, rows_split


def _split(model: Model, state: State, scratch: _Scratch, rows, solid, incoming, normal, resting, time, *, rng):
    """Split each drop at ``rows`` into two halves of equal mass, in place.

    The children leave with the rebound velocity +- delta t, t a random unit tangent, where
    |delta| = min(split_spread |v_out|, sqrt(|v_in|^2 - |v_out|^2)) so that kinetic energy does
    not rise; momentum is conserved exactly. Returns child rows (K, 2) and the split events.
    """
    water = state.water
    k = len(rows)
    first = water.count
    new_rows = np.arange(first, first + k)
    water.count += k
    rebound = water.velocity[rows]
    spare = np.sqrt(
        np.maximum(np.einsum("ij,ij->i", incoming, incoming) - np.einsum("ij,ij->i", rebound, rebound), 0.0)
    )
    tangent = np.cross(normal, rng.standard_normal((k, 3)))
    tangent = vec.unit(tangent)
    split_spread = model.solids.materials.split_spread[solid]
    delta = np.minimum(split_spread * vec.norm(rebound), spare)[:, None] * tangent
    parent_id = water.id[rows].copy()
    parent_mass = water.mass[rows].copy()
    half = 0.5 * parent_mass
    child_radius = model.water_radius(half)
    for name in Particles.FIELDS:
        array = getattr(water, name)
        array[new_rows] = array[rows]
    scratch.start[new_rows] = scratch.start[rows]
    scratch.merged[new_rows] = False
    scratch.absorbed[new_rows] = False
    water.mass[rows] = half
    water.mass[new_rows] = parent_mass - half
    water.radius[rows] = child_radius
    water.radius[new_rows] = model.water_radius(parent_mass - half)
    water.velocity[rows] = rebound + delta
    water.velocity[new_rows] = rebound - delta
    water.position[rows] = resting + child_radius[:, None] * tangent
    water.position[new_rows] = resting - child_radius[:, None] * tangent
    water.state[rows] = ParticleState.SPLIT
    water.state[new_rows] = ParticleState.SPLIT
    water.parent_id[rows] = parent_id
    water.parent_id[new_rows] = parent_id
    water.id[rows] = state.take_ids(k)
    water.id[new_rows] = state.take_ids(k)
    children = np.stack([rows, new_rows], axis=1)
    events = SplitEvents(
        parent_id=parent_id,
        child_id=np.stack([water.id[rows], water.id[new_rows]], axis=1),
        time=time,
        position=resting,
        speed=vec.norm(incoming),
        mass=parent_mass,
    )
    return children, events


def _move_mist(model: Model, puffs: Particles, water: Particles, t0: float, dt: float, *, rng) -> None:
    """Winds, entrainment by ``water``, turbulence and drag move the mist; puffs reaching a
    solid stay at its surface (in place)."""
    mist.advance(model, puffs, water, t0, dt, rng=rng)
    _hold_mist(model, puffs)


def _hold_mist(model: Model, puffs: Particles) -> None:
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


def _shed_mist(
    model, state, scratch, n_start, start_speed, impacts, impact_rows, split_rows, dt, overflow, *, rng
) -> MistEvents:
    """Mist from the four causes, in a fixed order (speed, impact, deceleration, split)."""
    spec = model.mist
    water = state.water
    if not spec.enabled or water.count == 0:
        return MistEvents.empty()
    count = water.count
    alive = ~(scratch.merged[:count])
    speed = vec.norm(water.velocity[:count])
    parents, causes, away = [], [], []

    def request(rows: np.ndarray, repeat: int, cause: MistCause, normal: np.ndarray | None = None) -> None:
        if repeat > 0 and len(rows):
            parents.append(np.repeat(rows, repeat))
            causes.append(np.full(len(rows) * repeat, cause, dtype=np.uint8))
            away.append(np.zeros((len(rows) * repeat, 3)) if normal is None else np.repeat(normal, repeat, axis=0))

    if spec.speed_rate > 0:
        fast = np.flatnonzero(alive & ~scratch.absorbed[:count] & (speed > spec.speed_threshold))
        chance = -np.expm1(-spec.speed_rate * dt)
        request(fast[rng.random(len(fast)) < chance], 1, MistCause.SPEED)
    loud = impacts.speed > spec.impact_speed
    request(impact_rows[loud], spec.impact_count, MistCause.IMPACT, impacts.normal[loud])
    previous = np.arange(n_start)
    steady = alive[:n_start] & ~scratch.struck[:n_start]
    braking = (start_speed - speed[:n_start]) / dt > spec.deceleration_threshold
    request(previous[steady & braking], spec.deceleration_count, MistCause.DECELERATION)
    # Splits are listed in the order of the impacts that caused them.
    request(split_rows[:, 0], spec.split_count, MistCause.SPLIT, impacts.normal[impacts.outcome == ImpactOutcome.SPLIT])
    if not parents:
        return MistEvents.empty()
    return mist.shed(
        model, state, np.concatenate(parents), np.concatenate(causes), np.concatenate(away), overflow, rng=rng
    )


def _emit(model: Model, state: State, t0: float, dt: float, overflow, *, rng) -> int:
    """Release the drops owed by each emitter over the step, placed where they are at its end
    (launched at a uniformly random moment inside the step; drag neglected for that fraction)."""
    water = state.water
    counts, state.emitter_carry, windows = emit.emission_counts(model.emitters, state.emitter_carry, t0, dt)
    emitted = 0
    t1 = t0 + dt
    for emitter, count, (begin, end) in zip(model.emitters, counts, windows):
        room = water.capacity - water.count
        if count > room:
            overflow[Overflow.EMISSION] += count - room
            count = room
        if count <= 0:
            continue
        launch_position, launch_velocity = emitter.sample(count, rng=rng)
        radius = emit.sample_radius(emitter.drops, count, rng=rng)
        flight = t1 - (begin + (end - begin) * rng.random(count))
        travel = launch_velocity * flight[:, None] + 0.5 * model.gravity * (flight**2)[:, None]
        rows = slice(water.count, water.count + count)
        water.position[rows] = launch_position + travel
        water.velocity[rows] = launch_velocity + model.gravity * flight[:, None]
        water.displacement[rows] = travel
        water.radius[rows] = radius
        water.mass[rows] = model.water_mass(radius)
        water.age[rows] = flight
        water.state[rows] = ParticleState.FRESH
        water.id[rows] = state.take_ids(count)
        water.parent_id[rows] = -1
        water.count += count
        state.emitted_mass += float(water.mass[rows].sum())
        emitted += count
    return emitted


def _outside(model: Model, position: np.ndarray) -> np.ndarray:
    return vec.outside_box(position, model.bounds_min, model.bounds_max)


def _remove(model: Model, state: State, scratch: _Scratch, emitted: int):
    """Drop merged, absorbed and out-of-bounds water, and expired and out-of-bounds mist;
    returns the count and mass removed by :class:`Removal` cause."""
    counts = np.zeros(len(Removal), dtype=np.int64)
    masses = np.zeros(len(Removal))
    water = state.water
    total = water.count
    tested = total - emitted  # new drops come from the emitters and are not yet tested
    merged = np.zeros(total, dtype=bool)
    merged[:tested] = scratch.merged[:tested]
    absorbed = np.zeros(total, dtype=bool)
    absorbed[:tested] = scratch.absorbed[:tested]
    outside = _outside(model, water.position[:total]) & ~merged & ~absorbed
    for cause, mask in ((Removal.ABSORBED, absorbed), (Removal.BOUNDS, outside)):
        counts[cause] += np.count_nonzero(mask)
        masses[cause] += water.mass[:total][mask].sum()
    water.remove(merged | absorbed | outside)
    mist_particles = state.mist
    m = mist_particles.count
    expired = mist_particles.age[:m] >= model.mist.lifetime
    gone = _outside(model, mist_particles.position[:m]) & ~expired
    for cause, mask in ((Removal.EXPIRED, expired), (Removal.BOUNDS, gone)):
        counts[cause] += np.count_nonzero(mask)
        masses[cause] += mist_particles.mass[:m][mask].sum()
    mist_particles.remove(expired | gone)
    state.removed_mass += masses
    return counts, masses
