"""Particle-particle contacts (Howes & Forrest): fast pairs bounce, slow pairs coalesce.

Kinematics on straight paths x(t) = origin + t (end - origin) over a fraction t of the step,
each valid from its own ``begin`` (a drop that bounced at t = 0.4 moves on a new path from
there); the outcome by the scene's criterion; the bounce impulse, the merge of a coalescing
pair into one blob, and what both do to the drops (:func:`meet`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import events, vec
from sim.events import PairEvents, PairOutcome
from sim.jit import F1, F2, I1, I2, int64, kernel
from sim.paths import Paths
from sim.solids import near_surface
from sim.spec import CollisionSpec, Criterion, PhysicsSpec
from sim.state import ParticleState, State
from sim.streams import Keyed, pair_keys, purpose
from sim.vec import einsum_dot

BOUNCES = events.count("bounces", "touching pairs of drops that bounced apart")
COALESCENCES = events.count("coalescences", "touching pairs of drops that coalesced into one blob")
MERGED = events.count("merged", "drops that vanished into a coalesced blob")

#: A pair counts as approaching only if the normal relative speed exceeds this share of the
#: relative speed (a pair that bounced with restitution 0 slides along its contact instead of
#: touching again and again at rounding level).
APPROACH_TOLERANCE = 1e-9


#: A drop closer than (1 + this) radii to a solid's surface is pressed against it: a drop that
#: meets it has nowhere to bounce, and the two coalesce (else a drop caught between a rock and
#: a heavier drop bounces between them again and again, gaining speed, microseconds apart).
PRESSED_MARGIN = 0.1


@dataclass(frozen=True)
class Touches:
    """Pairs that touch, (P,) each: rows ``i`` < ``j``, ``time`` fraction of the step at the
    first touch, ``normal`` (P, 3) unit from j to i at the touch."""

    i: np.ndarray
    j: np.ndarray
    time: np.ndarray
    normal: np.ndarray

    def __len__(self) -> int:
        return len(self.i)

    @classmethod
    def empty(cls) -> Touches:
        return cls(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0), np.zeros((0, 3)))

    def take(self, keep: np.ndarray) -> Touches:
        return Touches(self.i[keep], self.j[keep], self.time[keep], self.normal[keep])

    def join(self, other: Touches) -> Touches:
        return Touches(*(np.concatenate([x, y]) for x, y in zip(vars(self).values(), vars(other).values())))


def first_touch(
    pairs: np.ndarray, origin: np.ndarray, end: np.ndarray, begin: np.ndarray, radius: np.ndarray
) -> Touches:
    """The ``pairs`` (P, 2) of spheres that touch while approaching, and when.

    Row k moves on x_k(t) = origin_k + t (end_k - origin_k) (m) for t in [begin_k, 1]. A pair's
    gap g(t) = A + t Q (A = origin_i - origin_j, Q the difference of the two rates) closes to
    the sum of radii R at the first root of |A + t Q|^2 = R^2 in [max(begin_i, begin_j), 1]; a
    pair already touching at the start of that interval touches there if it approaches
    (g . Q < 0). One compiled pass over the pairs (:func:`touch_pairs`).
    """
    count = len(pairs)
    i, j, time, normal = np.empty(count, np.intp), np.empty(count, np.intp), np.empty(count), np.empty((count, 3))
    found = touch_pairs(pairs, origin, end, begin, radius, i, j, time, normal)
    return Touches(i[:found].copy(), j[:found].copy(), time[:found].copy(), normal[:found].copy())


@kernel(int64(I2, F2, F2, F1, F1, I1, I1, F1, F2))
def touch_pairs(pairs, origin, end, begin, radius, out_i, out_j, out_time, out_normal) -> int:
    """:func:`first_touch`'s test of each pair (i, j) of ``pairs``, in order; writes the
    touching ones' rows, step fraction and unit normal (from j to i) to the outputs and
    returns how many. With a0 = max(begin_i, begin_j), the gap A = origin_i - origin_j, the
    closing Q = (end_i - end_j) - A and the gap at a0, G = A + a0 Q, R = r_i + r_j: a = Q . Q,
    b = G . Q, c = G . G - R^2; it approaches if b < -1e-9 sqrt(a) R, and touches if it
    approaches and either c <= 0 (at a0) or b^2 >= a c and the first root (-b - sqrt(b^2 -
    a c)) / a lies within 1 - a0 of a0. The numpy expressions it replaced, in their order
    (dot products as :func:`sim.vec.einsum_dot` sums them), so the same numbers."""
    found = 0
    for k in range(len(pairs)):
        i, j = pairs[k, 0], pairs[k, 1]
        a0 = max(begin[i], begin[j])
        g0, g1, g2 = origin[i, 0] - origin[j, 0], origin[i, 1] - origin[j, 1], origin[i, 2] - origin[j, 2]
        q0 = (end[i, 0] - end[j, 0]) - g0
        q1 = (end[i, 1] - end[j, 1]) - g1
        q2 = (end[i, 2] - end[j, 2]) - g2
        g0, g1, g2 = g0 + a0 * q0, g1 + a0 * q1, g2 + a0 * q2
        reach = radius[i] + radius[j]
        a = einsum_dot(q0, q1, q2, q0, q1, q2)
        b = einsum_dot(g0, g1, g2, q0, q1, q2)
        c = einsum_dot(g0, g1, g2, g0, g1, g2) - reach * reach
        if not b < -APPROACH_TOLERANCE * np.sqrt(a) * reach:
            continue
        root = (-b - np.sqrt(max(b * b - a * c, 0.0))) / (a if a > 0 else 1.0)
        if not (c <= 0 or (b * b >= a * c and root <= 1.0 - a0)):
            continue
        offset = 0.0 if c <= 0 else root
        h0, h1, h2 = g0 + offset * q0, g1 + offset * q1, g2 + offset * q2
        length = max(np.sqrt(einsum_dot(h0, h1, h2, h0, h1, h2)), 1e-300)
        out_i[found], out_j[found], out_time[found] = i, j, a0 + offset
        out_normal[found, 0], out_normal[found, 1], out_normal[found, 2] = h0 / length, h1 / length, h2 / length
        found += 1
    return found


def weber_number(speed: np.ndarray, length: np.ndarray, physics: PhysicsSpec) -> np.ndarray:
    """rho_w U^2 L / sigma: the Weber number of water at relative ``speed`` U on ``length`` L."""
    return physics.water_density * speed * speed * length / physics.surface_tension


def orourke_merge_probability(speed, radius_i, radius_j, physics: PhysicsSpec) -> np.ndarray:
    """O'Rourke (1981): E = min(1, 2.4 f(gamma) / We), f(gamma) = gamma^3 - 2.4 gamma^2 + 2.7 gamma,
    gamma = r_large / r_small, We = rho_w U^2 r_small / sigma (the collisional Weber number on
    the smaller drop's radius; OpenFOAM's ORourkeCollision writes it 0.5 rho U^2 d / sigma)."""
    small, large = np.minimum(radius_i, radius_j), np.maximum(radius_i, radius_j)
    gamma = large / small
    f = gamma**3 - 2.4 * gamma**2 + 2.7 * gamma
    return np.minimum(1.0, 2.4 * f / np.maximum(weber_number(speed, small, physics), 1e-300))


def outcome(
    speed: np.ndarray,
    radius_i,
    radius_j,
    collision: CollisionSpec,
    physics: PhysicsSpec,
    pressed: np.ndarray | None = None,
    uniform: np.ndarray | None = None,
) -> np.ndarray:
    """(P,) :class:`PairOutcome` of pairs touching at relative ``speed`` (P,) m/s; pairs with a
    drop ``pressed`` (P,) bool against a solid (see :data:`PRESSED_MARGIN`) coalesce. The
    ``orourke`` criterion coalesces a pair if its ``uniform`` (P,) draw in [0, 1) falls below
    the merge probability."""
    if collision.criterion is Criterion.SPEED:
        bounce = speed > collision.bounce_speed
    elif collision.criterion is Criterion.WEBER:  # Ashgriz & Poo (1990): on the smaller diameter
        bounce = weber_number(speed, 2.0 * np.minimum(radius_i, radius_j), physics) > collision.weber_critical
    else:
        if uniform is None:
            raise ValueError("the orourke criterion needs a uniform draw per pair")
        bounce = uniform >= orourke_merge_probability(speed, radius_i, radius_j, physics)
    if pressed is not None:
        bounce &= ~pressed
    return np.where(bounce, PairOutcome.BOUNCE, PairOutcome.COALESCE).astype(np.uint8)


def bounce(velocity: np.ndarray, mass: np.ndarray, i, j, normal: np.ndarray, restitution: float) -> None:
    """Impulse along the line of centres, in place on ``velocity`` (N, 3):
    J = -(1 + e) v_rel.n / (1/m_i + 1/m_j). Momentum is conserved and energy cannot rise."""
    approach = vec.dot(velocity[i] - velocity[j], normal)
    impulse = -(1.0 + restitution) * np.minimum(approach, 0.0) / (1.0 / mass[i] + 1.0 / mass[j])
    velocity[i] += (impulse / mass[i])[:, None] * normal
    velocity[j] -= (impulse / mass[j])[:, None] * normal


def merge(mass_i, mass_j, *vectors: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Total mass (P,) and mass-weighted means of each (value_i, value_j) pair of (P, 3)
    ``vectors``: a blob keeps mass, momentum and the centre of mass of the two drops."""
    total = mass_i + mass_j
    wi, wj = (mass_i / total)[:, None], (mass_j / total)[:, None]
    return total, [wi * a + wj * b for a, b in vectors]


