"""Particle-particle contacts: fast pairs bounce, slow pairs coalesce (Howes & Forrest)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from sim import neighbors, parallel, vec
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


#: Largest error allowed in a predicted path midpoint, as a share of the drops' median radius;
#: beyond it the search is run again on the actual paths (drag and wind bend a 4 m/s, 1.5 mm
#: drop's 4 ms step by ~0.04 mm, 3 % of its radius).
PREDICTION_MARGIN = 0.25


def search_points(
    start: np.ndarray, path: np.ndarray, radius: np.ndarray, margin: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Path midpoints (N, 3) m and reaches (N,) m for a search on them, such that two spheres
    can touch during the step only if their midpoints are closer than the sum of their reaches.

    Paths i, j from start s to s + d touch only if |m_i - m_j| < r_i + r_j + |d_i - d_j| / 2
    (midpoints m = s + d / 2), and |d_i - d_j| <= |d_i - c| + |d_j - c| for any common c:
    reach = r + |d - c| / 2 with c the median displacement, so that only motion relative to
    the bulk of the water widens the search. If the paths are predictions whose midpoints may
    be up to ``margin`` m off, each reach grows by 2 ``margin``.
    """
    count = len(radius)
    midpoint, reach = vec.empty_rows(count), np.empty(count)
    if count == 0:
        return midpoint, reach
    common = np.median(path[::16], axis=0)

    def block(rows: slice) -> None:
        step = path[rows]
        midpoint[rows] = start[rows] + 0.5 * step
        reach[rows] = radius[rows] + 0.5 * vec.norm(step - common) + 2.0 * margin

    vec.blockwise(count, block)
    return midpoint, reach


@dataclass(frozen=True)
class PairSearch:
    """A search for touching pairs started on predicted paths, so that its tree work runs
    while the water actually moves; :meth:`touching` checks the prediction and finishes it.

    Shapes: start, predicted (the predicted step displacement, m) (N, 3); radius (N,) m;
    margin, m, the largest midpoint error the search allows; tasks for
    :func:`sim.parallel.run_all`, whose results :meth:`touching` takes.
    """

    start: np.ndarray
    predicted: np.ndarray
    radius: np.ndarray
    margin: float
    tasks: list[Callable[[], np.ndarray]]

    @classmethod
    def predict(
        cls, start: np.ndarray, velocity: np.ndarray, radius: np.ndarray, gravity: np.ndarray, dt: float
    ) -> PairSearch:
        """Search on the drag-free paths v dt + g dt^2 / 2 of drops at ``start`` (N, 3) m
        moving at ``velocity`` (N, 3) m/s, ``radius`` (N,) m."""
        predicted = velocity * dt + 0.5 * dt * dt * gravity
        margin = PREDICTION_MARGIN * float(np.median(radius[::16])) if len(radius) else 0.0
        tasks = neighbors.pair_tasks(*search_points(start, predicted, radius, margin))
        return cls(start, predicted, radius, margin, tasks)

    def touching(self, found: list[np.ndarray], path: np.ndarray) -> np.ndarray:
        """:func:`touching_pairs` for the actual paths start -> start + ``path`` (N, 3), from
        the results of :attr:`tasks`; searched again if a midpoint strayed beyond the margin."""
        if vec.largest_distance(path, self.predicted) > 2.0 * self.margin:
            return touching_pairs(self.start, path, self.radius)
        return _touching(neighbors.merge_pairs(found), self.start, path, self.radius)


def touching_pairs(start: np.ndarray, path: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(P, 2) pairs (i < j, sorted) whose spheres first touch while approaching along the
    straight paths start -> start + path (both (N, 3) m); radius (N,) m."""
    found = parallel.run_all(neighbors.pair_tasks(*search_points(start, path, radius)))
    return _touching(neighbors.merge_pairs(found), start, path, radius)


def _touching(pairs: np.ndarray, start: np.ndarray, path: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """The ``pairs`` (P, 2) that first touch while approaching (see :func:`touching_pairs`)."""
    i, j = pairs[:, 0], pairs[:, 1]
    # Fancy indexing: np.take(axis=0) gathers column-major rows several times slower.
    p0 = start[i] - start[j]
    dp = path[i] - path[j]
    reach = np.take(radius, i) + np.take(radius, j)
    a = vec.dot(dp, dp)
    b = vec.dot(p0, dp)
    closest = np.clip(-b / np.where(a > 0, a, 1.0), 0.0, 1.0)
    gap = p0 + closest[:, None] * dp
    return pairs[(b < 0) & (vec.dot(gap, gap) < reach * reach)]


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
    by :func:`touching_pairs`. Shapes as there; velocity (N, 3) m/s."""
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
