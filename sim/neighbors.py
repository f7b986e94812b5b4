"""Neighbour searches behind small functions and one class, so a faster structure can replace them.

Pairs come from ``scipy.spatial.cKDTree``; density counts and local means use a uniform grid
(a bincount over cell indices), which is O(N) and exact for its cells. All the performance
machinery of the pair search (prediction, slabs, threads, per-point reaches) lives here, in
:class:`PairSearch`; the physics asks it only for candidate pairs and for the drops near a path.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from sim import parallel, vec

if TYPE_CHECKING:
    from sim.motion import Flight

#: Below this many points a pair search is one task (a thread costs ~50 us).
PARALLEL_POINTS = 40_000
#: Slabs a large pair search is cut into (at least; one more than the threads): beside the
#: step's motion this balances two threads best (measured against 2 and 4).
SLABS = 3
#: Points whose reach lies above this quantile of all reaches search their own neighbourhoods;
#: the rest share one query radius, twice the quantile.
SHARED_REACH_QUANTILE = 0.999
#: Bits per axis of the Morton code used to sort particles spatially.
MORTON_BITS = 10
#: Largest error allowed in a predicted path midpoint, as a share of the drops' median radius;
#: beyond it the search is run again on the actual paths (drag and wind bend a 4 m/s, 1.5 mm
#: drop's 4 ms step by ~0.04 mm, 3 % of its radius).
PREDICTION_MARGIN = 0.25


def in_slabs(count: int, threads: int) -> bool:
    """Whether a pair search over ``count`` points is cut into slab tasks for ``threads`` threads."""
    return count >= PARALLEL_POINTS and threads > 1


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


def pair_tasks(points: np.ndarray, reach: np.ndarray | float, threads: int = 1) -> list[Callable[[], SearchPart]]:
    """Independent searches whose results, passed to :func:`merge_pairs`, are the pairs of
    ``points`` (N, 3) no farther apart than the sum of their ``reach`` (N,) or scalar, m.

    A few long reaches would set the query radius, and so the candidates to check, for all:
    one ``query_pairs`` takes every pair within twice the :data:`SHARED_REACH_QUANTILE` reach,
    and the points reaching farther query their own balls; exact distances then drop the
    pairs out of reach. Large sets on several threads are cut across their longest axis into
    slabs of equal count, each widened by twice the longest reach so that every pair lies
    wholly inside the slab holding its lower point, which alone reports it; each task builds
    and searches one slab's tree.
    """
    count = len(points)
    if count < 2:
        return []
    reach = np.broadcast_to(np.asarray(reach, dtype=float), (count,))
    longest = float(reach.max())
    shared = min(float(np.quantile(reach[::16], SHARED_REACH_QUANTILE)), longest)
    far = reach > shared

    def search(rows: np.ndarray | None) -> SearchPart:
        """Pairs within reach among ``rows`` (all points if None), as indices into ``points``."""
        local = points if rows is None else points[rows]
        tree = build_tree(local)
        pairs = tree.query_pairs(2.0 * shared, output_type="ndarray")
        seekers = np.flatnonzero(far if rows is None else far[rows])
        if len(seekers):
            local_reach = reach if rows is None else reach[rows]
            balls = tree.query_ball_point(local[seekers], local_reach[seekers] + longest, return_sorted=False)
            i, j = _flatten(seekers, balls)
            pairs = np.concatenate([pairs, np.column_stack([np.minimum(i, j), np.maximum(i, j)])[i != j]])
        if rows is not None:
            pairs = rows[pairs]
        gap = points[pairs[:, 0]] - points[pairs[:, 1]]
        span = np.take(reach, pairs[:, 0]) + np.take(reach, pairs[:, 1])
        return SearchPart(pairs[vec.dot(gap, gap) <= span * span], tree, rows)

    if not in_slabs(count, threads):
        return [lambda: search(None)]
    # Axis and cuts from every 16th point: near-quantile cuts are as good, at a sixteenth of the cost.
    slabs = max(SLABS, threads + 1)
    sample = points[::16]
    axis = int(np.argmax(vec.column_max(sample) - vec.column_min(sample)))
    coordinate = points[:, axis]
    cuts = np.r_[-np.inf, np.quantile(sample[:, axis], np.arange(1, slabs) / slabs), np.inf]

    def slab(low: float, high: float) -> SearchPart:
        part = search(np.flatnonzero((coordinate >= low) & (coordinate < high + 2.0 * longest)))
        lower = np.minimum(coordinate[part.pairs[:, 0]], coordinate[part.pairs[:, 1]])
        return SearchPart(part.pairs[lower < high], part.tree, part.rows)

    return [lambda low=low, high=high: slab(low, high) for low, high in itertools.pairwise(cuts)]


def _flatten(queries: np.ndarray, balls) -> tuple[np.ndarray, np.ndarray]:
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
    """``pairs`` (P, 2) with i < j, sorted by (i, j), duplicates removed."""
    if len(pairs) == 0:
        return pairs.reshape(0, 2).astype(np.intp)
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    distinct = np.r_[True, (pairs[1:] != pairs[:-1]).any(axis=1)]
    return pairs[distinct]


def candidate_pairs(points: np.ndarray, reach: np.ndarray | float, threads: int = 1) -> np.ndarray:
    """(P, 2) index pairs (i < j, sorted) of ``points`` (N, 3) no farther apart than the sum
    of their ``reach`` (N,) or scalar, m (see :func:`pair_tasks`)."""
    return merge_pairs(parallel.run_all(pair_tasks(points, reach, threads), threads))


def search_points(
    origin: np.ndarray, rate: np.ndarray, radius: np.ndarray, margin: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoints (N, 3) m, reaches (N,) m and the common displacement c (3,) m for a search
    of the straight paths x(t) = origin + t rate, t in [0, 1], such that two spheres of
    ``radius`` can touch on them only if their midpoints are closer than the sum of reaches.

    Paths i, j touch only if |m_i - m_j| < r_i + r_j + |d_i - d_j| / 2 (midpoints
    m = origin + rate / 2), and |d_i - d_j| <= |d_i - c| + |d_j - c| for any common c:
    reach = r + |d - c| / 2 with c the median displacement, so that only motion relative to
    the bulk of the water widens the search. If the paths are predictions whose midpoints may
    be up to ``margin`` m off, each reach grows by 2 ``margin``.
    """
    count = len(radius)
    midpoint, reach = vec.empty_rows(count), np.empty(count)
    if count == 0:
        return midpoint, reach, np.zeros(3)
    common = np.median(rate[::16], axis=0)

    def block(rows: slice) -> None:
        step = rate[rows]
        midpoint[rows] = origin[rows] + 0.5 * step
        reach[rows] = radius[rows] + 0.5 * vec.norm(step - common) + 2.0 * margin

    vec.blockwise(count, block)
    return midpoint, reach, common


