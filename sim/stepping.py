"""One simulation step: ``step(model, state, dt, rng=..., neighbors=...) -> StepResult``, the
paper's mechanisms in order (the module is not named ``step``, so that ``sim.step`` is the function)."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from sim import contacts, emit, mist, motion, parallel, removal, shedding, splash, splashdown, waves, whitewater  # noqa: F401 (declare their statistics)
from sim.events import BubbleEvents, StepEvents
from sim.model import Model
from sim.paths import Paths
from sim.search import Neighbors
from sim.state import State
from sim.streams import Streams


@dataclass(frozen=True)
class StepResult:
    """The advanced ``state``, the step's ``events``, and the search cache to carry into the
    next step (``neighbors``)."""

    state: State
    events: StepEvents
    neighbors: Neighbors


def step(
    model: Model,
    state: State,
    dt: float,
    *,
    rng: Streams | np.random.Generator,
    neighbors: Neighbors | None = None,
) -> StepResult:
    """Advance ``state`` by ``dt`` seconds, in place, and return it with the step's events.

    The state is the step's to change: keep a copy (:meth:`State.copy`) if you need the one
    before (:class:`sim.Simulation` does that for you, and re-sorts rows, threads the search
    cache and picks the threads). ``neighbors`` is the pair search's cache and policy, carried
    from the last step's result (None: search afresh, on one thread); it saves work and never
    changes a result.

    The mechanisms of Howes & Forrest, in order:

    1. emitters launch new drops at moments inside the step;
    2. gravity, size-dependent drag and the density-shielded winds move the water, and the
       winds, the water, turbulence and buoyancy move the mist (which stays off solids;
       beside the contacts, on a second thread if the run has one), while the pair search
       localises where drops can meet;
    3. the water's contacts, in time order: fast pairs bounce and slow pairs coalesce; drops
       meeting solids reflect about a perturbed normal with a restitution set by the incidence
       angle, slide, split in two or are absorbed;
    4. water sheds mist: fast, striking, braking and splitting water;
    5. the splashdown (the paper's next step): drops that reached a pool enter it, fast ones
       splash, the pool's waves move on with their impulses, bubbles they trap rise into foam
       that floats on the waves;
    6. merged, absorbed and out-of-bounds water and expired or out-of-bounds mist are removed,
       the splashes' ejecta join the water, and the mist swells or contracts with age.

    Each mechanism draws from its own stream of ``rng`` (:class:`~sim.streams.Streams`; a
    single generator is split into streams each step), so a change to the contacts or the
    mist never moves the emitted water.
    """
    if not dt > 0:
        raise ValueError(f"dt must be > 0 s, got {dt}")
    streams = Streams.of(rng)
    if model.solids.movers:  # the moving solids' poses over the step
        model = dataclasses.replace(model, solids=model.solids.moving_at(state.time, dt))
    if model.solids.pools:  # the pools' surfaces as the step's contacts meet them
        model = dataclasses.replace(model, solids=model.solids.standing_as(splashdown.standing(model, state, dt)))
    water = state.water
    paths = Paths.of(water)
    # 1. Emission: new drops fly from their launch moments.
    counts = emit.launch(model, state, paths, dt, rng=streams.emission)
    # 2. Motion of water and mist; the pair search localises meanwhile.
    search = (neighbors or Neighbors()).begin(model.collision.enabled)
    flying = slice(0, paths.count)
    search.start(
        paths.launch_position,
        paths.launch_velocity,
        paths.launch,
        water.radius[flying],
        water.id[flying],
        model.gravity,
        dt,
    )
    motion.move_water(model, water, paths, state.time, dt)
    moving_mist = _move_mist(model, state, dt, streams.turbulence, search.threads)
    # 3. Contacts in time order: pairs bounce or coalesce, solids reflect, split or absorb.
    try:
        met = contacts.resolve(model, state, paths, search, dt, rng=streams.contacts)
    finally:  # nothing goes on moving the mist once the step is left
        moving_mist.wait()
    moving_mist.result()
    # 4. Mist from fast, striking, braking and splitting water.
    shed, shed_counts = shedding.shed_mist(model, state, paths, met, dt, rng=streams.shedding)
    # 5. The splashdown: entries, splashes, waves, bubbles and foam.
    down = splashdown.splashdown(model, state, met, dt, rng=streams.splashdown) if model.solids.pools else None
    # 6. Removal; the ejecta fly; the mist swells or contracts with age.
    removed_counts, removed_mass = removal.remove(model, state, paths)
    if down is not None:
        splashdown.add_ejecta(state, down.ejecta)
    mist.swell(model, state.mist)
    state.time += dt
    state.step_index += 1
    events = StepEvents(
        time=state.time,
        impacts=met.impacts,
        pairs=met.pairs,
        splits=met.splits,
        mist=shed,
        counts=counts | met.counts | shed_counts | removed_counts | (down.counts if down else {}),
        removed_mass=removed_mass,
        bubbles=down.bubbles if down else BubbleEvents.empty(),
    )
    return StepResult(state, events, search.kept())


def _move_mist(model: Model, state: State, dt: float, rng, threads: int) -> parallel.Beside:
    """Start the mist's motion (it reads the water as the motion left it): beside the water's
    contacts on a second thread if there are threads to spare and mist enough
    (:data:`sim.mist.BESIDE_PUFFS`) that its compiled passes, which release the GIL, outweigh
    its short numpy calls; else now, on this thread. The result is the same either way."""
    beside = threads if state.mist.count >= mist.BESIDE_PUFFS else 1
    position, velocity = state.water.live("position"), state.water.live("velocity")
    if beside > 1:  # the contacts change the water meanwhile
        position, velocity = position.copy(), velocity.copy()
    move = functools.partial(
        mist.move, model, state.mist, position, velocity, state.time, dt, state.step_index, rng=rng
    )
    return parallel.Beside(move, beside)
