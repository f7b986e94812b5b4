"""Neighbour searches behind small functions, so a faster structure can replace them.

Pairs come from ``scipy.spatial.cKDTree``; density counts and local means use a uniform grid
(a bincount over cell indices), which is O(N) and exact for its cells.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from sim import parallel, vec

#: Below this many points a pair search is one task (a thread costs ~50 us).
PARALLEL_POINTS = 40_000
#: Slabs a large pair search is cut into; beside the step's motion this balances the two
#: threads best (measured against 2 and 4).
SLABS = 3
#: Points whose reach lies above this quantile of all reaches search their own neighbourhoods;
#: the rest share one query radius, twice the quantile.
SHARED_REACH_QUANTILE = 0.999
#: Bits per axis of the Morton code used to sort particles spatially.
MORTON_BITS = 10


def in_slabs(count: int) -> bool:
    """Whether a pair search over ``count`` points is cut into slab tasks for two threads."""
    return count >= PARALLEL_POINTS and parallel.threads() > 1


def build_tree(points: np.ndarray) -> cKDTree:
    """A KD-tree tuned for a rebuild every step: sliding-midpoint splits build ~2x faster than
    median splits, and boxes shrunk to their points cut the pair search by a quarter (a 33k
    slab of the benchmark sheet: build + query_pairs 14.7 -> 12.4 ms)."""
    return cKDTree(points, leafsize=16, balanced_tree=False, compact_nodes=True)


def pair_tasks(points: np.ndarray, reach: np.ndarray | float) -> list[Callable[[], np.ndarray]]:
    """Independent searches whose results, passed to :func:`merge_pairs`, are the pairs of
    ``points`` (N, 3) no farther apart than the sum of their ``reach`` (N,) or scalar, m.

    A few long reaches would set the query radius, and so the candidates to check, for all:
    one ``query_pairs`` takes every pair within twice the :data:`SHARED_REACH_QUANTILE` reach,
    and the points reaching farther query their own balls; exact distances then drop the
    pairs out of reach. Large sets are cut across their longest axis into :data:`SLABS` slabs
    of equal count, each widened by twice the longest reach so that every pair lies wholly
    inside the slab holding its lower point, which alone reports it; each task builds and
    searches one slab's tree. On one thread (:func:`sim.parallel.set_threads`) a set is one task.
    """
    count = len(points)
    if count < 2:
        return []
    reach = np.broadcast_to(np.asarray(reach, dtype=float), (count,))
    longest = float(reach.max())
    shared = min(float(np.quantile(reach[::16], SHARED_REACH_QUANTILE)), longest)
    far = reach > shared

    def search(rows: np.ndarray | None) -> np.ndarray:
        """Pairs within reach among ``rows`` (all points if None), as indices into ``points``."""
        local = points if rows is None else points[rows]
        tree = build_tree(local)
        pairs = tree.query_pairs(2.0 * shared, output_type="ndarray")
        seekers = np.flatnonzero(far if rows is None else far[rows])
        if len(seekers):
            local_reach = reach if rows is None else reach[rows]
            balls = tree.query_ball_point(local[seekers], local_reach[seekers] + longest, return_sorted=False)
            sizes = np.fromiter(map(len, balls), dtype=np.intp, count=len(balls))
            i = np.repeat(seekers, sizes)
            j = np.fromiter(itertools.chain.from_iterable(balls), dtype=np.intp, count=int(sizes.sum()))
            pairs = np.concatenate([pairs, np.column_stack([np.minimum(i, j), np.maximum(i, j)])[i != j]])
        if rows is not None:
            pairs = rows[pairs]
        gap = points[pairs[:, 0]] - points[pairs[:, 1]]
        span = np.take(reach, pairs[:, 0]) + np.take(reach, pairs[:, 1])
        return pairs[vec.dot(gap, gap) <= span * span]

    if not in_slabs(count):
        return [lambda: search(None)]
    # Axis and cuts from every 16th point: near-quantile cuts are as good, at a sixteenth of the cost.
    sample = points[::16]
    axis = int(np.argmax(vec.column_max(sample) - vec.column_min(sample)))
    coordinate = points[:, axis]
    cuts = np.r_[-np.inf, np.quantile(sample[:, axis], np.arange(1, SLABS) / SLABS), np.inf]

    def slab(low: float, high: float) -> np.ndarray:
        pairs = search(np.flatnonzero((coordinate >= low) & (coordinate < high + 2.0 * longest)))
        lower = np.minimum(coordinate[pairs[:, 0]], coordinate[pairs[:, 1]])
        return pairs[lower < high]

    return [lambda low=low, high=high: slab(low, high) for low, high in itertools.pairwise(cuts)]


def merge_pairs(found: list[np.ndarray]) -> np.ndarray:
    """(P, 2) distinct pairs from :func:`pair_tasks` results, i < j, sorted by (i, j): the
    order does not depend on how the search was cut up."""
    if not found:
        return np.zeros((0, 2), dtype=np.intp)
    pairs = np.concatenate(found)
    if len(pairs) == 0:
        return pairs
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    distinct = np.r_[True, (pairs[1:] != pairs[:-1]).any(axis=1)]
    return pairs[distinct]


def candidate_pairs(points: np.ndarray, reach: np.ndarray | float) -> np.ndarray:
    """(P, 2) index pairs (i < j, sorted) of ``points`` (N, 3) no farther apart than the sum
    of their ``reach`` (N,) or scalar, m; searched on both cores (see :func:`pair_tasks`)."""
    return merge_pairs(parallel.run_all(pair_tasks(points, reach)))


def cell_index(columns: list[np.ndarray]) -> tuple[np.ndarray, int]:
    """Compact cell numbers of points given as three (N,) coordinate columns in cell units,
    and the number of cells; dense numbering when the occupied box is small, else sorted."""
    cells = [np.floor(c).astype(np.int64) for c in columns]
    if len(cells[0]) == 0:
        return np.zeros(0, dtype=np.int64), 0
    linear = np.zeros(len(cells[0]), dtype=np.int64)
    total = 1
    for c in cells:
        low = c.min()
        size = int(c.max() - low) + 1
        linear *= size
        linear += c
        linear -= low
        total *= size
    if total <= max(4 * len(linear), 1 << 20):
        return linear, total
    unique, inverse = np.unique(linear, return_inverse=True)
    return inverse.ravel(), len(unique)


def count_in_wind_cells(points: np.ndarray, direction: np.ndarray, width: float, depth: float) -> np.ndarray:
    """Other points sharing each point's cell of a grid aligned with unit ``direction``: cells
    ``depth`` deep along it and ``width`` x ``width`` across (m), so a cell is a patch of the
    plane normal to the direction. (N,) int."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(direction, helper)
    u /= np.linalg.norm(u)
    v = np.cross(direction, u)
    index, total = cell_index([points @ (direction / depth), points @ (u / width), points @ (v / width)])
    return np.bincount(index, minlength=total)[index] - 1


