"""The splashdown: what happens where the water meets a pool, in order.

Drops that reached a pool's surface during the step's contacts enter it (:mod:`sim.splash`):
fast ones splash and throw secondary drops; the pool takes the rest of each drop's mass and
momentum, and its waves move on exactly over the step with the entries' impulses at their
moments (:mod:`sim.waves`); the ejecta leave from where the surface then stands (the surface
the next step's contacts meet); the bubbles and foam already there rise and float on the
surface as it stood during the step, and the entries trap new bubbles (:mod:`sim.whitewater`).
The ejecta join the water after the step's removal (:func:`add_ejecta`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import splash, vec, waves, whitewater
from sim.events import BubbleEvents
from sim.solids import CONTACT_GAP, first_hits
from sim.solids.pool import Standing
from sim.splash import Ejecta
from sim.state import ParticleState, State
from sim.streams import Keyed


@dataclass(frozen=True)
class Splashdown:
    """The step's splashdown: the ``ejecta`` to add after the removal, the ``bubbles`` born
    and the declared ``counts``."""

    ejecta: Ejecta
    bubbles: BubbleEvents
    counts: dict[str, int]


def standing(model, state: State, dt: float) -> tuple:
    """The pools' surfaces as a step of ``dt`` meets them (:class:`sim.solids.pool.Standing`)."""
    pools = zip(model.solids.pools, state.pools)
    return tuple(Standing.of(basin, surface, dt, state.time) for basin, surface in pools)


def splashdown(model, state: State, contacts, dt: float, *, rng: Keyed) -> Splashdown:
    """The step's splashdown, in place (see the module's docstring); ``model.solids.standing``
    holds the surfaces the step's contacts met."""
    pools, stand = model.solids.pools, model.solids.standing
    flows = tuple(waves.surface_flow(b, s) for b, s in zip(pools, state.pools))
    entries = splash.entries(model, state, contacts, dt)
    splashes, k_number = splash.splashing(model, entries)
    water = state.water
    ejecta, counts = splash.crown(
        model, entries, splashes, k_number, state.step_index, water.capacity - water.count, rng=rng
    )
    # The pool takes what the ejecta do not: mass, momentum and kinetic energy.
    lost_mass = np.bincount(ejecta.entry, weights=ejecta.mass, minlength=len(entries))
    lost_momentum = np.stack(
        [
            np.bincount(ejecta.entry, weights=ejecta.mass * ejecta.velocity[:, a], minlength=len(entries))
            for a in range(3)
        ],
        axis=1,
    ).reshape(len(entries), 3)
    lost_energy = np.bincount(
        ejecta.entry, weights=0.5 * ejecta.mass * vec.dot(ejecta.velocity, ejecta.velocity), minlength=len(entries)
    )
    mass = entries.mass - lost_mass
    momentum = entries.mass[:, None] * entries.velocity - lost_momentum
    brought = 0.5 * entries.mass * vec.dot(entries.velocity, entries.velocity) - lost_energy
    water.mass[entries.rows] = mass  # the absorbed drop leaves with what the pool took
    fly(model, ejecta, (1.0 - entries.moment[ejecta.entry]) * dt)
    capped = 0
    for k, (basin, surface) in enumerate(zip(pools, state.pools)):
        waves.propagate(basin, surface, dt)
        mine = entries.pool == k
        velocity = momentum[mine] / np.maximum(mass[mine], 1e-300)[:, None]
        surface_point = entries.position[mine] - entries.radius[mine][:, None] * entries.normal[mine]
        capped += waves.take(
            basin, surface, surface_point, velocity, mass[mine], entries.moment[mine], dt, float(brought[mine].sum())
        )
        surface.energy = waves.energy(basin, surface)
        thrown = mine[ejecta.entry] if len(ejecta.mass) else np.zeros(0, dtype=bool)
        if thrown.any():  # the ejecta stay above the surface as the next step meets it
            eta = Standing.of(basin, surface, dt, state.time + dt).eta
            at = ejecta.position[thrown]
            above = basin.level + waves.sample(basin, eta, at[:, 0], at[:, 1]) + ejecta.radius[thrown] + CONTACT_GAP
            at[:, 2] = np.maximum(at[:, 2], above)
            ejecta.position[thrown] = at
    counts |= whitewater.rise(model, state, stand, flows, dt, rng=rng)
    bubbles, born = whitewater.entrain(model, state, entries, splashes, dt, rng=rng)
    counts |= born
    counts |= {waves.POOL_ENTRIES: len(entries), waves.POOL_ENERGY_CAPPED: capped}
    return Splashdown(ejecta, bubbles, counts)


def fly(model, ejecta: Ejecta, rest: np.ndarray) -> None:
    """The ejecta leave at their splash's moment: they fly the ``rest`` (E,) s of the step
    under gravity, in place (drag acts from the next step; a solid in the way stops them at
    its surface)."""
    if len(rest) == 0:
        return
    path = ejecta.velocity * rest[:, None] + 0.5 * (rest * rest)[:, None] * model.gravity
    moved = ejecta.position + path
    solids = model.solids.standing_as(())  # the pools' surfaces: see splashdown()
    hits = first_hits(solids, ejecta.position, path, ejecta.radius)
    if len(hits.rows):
        moved[hits.rows] = hits.contact + CONTACT_GAP * hits.normal
    ejecta.position[:] = moved
    ejecta.velocity[:] = ejecta.velocity + rest[:, None] * model.gravity


def add_ejecta(state: State, ejecta: Ejecta) -> None:
    """Append the ejecta to the water, in place (their mass came from drops the pool took:
    it is not emitted mass)."""
    water = state.water
    k = len(ejecta.mass)
    if k == 0:
        return
    rows = slice(water.count, water.count + k)
    water.position[rows] = ejecta.position
    water.velocity[rows] = ejecta.velocity
    water.displacement[rows] = 0.0
    water.radius[rows] = ejecta.radius
    water.mass[rows] = ejecta.mass
    water.age[rows] = 0.0
    water.state[rows] = ParticleState.SPLIT
    water.id[rows] = state.take_ids(k)
    water.parent_id[rows] = ejecta.parent_id
    water.count += k