class PairSearch:
    """The step's search for pairs of water drops that can touch, on straight paths
    x(t) = origin + t rate over the step's fraction t in [0, 1].

    A large search on several threads starts on *predicted* (drag-free) paths so that its tree
    work runs while the water actually moves (:meth:`beside`); :meth:`candidates` then checks
    the prediction against the actual paths (searching again if a midpoint strayed beyond the
    margin) and returns the candidate pairs. The trees stay, so that later contact rounds can
    ask which drops lie near a path that changed (:meth:`near`). Results do not depend on the
    thread count or on whether the prediction was used.
    """

    def __init__(self, enabled: bool = True, *, threads: int = 1):
        self.enabled = enabled
        self.threads = threads
        self._predicted: np.ndarray | None = None  # (N, 3) predicted rates, if predicting
        self._found: list[SearchPart] = []
        self._margin = 0.0
        self._common = np.zeros(3)
        self._longest = 0.0

    def beside(self, motion: Callable[[], None], flight: Flight, radius: np.ndarray, gravity: np.ndarray, dt: float):
        """Run ``motion``; a large search on several threads meanwhile builds and searches its
        trees on the drag-free paths of the ``flight`` (its drops start at ``flight.start``
        with ``flight.velocity`` from step fraction ``flight.begin``), of ``radius`` (C,) m:
        their rates are v dt + g dt^2 (1 - begin) / 2, extended back to t = 0."""
        count = flight.count
        if not (self.enabled and in_slabs(count, self.threads)):
            motion()
            return
        start, begin = flight.start[:count], flight.begin[:count]
        rate = flight.velocity[:count] * dt
        rate += (0.5 * dt * dt) * gravity
        origin = start
        late = np.flatnonzero(begin)  # drops launched during the step: a shorter fall, extended back
        if len(late):
            rate[late] -= (0.5 * dt * dt) * begin[late, None] * gravity
            origin = start.copy()
            origin[late] -= begin[late, None] * rate[late]
        radius = radius[:count]
        self._margin = PREDICTION_MARGIN * float(np.median(radius[::16]))
        self._predicted = rate
        points, reach, self._common = search_points(origin, rate, radius, self._margin)
        self._longest = float(reach.max(initial=0.0))
        self._found = parallel.run_all([motion, *pair_tasks(points, reach, self.threads)], self.threads)[1:]

    def candidates(self, origin: np.ndarray, rate: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """(P, 2) pairs (i < j, sorted) of drops whose spheres can touch on the actual paths
        ``origin`` + t ``rate`` (both (N, 3) m), t in [0, 1]; ``radius`` (N,) m."""
        if not self.enabled or len(radius) < 2:
            self._found = []
            return np.zeros((0, 2), dtype=np.intp)
        if self._predicted is None or vec.largest_distance(rate, self._predicted) > 2.0 * self._margin:
            self._margin = 0.0
            points, reach, self._common = search_points(origin, rate, radius)
            self._longest = float(reach.max(initial=0.0))
            self._found = parallel.run_all(pair_tasks(points, reach, self.threads), self.threads)
        self._predicted = None
        return merge_pairs(self._found)

    def near(self, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """(Q, 2) (k, row): drops ``row`` of the search whose path can come within ``reach``
        (K,) m of ``points`` (K, 3) m, where ``points`` are in the search's frame (see
        :meth:`frame`). A superset: the caller tests the touch exactly."""
        if not self._found or len(points) == 0:
            return np.zeros((0, 2), dtype=np.intp)
        radius = reach + self._longest
        parts = []
        for part in self._found:
            if part.tree is None:
                continue
            k, local = _flatten(np.arange(len(points)), part.tree.query_ball_point(points, radius, return_sorted=False))
            parts.append(np.column_stack([k, local if part.rows is None else part.rows[local]]))
        found = np.concatenate(parts) if parts else np.zeros((0, 2), dtype=np.intp)
        if len(found) == 0:
            return found
        found = found[np.lexsort((found[:, 1], found[:, 0]))]
        return found[np.r_[True, (found[1:] != found[:-1]).any(axis=1)]]

    def frame(self, origin: np.ndarray, rate: np.ndarray, begin: np.ndarray, radius: np.ndarray):
        """Centres (K, 3) m and reaches (K,) m of the path parts origin + t rate, t in
        [begin, 1], in the search's frame: the tree's points are path midpoints and every
        drop's path stays within its reach of its midpoint once the common motion is taken
        out. Two parts can touch only if their centres are closer than the sum of reaches."""
        middle = 0.5 * (1.0 + begin)
        centre = origin + middle[:, None] * rate - (0.5 * begin)[:, None] * self._common
        reach = radius + 0.5 * (1.0 - begin) * vec.norm(rate - self._common)
        return centre, reach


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
