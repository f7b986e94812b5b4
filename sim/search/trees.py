"""Tree searches: pairs of points within reach of each other, and points near given centres.

Pairs come from ``scipy.spatial.cKDTree``. A few long reaches would set the query radius, and
so the candidates to check, for all: one ``query_pairs`` takes every pair within twice a
shared reach, and the points reaching farther query their own balls. Large sets on several
threads are cut into slabs (cKDTree's builds and searches release the GIL). Pairs come back
sorted, so no result depends on how a search was cut.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sim import parallel, vec
from sim.jit import B1, F1, F2, I2, boolean, helper, int64, kernel
from sim.search.policy import DEFAULT, SearchPolicy

#: ``owned`` of :func:`keep_pairs` when every point is.
EVERY = np.zeros(0, dtype=bool)


def build_tree(points: np.ndarray) -> cKDTree:
    """A KD-tree tuned for a rebuild every step: sliding-midpoint splits build ~2x faster than
    median splits, and boxes shrunk to their points cut the pair search by a quarter."""
    return cKDTree(points, leafsize=16, balanced_tree=False, compact_nodes=True)


@dataclass(frozen=True)
class SearchPart:
    """What one search task found: ``pairs`` (P, 2) of point indices within reach, and the
    ``tree`` it built over the points ``rows`` (all points if None)."""

    pairs: np.ndarray
    tree: cKDTree | None
    rows: np.ndarray | None


@helper
def _within_reach(points, reach, i, j) -> bool:
    """Points i and j lie within the sum of their reaches: |p_i - p_j|^2 <= (a_i + a_j)^2."""
    g0 = points[i, 0] - points[j, 0]
    g1 = points[i, 1] - points[j, 1]
    g2 = points[i, 2] - points[j, 2]
    span = reach[i] + reach[j]
    return g0 * g0 + g1 * g1 + g2 * g2 <= span * span


@kernel(int64(I2, F2, F1, B1, boolean))
def keep_pairs(pairs, points, reach, owned, exact) -> int:
    """Keeps, in place and in their order, the ``pairs`` (P, 2) of ``points`` with at least
    one point ``owned`` (an empty array: every point is) and, if ``exact``, within reach
    (:func:`_within_reach`); returns how many (the first rows)."""
    anyone = len(owned) == 0
    found = 0
    for k in range(len(pairs)):
        i, j = pairs[k, 0], pairs[k, 1]
        if (anyone or owned[i] or owned[j]) and (not exact or _within_reach(points, reach, i, j)):
            pairs[found, 0], pairs[found, 1] = i, j
            found += 1
    return found


def sample_quantile(values: np.ndarray, q: float) -> float:
    """About the ``q`` quantile of ``values`` (N,), from every 16th one: the order statistic
    of rank floor(q (M - 1)) of the M sampled (a partition, not :func:`numpy.quantile`'s
    sort and interpolation, ten times its cost on a few hundred values). It only sizes the
    searches' work: which pairs they find never depends on it."""
    sample = values[::16]
    rank = int(q * (len(sample) - 1))
    return float(np.partition(sample, rank)[rank])