@dataclass(frozen=True)
class Met:
    """What a round's touching pairs did: the ``pairs`` events, the drops ``merged`` away
    into blobs, and the rows whose paths ``changed`` (the merged-away drops included)."""

    pairs: PairEvents
    merged: int
    changed: np.ndarray


#: What :func:`meet` draws, keyed by pair, step and contact round (see :func:`sim.streams.purpose`).
COALESCE = 2


def meet(model, state: State, paths: Paths, touches: Touches, dt: float, *, rng: Keyed, round: int) -> Met:
    """Bounce or coalesce the touching pairs of contact ``round`` at their moments, in place.
    A pair's draw is keyed by its two ids, the step and the round; a blob keeps the row of the
    heavier drop (of equal masses, the one with the lower id) and takes new ids in the order
    of its kept drop's id, so that nothing depends on where drops are stored."""
    if len(touches) == 0:
        return Met(PairEvents.empty(), 0, np.zeros(0, dtype=np.intp))
    water = state.water
    i, j, time, normal = touches.i, touches.j, touches.time, touches.normal
    relative_speed = vec.norm(water.velocity[i] - water.velocity[j])
    at_i, at_j = paths.at(i, time), paths.at(j, time)
    reach = 1.0 + PRESSED_MARGIN
    pressed = near_surface(model.solids, at_i, reach * water.radius[i])
    pressed |= near_surface(model.solids, at_j, reach * water.radius[j])
    uniform = None
    if model.collision.criterion is Criterion.OROURKE:
        keys = pair_keys(water.id[i], water.id[j])
        uniform = rng.uniform(state.step_index, keys, purpose(COALESCE, round))[:, 0]
    collision, physics = model.collision, model.physics
    result = outcome(relative_speed, water.radius[i], water.radius[j], collision, physics, pressed, uniform)
    met = PairEvents(
        id_a=water.id[i].copy(),
        id_b=water.id[j].copy(),
        time=state.time + time * dt,
        position=0.5 * (at_i + at_j),
        relative_speed=relative_speed,
        outcome=result,
    )
    bouncing = result == PairOutcome.BOUNCE
    bi, bj = i[bouncing], j[bouncing]
    if len(bi):
        before = vec.norm(water.velocity[bi]), vec.norm(water.velocity[bj])
        bounce(water.velocity, water.mass, bi, bj, normal[bouncing], model.collision.restitution)
        paths.braked[bi] += np.maximum(before[0] - vec.norm(water.velocity[bi]), 0.0)
        paths.braked[bj] += np.maximum(before[1] - vec.norm(water.velocity[bj]), 0.0)
        paths.restart(bi, at_i[bouncing], water.velocity[bi], time[bouncing], dt)
        paths.restart(bj, at_j[bouncing], water.velocity[bj], time[bouncing], dt)
    merging = ~bouncing
    if not merging.any():
        return Met(met, 0, np.concatenate([bi, bj]))
    ci, cj, when = i[merging], j[merging], time[merging]
    mass_i, mass_j = water.mass[ci], water.mass[cj]
    heavier = (mass_i > mass_j) | ((mass_i == mass_j) & (water.id[ci] < water.id[cj]))  # the blob keeps its row
    keep, gone = np.where(heavier, ci, cj), np.where(heavier, cj, ci)
    total, (velocity, position, start) = merge(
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
    rank = np.empty(len(keep), dtype=np.intp)
    rank[np.argsort(water.id[keep], kind="stable")] = np.arange(len(keep))
    water.id[keep] = state.take_ids(len(keep))[rank]
    water.mass[keep] = total
    water.radius[keep] = model.water_radius(total)
    water.velocity[keep] = velocity
    water.state[keep] = ParticleState.COALESCED
    paths.start[keep] = start
    paths.restart(keep, position, velocity, when, dt)
    paths.merged[gone] = True
    water.mass[gone] = 0.0
    return Met(met, len(gone), np.concatenate([bi, bj, keep, gone]))


def counts(pairs: PairEvents, merged: int) -> dict[str, int]:
    """The declared counts of a step's pair contacts."""
    outcomes = np.bincount(pairs.outcome, minlength=len(PairOutcome))
    return {
        BOUNCES: int(outcomes[PairOutcome.BOUNCE]),
        COALESCENCES: int(outcomes[PairOutcome.COALESCE]),
        MERGED: merged,
    }
