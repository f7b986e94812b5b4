"""Particle-particle contacts: fast pairs bounce, slow pairs coalesce (Howes & Forrest)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from sim import neighbors, vec
from sim.events import PairOutcome
from sim.spec import CollisionSpec, PhysicsSpec


@dataclass(frozen=True)
class Contacts:
    """Pairs that touch during the step, (P,) each: particle indices ``i``, ``j``, ``fraction``
    of the step at first touch, unit ``normal`` (P, 3) from j to i at touch, ``relative_speed``
    m/s, ``outcome`` :class:`PairOutcome`."""

    i: np.ndarray
    j: np.ndarray
    fraction: np.ndarray
    normal: np.ndarray
    relative_speed: np.ndarray
    outcome: np.ndarray


def search_radius(radius: np.ndarray, path: np.ndarray) -> float:
    """Localisation radius (m) for a search on path midpoints.

    Two paths can touch only if their midpoints are closer than r_i + r_j + |d_i - d_j| / 2;
    |d_i - d_j| is bounded by the diagonal of the bounding box of all step displacements,
    so only relative motion (not the global top speed) widens the search.
    """
    if len(radius) == 0:
        return 0.0
    spread = np.linalg.norm(vec.column_max(path) - vec.column_min(path))
    return 2.0 * float(radius.max()) + 0.5 * float(spread)


def search_tasks(start: np.ndarray, path: np.ndarray, radius: np.ndarray) -> list[Callable[[], np.ndarray]]:
    """Independent search tasks (see :func:`sim.neighbors.pair_tasks`) for the pairs whose
    spheres first touch while approaching during the step; combine their results with
    :func:`sim.neighbors.merge_pairs`.

    Shapes: start, path (m, the step's displacement) (N, 3); radius (N,) m.
    """

    def touching(i: np.ndarray, j: np.ndarray) -> np.ndarray:
        # np.take gathers rows ~3x faster than fancy indexing.
        p0 = np.take(start, i, axis=0) - np.take(start, j, axis=0)
        dp = np.take(path, i, axis=0) - np.take(path, j, axis=0)
        reach = np.take(radius, i) + np.take(radius, j)
        a = vec.dot(dp, dp)
        b = vec.dot(p0, dp)
        closest = np.clip(-b / np.where(a > 0, a, 1.0), 0.0, 1.0)
        gap = p0 + closest[:, None] * dp
        return (b < 0) & (vec.dot(gap, gap) < reach * reach)

    return neighbors.pair_tasks(start + 0.5 * path, search_radius(radius, path), keep=touching)


def find_contacts(
    pairs: np.ndarray,
    start: np.ndarray,
    path: np.ndarray,
    velocity: np.ndarray,
    radius: np.ndarray,
    collision: CollisionSpec,
    physics: PhysicsSpec,
    *,
    rng: np.random.Generator,
) -> Contacts:
    """First touch, normal, relative speed and outcome of the touching ``pairs`` (P, 2) found
    by :func:`search_tasks`. Shapes as there; velocity (N, 3) m/s."""
    i, j = pairs[:, 0], pairs[:, 1]
    p0 = start[i] - start[j]
    dp = path[i] - path[j]
    reach = radius[i] + radius[j]
    a = vec.dot(dp, dp)
    b = vec.dot(p0, dp)
    c = vec.dot(p0, p0) - reach * reach
    fraction = np.where(c <= 0, 0.0, (-b - np.sqrt(np.maximum(b * b - a * c, 0.0))) / np.where(a > 0, a, 1.0))
    fraction = np.clip(fraction, 0.0, 1.0)
    at = p0 + fraction[:, None] * dp
    normal = vec.unit(at)
    relative_speed = vec.norm(velocity[i] - velocity[j])
    outcome = _outcome(relative_speed, radius[i], radius[j], collision, physics, rng=rng)
    return Contacts(i, j, fraction, normal, relative_speed, outcome)


def _outcome(speed, radius_i, radius_j, collision: CollisionSpec, physics: PhysicsSpec, *, rng) -> np.ndarray:
    """Bounce or coalesce for each pair, by the scene's criterion."""
    if collision.criterion == "speed":
        bounce = speed > collision.bounce_speed
    else:
        small, large = np.minimum(radius_i, radius_j), np.maximum(radius_i, radius_j)
        weber = physics.water_density * speed**2 * (2 * small) / physics.surface_tension
        if collision.criterion == "weber":
            bounce = weber > collision.weber_critical
        else:  # O'Rourke: coalescence probability E = min(1, 2.4 f(gamma) / We)
            gamma = large / small
            f = gamma**3 - 2.4 * gamma**2 + 2.7 * gamma
            merge = np.minimum(1.0, 2.4 * f / np.maximum(weber, 1e-300))
            bounce = rng.random(len(speed)) >= merge
    return np.where(bounce, PairOutcome.BOUNCE, PairOutcome.COALESCE).astype(np.uint8)


def bounce_matching(contacts: Contacts, eligible: np.ndarray, particle_count: int) -> np.ndarray:
    """Indices into ``contacts`` of bounce pairs resolved this step: among ``eligible`` (P,)
    pairs, each particle takes part in at most one, its earliest (ties: lowest pair index).
    Later contacts of the same particle wait for the next step."""
    candidates = np.flatnonzero(eligible)
    if len(candidates) == 0:
        return candidates
    order = candidates[np.argsort(contacts.fraction[candidates], kind="stable")]
    rank = np.empty(len(contacts.fraction), dtype=np.int64)
    rank[order] = np.arange(len(order))
    # Each particle's earliest pair, over both of its roles (i in some pairs, j in others).
    best = np.full(particle_count, np.iinfo(np.int64).max)
    np.minimum.at(best, contacts.i[order], rank[order])
    np.minimum.at(best, contacts.j[order], rank[order])
    accepted = (best[contacts.i[order]] == rank[order]) & (best[contacts.j[order]] == rank[order])
    return order[accepted]


def apply_bounces(
    velocity: np.ndarray, mass: np.ndarray, contacts: Contacts, chosen: np.ndarray, restitution: float
) -> None:
    """Impulse along the line of centres, in place on ``velocity`` (N, 3):
    J = -(1 + e) v_rel.n / (1/m_i + 1/m_j). Momentum is conserved and energy cannot rise."""
    i, j, n = contacts.i[chosen], contacts.j[chosen], contacts.normal[chosen]
    approach = np.einsum("ij,ij->i", velocity[i] - velocity[j], n)
    impulse = -(1.0 + restitution) * np.minimum(approach, 0.0) / (1.0 / mass[i] + 1.0 / mass[j])
    velocity[i] += (impulse / mass[i])[:, None] * n
    velocity[j] -= (impulse / mass[j])[:, None] * n


def coalescence_groups(i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Connected groups of the coalescing pairs (i, j), built on the involved particles only.

    Returns:
        members (M,) particle indices and group (M,) group label in [0, G).
    """
    members, inverse = np.unique(np.concatenate([i, j]), return_inverse=True)
    n = len(members)
    graph = coo_matrix((np.ones(len(i)), (inverse[: len(i)], inverse[len(i) :])), shape=(n, n))
    _, group = connected_components(graph, directed=False)
    return members, group