def pair_tasks(
    points: np.ndarray, reach: np.ndarray | float, threads: int = 1, policy: SearchPolicy = DEFAULT
) -> list[Callable[[], SearchPart]]:
    """Independent searches whose results, passed to :func:`merge_pairs`, are the pairs of
    ``points`` (N, 3) no farther apart than the sum of their ``reach`` (N,) or scalar, m.

    One ``query_pairs`` takes every pair within twice the shared reach (the
    ``policy.shared_reach_quantile`` of the reaches), and the points reaching farther query
    their own balls; exact distances then drop the pairs out of reach (a scalar reach needs
    none: ``query_pairs`` found exactly those). At most ``policy.few_points`` points (a
    contact round's drops on new paths) share the two longest reaches' sum instead: the
    balls' fixed costs outweigh the few extra candidates. Large sets on several threads are cut across
    their longest axis into slabs of equal count, each widened by twice the longest reach so
    that every pair lies wholly inside the slab holding its lower point, which alone reports
    it; each task builds and searches one slab's tree.
    """
    count = len(points)
    if count < 2:
        return []
    uniform = np.ndim(reach) == 0
    far: np.ndarray | None
    if uniform:  # one reach for all: no far-reaching points, no distance test (no reach read)
        longest = shared = float(reach)
        reach, far = np.zeros(0), None
    else:
        reach = np.asarray(reach, dtype=float)
        longest = float(reach.max())
        if count <= policy.few_points:  # one query at the widest pair's reach: no balls of their own
            shared, far = 0.5 * float(np.sum(np.partition(reach, count - 2)[-2:])) * (1.0 + 1e-9), None
        else:
            shared = min(sample_quantile(reach, policy.shared_reach_quantile), longest)
            far = reach > shared

    def search(rows: np.ndarray | None, owned: np.ndarray = EVERY) -> SearchPart:
        """Pairs within reach among ``rows`` (all points if None), as indices into ``points``,
        with at least one point ``owned`` (a bool of each of the rows; empty: all are)."""
        local = points if rows is None else points[rows]
        local_reach = reach if rows is None or uniform else reach[rows]
        tree = build_tree(local)
        pairs = tree.query_pairs(2.0 * shared, output_type="ndarray")
        seekers = np.zeros(0, dtype=np.intp) if far is None else np.flatnonzero(far if rows is None else far[rows])
        if len(seekers):
            balls = tree.query_ball_point(local[seekers], local_reach[seekers] + longest, return_sorted=False)
            i, j = flatten(seekers, balls)
            pairs = np.concatenate([pairs, np.column_stack([np.minimum(i, j), np.maximum(i, j)])[i != j]])
        if len(owned) or not uniform:
            # One compiled pass over the candidates; the survivors are copied out (by the
            # gather of their rows, or a copy), so that the candidates' memory is freed.
            pairs = pairs[: keep_pairs(pairs, local, local_reach, owned, not uniform)]
            return SearchPart(pairs.copy() if rows is None else rows[pairs], tree, rows)
        return SearchPart(pairs if rows is None else rows[pairs], tree, rows)

    if not policy.in_slabs(count, threads):
        return [lambda: search(None)]
    # Axis and cuts from every 16th point: near-quantile cuts are as good, at a sixteenth of the cost.
    slabs = max(policy.slabs, threads + 1)
    sample = points[::16]
    axis = int(np.argmax(vec.column_max(sample) - vec.column_min(sample)))
    coordinate = points[:, axis]
    cuts = np.r_[-np.inf, np.quantile(sample[:, axis], np.arange(1, slabs) / slabs), np.inf]

    def slab(low: float, high: float) -> SearchPart:
        rows = np.flatnonzero((coordinate >= low) & (coordinate < high + 2.0 * longest))
        return search(rows, owned=coordinate[rows] < high)

    tasks: list[Callable[[], SearchPart]] = [
        functools.partial(slab, low, high) for low, high in itertools.pairwise(cuts)
    ]
    return tasks


