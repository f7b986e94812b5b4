"""One pure simulation step: ``step(model, state, dt, rng=...) -> StepResult``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import contacts, emit, mist, motion, neighbors, removal, shedding
from sim.events import Overflow, StepEvents
from sim.model import Model
from sim.motion import Flight
from sim.state import State
from sim.streams import Streams

#: Steps between spatial re-sorts of the water rows (keeps neighbour searches cache-friendly).
SORT_INTERVAL = 16
#: Water fields every step rewrites for all its live drops (from the flights' start values).
FRESH = ("position", "velocity", "displacement")


@dataclass(frozen=True)
class StepResult:
    state: State
    events: StepEvents


def step(
    model: Model,
    state: State,
    dt: float,
    *,
    rng: Streams | np.random.Generator,
    threads: int = 1,
    donate: bool = False,
) -> StepResult:
    """Advance ``state`` by ``dt`` seconds. The input state is not modified, unless ``donate``
    is set: then the step advances that state in place and returns it as the result's state,
    for a caller that keeps no other reference to it (a run's loop). Donating saves a copy of
    every particle field, in time and in memory (at 100 000 drops about a quarter of the
    step's peak); the results are identical either way.

    The mechanisms of Howes & Forrest, in order:

    1. emitters launch new drops at moments inside the step;
    2. gravity, size-dependent drag and the density-shielded winds move the water, and the
       winds, the water, turbulence and buoyancy move the mist (which stays off solids);
    3. the water's contacts, in time order: fast pairs bounce and slow pairs coalesce; drops
       meeting solids reflect about a perturbed normal with a restitution set by the incidence
       angle, slide, split in two or are absorbed;
    4. water sheds mist: fast, striking, braking and splitting water;
    5. merged, absorbed and out-of-bounds water and expired or out-of-bounds mist are removed,
       and the mist swells or contracts with age.

    Each mechanism draws from its own stream of ``rng`` (:class:`~sim.streams.Streams`; a
    single generator is split into streams each step), so a change to the contacts or the
    mist never moves the emitted water. ``threads`` only decides how the work is spread;
    results are identical for any value.
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt}")
    streams = Streams.of(rng)
    out, flight = _begin(state, donate)
    overflow = np.zeros(len(Overflow), dtype=np.int64)
    # 1. Emission: new drops fly from their launch moments.
    emitted = emit.launch(model, out, flight, dt, overflow, rng=streams.emission)
    # 2. Motion of water and mist (the water's pair search runs beside it).
    search = neighbors.PairSearch(model.collision.enabled, threads=threads, listed=state.pair_list)
    water = out.water
    search.beside(
        lambda: _move(model, out, flight, dt, rng=streams.turbulence), flight, water.radius, water.id, model.gravity, dt
    )
    # 3. Contacts in time order: pairs bounce or coalesce, solids reflect, split or absorb.
    met = contacts.resolve(model, out, flight, search, dt, overflow, rng=streams.contacts)
    out.pair_list = search.kept()
    # 4. Mist from fast, striking, braking and splitting water.
    shed = shedding.shed_mist(model, out, met, dt, overflow, rng=streams.shedding)
    # 5. Removal; the mist swells or contracts with age.
    removed_count, removed_mass = removal.remove(model, out, met.paths)
    mist.swell(model, out.mist)
    out.time = state.time + dt
    out.step_index += 1
    events = StepEvents(
        time=out.time,
        impacts=met.impacts,
        pairs=met.pairs,
        splits=met.splits,
        mist=shed,
        removed_count=removed_count,
        removed_mass=removed_mass,
        merged_count=met.merged_count,
        overflow=overflow,
        emitted_count=emitted,
    )
    return StepResult(out, events)


def _move(model: Model, state: State, flight: Flight, dt: float, *, rng) -> None:
    motion.move_water(model, state.water, flight, state.time, dt)
    mist.move(model, state.mist, state.water, state.time, dt, rng=rng)


def _begin(state: State, donate: bool) -> tuple[State, Flight]:
    """The state to step (a copy of ``state``, or ``state`` itself if it is donated), and its
    water's flights starting where the drops are.

    Every :data:`SORT_INTERVAL` steps the rows are re-sorted spatially on the way. Positions,
    velocities and displacements are left to be written by the step (the motion writes the
    first two from the flights' start values)."""
    water = state.water
    n = water.count
    order = neighbors.morton_order(water.live("position")) if state.step_index % SORT_INTERVAL == 0 else None
    flight = Flight.empty(water.capacity)
    flight.start[:n] = water.position[:n] if order is None else water.position[order]
    flight.velocity[:n] = water.velocity[:n] if order is None else water.velocity[order]
    flight.begin[:n] = 0.0
    flight.count = flight.launched = n
    if donate:
        if order is not None:
            water.reorder(order, skip=FRESH)
        return state, flight
    return state.copy(water=water.copy(order, fresh=FRESH)), flight
