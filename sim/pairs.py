"""Particle-particle contacts (Howes & Forrest): fast pairs bounce, slow pairs coalesce.

Kinematics on straight paths x(t) = origin + t (end - origin) over a fraction t of the step,
each valid from its own ``begin`` (a drop that bounced at t = 0.4 moves on a new path from
there); the outcome by the scene's criterion; the bounce impulse and the merge of a
coalescing pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import vec
from sim.events import PairOutcome
from sim.spec import CollisionSpec, Criterion, PhysicsSpec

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


def first_touch(
    pairs: np.ndarray, origin: np.ndarray, end: np.ndarray, begin: np.ndarray, radius: np.ndarray
) -> Touches:
    """The ``pairs`` (P, 2) of spheres that touch while approaching, and when.

    Row k moves on x_k(t) = origin_k + t (end_k - origin_k) (m) for t in [begin_k, 1]. A pair's
    gap g(t) = A + t Q (A = origin_i - origin_j, Q the difference of the two rates) closes to
    the sum of radii R at the first root of |A + t Q|^2 = R^2 in [max(begin_i, begin_j), 1]; a
    pair already touching at the start of that interval touches there if it approaches
    (g . Q < 0).
    """
    i, j = pairs[:, 0], pairs[:, 1]
    a0 = np.maximum(np.take(begin, i), np.take(begin, j))
    gap = origin[i] - origin[j]
    closing = (end[i] - end[j]) - gap
    gap += a0[:, None] * closing  # the gap at the start of the interval
    reach = np.take(radius, i) + np.take(radius, j)
    a = vec.dot(closing, closing)
    b = vec.dot(gap, closing)
    c = vec.dot(gap, gap) - reach * reach
    approaching = b < -APPROACH_TOLERANCE * np.sqrt(a) * reach
    root = (-b - np.sqrt(np.maximum(b * b - a * c, 0.0))) / np.where(a > 0, a, 1.0)
    touching = approaching & ((c <= 0) | ((b * b >= a * c) & (root <= 1.0 - a0)))
    offset = np.where(c <= 0, 0.0, root)[touching]
    at = gap[touching] + offset[:, None] * closing[touching]
    return Touches(i[touching], j[touching], a0[touching] + offset, vec.unit(at))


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
    *,
    rng,
) -> np.ndarray:
    """(P,) :class:`PairOutcome` of pairs touching at relative ``speed`` (P,) m/s; pairs with a
    drop ``pressed`` (P,) bool against a solid (see :data:`PRESSED_MARGIN`) coalesce."""
    if collision.criterion is Criterion.SPEED:
        bounce = speed > collision.bounce_speed
    elif collision.criterion is Criterion.WEBER:  # Ashgriz & Poo (1990): on the smaller diameter
        bounce = weber_number(speed, 2.0 * np.minimum(radius_i, radius_j), physics) > collision.weber_critical
    else:
        bounce = rng.random(len(speed)) >= orourke_merge_probability(speed, radius_i, radius_j, physics)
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