def within(
    tree: cKDTree, centre: np.ndarray, radius: np.ndarray, policy: SearchPolicy = DEFAULT
) -> tuple[np.ndarray, np.ndarray]:
    """(query, point) index pairs: the points of ``tree`` within ``radius`` (K,) m of each
    ``centre`` (K, 3) m, and possibly a few at most a relative 1e-9 beyond (the callers test
    their candidates exactly). At most ``policy.ball_probe`` centres (a contact round's few)
    ask for their lists at once: one query, where a probe would take one or two. For more,
    where water is sparse around the centres, a nearest-neighbour query for
    ``policy.ball_neighbours`` points within the longest radius answers almost every centre,
    and those with that many found are asked again for all their points (the query's arrays
    cost less than a Python list per centre); where a probe of ``policy.ball_probe`` centres
    finds it crowded, every centre asks for its list at once."""
    if len(centre) == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    k_near, probes = policy.ball_neighbours, policy.ball_probe
    if len(centre) <= probes:
        balls = tree.query_ball_point(centre, radius * (1.0 + 1e-9), return_sorted=False)
        return flatten(np.arange(len(centre)), balls)
    widest = float(radius.max()) * (1.0 + 1e-9)
    distance, point = tree.query(centre[:probes], k=k_near, distance_upper_bound=widest)
    if np.isfinite(distance[:, -1]).mean() > 0.25:  # the probe finds it crowded: lists pay
        return flatten(np.arange(len(centre)), tree.query_ball_point(centre, radius, return_sorted=False))
    distance, point = tree.query(centre, k=k_near, distance_upper_bound=widest)
    full = np.flatnonzero(np.isfinite(distance[:, -1]))
    inside = distance <= (radius * (1.0 + 1e-9))[:, None]
    inside[full] = False
    k, j = np.nonzero(inside)
    found = point[k, j]
    if len(full):
        more_k, more = flatten(full, tree.query_ball_point(centre[full], radius[full], return_sorted=False))
        k, found = np.concatenate([k, more_k]), np.concatenate([found, more])
    return k, found


def flatten(queries: np.ndarray, balls) -> tuple[np.ndarray, np.ndarray]:
    """(query, found) index pairs from ``query_ball_point`` lists, one list per query."""
    sizes = np.fromiter(map(len, balls), dtype=np.intp, count=len(balls))
    found = np.fromiter(itertools.chain.from_iterable(balls), dtype=np.intp, count=int(sizes.sum()))
    return np.repeat(queries, sizes), found


def merge_pairs(found: list[SearchPart]) -> np.ndarray:
    """(P, 2) distinct pairs from :func:`pair_tasks` results, i < j, sorted by (i, j): the
    order does not depend on how the search was cut up."""
    if not found:
        return np.zeros((0, 2), dtype=np.intp)
    return unique_pairs(np.concatenate([part.pairs for part in found]))


def unique_pairs(pairs: np.ndarray) -> np.ndarray:
    """``pairs`` (P, 2) as (i, j) with i < j, sorted by (i, j), duplicates removed."""
    if len(pairs) == 0:
        return pairs.reshape(0, 2).astype(np.intp)
    return distinct_rows(np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1]))


def distinct_rows(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """(P, 2) the distinct (first, second) of the non-negative integers ``first``,
    ``second`` (N,), sorted by first, then second."""
    if len(first) == 0:
        return np.zeros((0, 2), dtype=np.intp)
    # One integer key per row: equal keys are equal rows, so an unstable (SIMD) sort serves.
    # In place and into preallocated outputs: a contact round asks this of a few dozen rows,
    # where each numpy call's own cost is what counts.
    span = int(second.max()) + 1
    key = first.astype(np.int64)
    key *= span
    key += second
    key.sort()
    new = np.empty(len(key), dtype=bool)
    new[0] = True
    np.not_equal(key[1:], key[:-1], out=new[1:])
    key = key[new]
    out = np.empty((len(key), 2), dtype=np.intp)
    np.floor_divide(key, span, out=out[:, 0])
    np.remainder(key, span, out=out[:, 1])
    return out


def candidate_pairs(
    points: np.ndarray, reach: np.ndarray | float, threads: int = 1, policy: SearchPolicy = DEFAULT
) -> np.ndarray:
    """(P, 2) index pairs (i < j, sorted) of ``points`` (N, 3) no farther apart than the sum
    of their ``reach`` (N,) or scalar, m (see :func:`pair_tasks`)."""
    return merge_pairs(parallel.run_all(pair_tasks(points, reach, threads, policy), threads))