def cell_mean(query: np.ndarray, points: np.ndarray, values: np.ndarray, size: float) -> np.ndarray:
    """Mean of ``values`` (N, 3) over the ``points`` (N, 3) sharing each query point's cell of a
    grid ``size`` (m) wide (cell boundaries at multiples of ``size``); zero where a query's cell
    holds no point. (Q, 3).

    Points are looked up in a table over the cells of the queries' bounding box (O(N); only
    the points inside it when they are few); a box of more than a few million cells falls
    back to a sorted search.
    """
    if len(points) == 0 or len(query) == 0:
        return np.zeros((len(query), values.shape[1]))
    origin = np.floor(vec.column_min(query) / size)
    shape = (np.floor(vec.column_max(query) / size) - origin + 1).astype(np.int64)
    low, high = origin * size, (origin + shape) * size
    inside = ~vec.outside_box(points, low, high)
    if np.count_nonzero(inside) < len(points) // 4:  # else gathering them costs more than it saves
        near = np.flatnonzero(inside)
        points, values = points[near], values[near]

    def cells(p: np.ndarray) -> np.ndarray:
        """(len(p),) linear cell numbers inside the box; -1 for points on its faces that
        rounding puts in a cell beyond it."""
        linear = np.zeros(len(p), dtype=np.int64)
        inside = np.ones(len(p), dtype=bool)
        for k in range(3):
            c = np.floor(p[:, k] / size).astype(np.int64) - int(origin[k])
            inside &= (c >= 0) & (c < shape[k])
            linear *= shape[k]
            linear += c
        return np.where(inside, linear, -1)

    query_cells, point_cells = cells(query), cells(points)
    occupied, query_slot = np.unique(query_cells, return_inverse=True)
    total = int(shape[0]) * int(shape[1]) * int(shape[2])
    spare = len(occupied)  # the slot of points in no query's cell, dropped below
    if total <= max(8 * len(points), 1 << 22):
        table = np.full(total + 1, spare, dtype=np.int64)  # the last entry serves -1
        table[occupied] = np.arange(len(occupied))
        slot = table[point_cells]
    else:
        slot = np.minimum(np.searchsorted(occupied, point_cells), spare - 1)
        slot[occupied[slot] != point_cells] = spare
    counts = np.bincount(slot, minlength=spare + 1)[:spare]
    sums = np.stack(
        [np.bincount(slot, weights=values[:, k], minlength=spare + 1)[:spare] for k in range(values.shape[1])], 1
    )
    return sums[query_slot.ravel()] / np.maximum(counts[query_slot.ravel()], 1)[:, None]


def _spread_bits(values: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 10 bits (for a 3D Morton code)."""
    x = values.astype(np.uint64) & np.uint64(0x3FF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x030000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x0300F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x030C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x09249249)
    return x


def morton_order(points: np.ndarray) -> np.ndarray:
    """(N,) permutation sorting ``points`` (N, 3) along a Z-order curve over their bounding box."""
    if len(points) < 2:
        return np.arange(len(points))
    low = vec.column_min(points)
    extent = np.maximum(vec.column_max(points) - low, 1e-12)
    scaled = ((points - low) / extent * ((1 << MORTON_BITS) - 1)).astype(np.int64)
    code = (
        _spread_bits(scaled[:, 0])
        | (_spread_bits(scaled[:, 1]) << np.uint64(1))
        | (_spread_bits(scaled[:, 2]) << np.uint64(2))
    )
    return np.argsort(code, kind="stable")
