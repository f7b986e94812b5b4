"""Neighbour searches behind small functions and one class, so a faster structure can replace them.

Pairs come from ``scipy.spatial.cKDTree``; density counts and local means use a uniform grid
(a hash table or a table over the occupied box, in :mod:`sim.kernels`), which is O(N) and
exact for its cells. All the performance machinery of the pair search (prediction, slabs,
threads, per-point reaches, the drift that follows a fall's acceleration, lists built in the
background) lives here, in :class:`PairSearch`; the physics asks it only for candidate pairs
and for the drops near a path.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from sim import kernels, parallel, vec

if TYPE_CHECKING:
    from sim.motion import Flight

#: ``owned`` of :func:`sim.kernels.keep_pairs` when every point is.
EVERY = np.zeros(0, dtype=bool)
#: ``parents`` of :func:`sim.kernels.lookup` when drops are looked up by their own ids only.
NO_PARENTS = np.zeros(0, dtype=np.int64)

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
#: Skin of a new pair list, as a multiple of the reach shared by nearly all drops, and the
#: range it adapts within (see :class:`PairList`).
SKIN = 1.0
SKIN_RANGE = (0.125, 2.0)
#: A list serves while at most this share of the drops stray from it (or are new); beyond it
#: the step builds a new one.
STRAY_SHARE = 0.05
#: Listed pairs per drop above which the next list's skin halves (dense water) ...
LIST_PAIRS_PER_POINT = 4.0
#: ... and steps of service from which it grows by half.
LONG_SERVICE = 4
#: Steps searched afresh (no skin) after which a list with a skin is tried again.
PROBE_INTERVAL = 32
#: Fewer drops than this search afresh every step, on a list with no skin: their search is
#: cheap, and keeping a list costs more than it saves (measured on the bundled fountain).
LIST_POINTS = 20_000
#: Steps ahead of the water that a successor list is built for, in the background beside the
#: steps of the list it succeeds: it is started LEAD steps before the step it is built for
#: and takes over one step before that one, so it serves steps on either side of its own.
LEAD = 4
#: Neighbours a ball search asks of the nearest-neighbour query first (see :func:`within`).
BALL_NEIGHBOURS = 8
#: Centres that first try that query: where a quarter of them find that many, all ask for lists.
BALL_PROBE = 64
#: Samples per height slab of a :class:`Drift` (its knots are their medians), the most slabs,
#: and the steepest slope |dc/dz| kept (steeper: scattered water, one common shift serves).
DRIFT_SAMPLES = 128
DRIFT_SLABS = 64
DRIFT_SLOPE = 0.5
#: Largest span of particle ids, per listed drop, that a list indexes with a table (beyond it,
#: with a binary search): drops stranded for long among young water make the span wide.
ID_TABLE_SPAN = 16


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
    pairs out of reach (a scalar reach needs none: ``query_pairs`` found exactly those). Large
    sets on several threads are cut across their longest axis into slabs of equal count, each
    widened by twice the longest reach so that every pair lies wholly inside the slab holding
    its lower point, which alone reports it; each task builds and searches one slab's tree.
    """
    count = len(points)
    if count < 2:
        return []
    uniform = np.ndim(reach) == 0
    if uniform:  # one reach for all: no far-reaching points, no distance test (no reach read)
        longest = shared = float(reach)
        reach, far = np.zeros(0), None
    else:
        reach = np.asarray(reach, dtype=float)
        longest = float(reach.max())
        shared = min(float(np.quantile(reach[::16], SHARED_REACH_QUANTILE)), longest)
        far = reach > shared

    def search(rows: np.ndarray | None, owned: np.ndarray = EVERY) -> SearchPart:
        """Pairs within reach among ``rows`` (all points if None), as indices into ``points``,
        with at least one point ``owned`` (a bool of each of the rows; empty: all are)."""
        local = points if rows is None else points[rows]
        local_reach = reach if rows is None or uniform else reach[rows]
        tree = build_tree(local)
        pairs = tree.query_pairs(2.0 * shared, output_type="ndarray")
        seekers = np.zeros(0, dtype=np.intp) if uniform else np.flatnonzero(far if rows is None else far[rows])
        if len(seekers):
            balls = tree.query_ball_point(local[seekers], local_reach[seekers] + longest, return_sorted=False)
            i, j = _flatten(seekers, balls)
            pairs = np.concatenate([pairs, np.column_stack([np.minimum(i, j), np.maximum(i, j)])[i != j]])
        if len(owned) or not uniform:
            # One compiled pass over the candidates; the survivors are copied out (by the
            # gather of their rows, or a copy), so that the candidates' memory is freed.
            pairs = pairs[: kernels.keep_pairs(pairs, local, local_reach, owned, not uniform)]
            return SearchPart(pairs.copy() if rows is None else rows[pairs], tree, rows)
        return SearchPart(pairs if rows is None else rows[pairs], tree, rows)

    if not in_slabs(count, threads):
        return [lambda: search(None)]
    # Axis and cuts from every 16th point: near-quantile cuts are as good, at a sixteenth of the cost.
    slabs = max(SLABS, threads + 1)
    sample = points[::16]
    axis = int(np.argmax(vec.column_max(sample) - vec.column_min(sample)))
    coordinate = points[:, axis]
    cuts = np.r_[-np.inf, np.quantile(sample[:, axis], np.arange(1, slabs) / slabs), np.inf]

    def slab(low: float, high: float) -> SearchPart:
        rows = np.flatnonzero((coordinate >= low) & (coordinate < high + 2.0 * longest))
        return search(rows, owned=coordinate[rows] < high)

    return [lambda low=low, high=high: slab(low, high) for low, high in itertools.pairwise(cuts)]


def within(tree: cKDTree, centre: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(query, point) index pairs: the points of ``tree`` within ``radius`` (K,) m of each
    ``centre`` (K, 3) m, and possibly a few at most a relative 1e-9 beyond (the callers test
    their candidates exactly). Where water is sparse around the centres, a nearest-neighbour
    query for :data:`BALL_NEIGHBOURS` points within the longest radius answers almost every
    centre, and those with that many found are asked again for all their points (the query's
    arrays cost less than a Python list per centre); where a probe of :data:`BALL_PROBE`
    centres finds it crowded, every centre asks for its list at once."""
    if len(centre) == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    widest = float(radius.max()) * (1.0 + 1e-9)
    probe = tree.query(centre[:BALL_PROBE], k=BALL_NEIGHBOURS, distance_upper_bound=widest)[0]
    if len(centre) > BALL_PROBE and np.isfinite(probe[:, -1]).mean() > 0.25:  # crowded: lists pay
        return _flatten(np.arange(len(centre)), tree.query_ball_point(centre, radius, return_sorted=False))
    distance, point = tree.query(centre, k=BALL_NEIGHBOURS, distance_upper_bound=widest)
    full = np.flatnonzero(np.isfinite(distance[:, -1]))
    inside = distance <= (radius * (1.0 + 1e-9))[:, None]
    inside[full] = False
    k, j = np.nonzero(inside)
    found = point[k, j]
    if len(full):
        more_k, more = _flatten(full, tree.query_ball_point(centre[full], radius[full], return_sorted=False))
        k, found = np.concatenate([k, more_k]), np.concatenate([found, more])
    return k, found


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
    span = int(second.max()) + 1
    key = np.sort(first.astype(np.int64) * span + second)
    key = key[np.r_[True, key[1:] != key[:-1]]]
    return np.column_stack([key // span, key % span]).astype(np.intp, copy=False)


def candidate_pairs(points: np.ndarray, reach: np.ndarray | float, threads: int = 1) -> np.ndarray:
    """(P, 2) index pairs (i < j, sorted) of ``points`` (N, 3) no farther apart than the sum
    of their ``reach`` (N,) or scalar, m (see :func:`pair_tasks`)."""
    return merge_pairs(parallel.run_all(pair_tasks(points, reach, threads), threads))


@dataclass(frozen=True)
class Drift:
    """A displacement c(z) common to the water at each height z.

    Falling water accelerates: in a tall fall the drops near the crest move a few millimetres
    in a step and those near the pool several centimetres, while neighbours move nearly alike.
    One shift for all would count that spread as every drop's own motion and widen every
    search by it; a shift that follows the height takes out the fall's own acceleration.
    c is piecewise linear between evenly spaced knots (through the medians of equal-count
    height slabs of a sample of the drops) and constant beyond them. All a search needs of it is ``slope``, a bound with
    |c(z1) - c(z2)| <= slope |z1 - z2|: a drift that fits the water badly costs work, never a pair.
    """

    height: np.ndarray
    value: np.ndarray
    slope: float

    @classmethod
    def constant(cls, value) -> Drift:
        return cls(np.zeros(1), np.asarray(value, dtype=float).reshape(1, 3), 0.0)

    @classmethod
    def of(cls, z: np.ndarray, shift: np.ndarray) -> Drift:
        """The drift of drops at heights ``z`` (S,) m that moved by ``shift`` (S, 3) m."""
        count = len(z)
        if count == 0:
            return cls.constant(np.zeros(3))
        slabs = min(DRIFT_SLABS, count // DRIFT_SAMPLES)
        if slabs < 2:
            return cls.constant(np.median(shift, axis=0))
        per = count // slabs
        # Slabs of the sample sorted by height (ties in any order: the drift shapes the
        # search's work, never its pairs); medians from each slab sorted.
        order = np.argsort(z)[: slabs * per]
        middle = [(per - 1) // 2, per // 2]
        height = z[order].reshape(slabs, per)[:, middle].mean(axis=1)
        value = np.sort(shift[order].reshape(slabs, per, 3), axis=1)[:, middle].mean(axis=1)
        if not height[-1] > height[0]:  # water at one height (a flat sheet): one shift
            return cls.constant(np.median(shift, axis=0))
        # Knots evenly spaced over the slabs' heights, so that a drop finds its own at once.
        even = np.linspace(height[0], height[-1], slabs)
        value = np.column_stack([np.interp(even, height, value[:, k]) for k in range(3)])
        height = even
        slope = float(np.max(vec.norm(np.diff(value, axis=0)) / np.diff(height))) * (1.0 + 1e-9)
        if not slope <= DRIFT_SLOPE:
            return cls.constant(np.median(shift, axis=0))
        return cls(np.ascontiguousarray(height), np.ascontiguousarray(value), slope)

    def at(self, z: np.ndarray) -> np.ndarray:
        """(N, 3) m: c at heights ``z`` (N,) m (one shift for all, broadcast, if one knot)."""
        if len(self.height) == 1:
            return np.broadcast_to(self.value[0], (len(z), 3))
        out = np.empty((len(z), 3))
        kernels.drift_at(z, self.height, self.value, out)
        return out


def search_points(origin: np.ndarray, rate: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray, Drift]:
    """Midpoints (N, 3) m, reaches (N,) m and the common displacement c(z) (a :class:`Drift`)
    for a search of the straight paths x(t) = origin + t rate, t in [0, 1], such that two
    spheres of ``radius`` can touch on them only if their midpoints are closer than the sum of
    reaches.

    Paths i, j touch only if |m_i - m_j| < r_i + r_j + |d_i - d_j| / 2 (midpoints
    m = origin + rate / 2), and |d_i - d_j| <= |d_i - c_i| + |d_j - c_j| + |c_i - c_j| with
    c_i = c(z of m_i) and |c_i - c_j| <= s |m_i - m_j| (s the drift's slope): so
    reach = (r + |d - c| / 2) / (1 - s / 2), and only motion relative to the water around a
    drop (at its height) widens its search.
    """
    count = len(radius)
    # Row-major, as cKDTree keeps its points: a tree over all of them holds these, not a copy.
    midpoint, reach = np.empty((count, 3)), np.empty(count)
    if count == 0:
        return midpoint, reach, Drift.constant(np.zeros(3))
    sample = rate[::16]
    drift = Drift.of(origin[::16, 2] + 0.5 * sample[:, 2], sample)
    widen = 1.0 / (1.0 - 0.5 * drift.slope)
    kernels.search_points(origin, rate, radius, drift.height, drift.value, widen, midpoint, reach)
    return midpoint, reach, drift


@dataclass(frozen=True)
class PairList:
    """Verlet's neighbour list (Verlet 1967) of the water: every pair of the search points of
    one step that lie within 2 ``half`` of each other, kept so that later steps can reuse it.

    A later step's drops are matched to the list's rows by particle id (water merged or split
    since, by its parent's; see :meth:`rows`), at most one drop to a row. A drop i whose search
    point m_i lies within drift_i of its listed point p_i once the water's shift since the list,
    C(z) at its height (a :class:`Drift` of slope s), is taken out, and whose reach a_i
    satisfies a_i (1 + s) + drift_i <= ``half``, is *settled*: two settled drops within reach
    (|m_i - m_j| <= a_i + a_j, so their heights differ by at most that) have
    |p_i - p_j| <= |m_i - m_j| (1 + s) + drift_i + drift_j <= 2 half, so the list holds their
    pair, whichever drops the rows were listed for. The rest (strays, and drops born since)
    search the list's trees for their own neighbourhoods. The list's skin is what its half
    exceeds the reach shared by nearly all drops by; it adapts to how long lists serve and how
    many pairs they hold, which changes the work but never the pairs found.

    Attributes:
        points: (M, 3) m, the search points the list was built on.
        half: m, half the list radius.
        pairs: (P, 2) rows of ``points`` within 2 ``half`` of each other.
        parts: the trees over ``points`` (one per slab).
        ids: (M,) the particle ids of the rows.
        table: the row of each particle id from ``low`` on (-1 for ids not listed), if the
            ids span at most :data:`ID_TABLE_SPAN` times the rows; else ``rank``, the rows
            sorted by id, serves a binary search.
        skin: the skin, as a multiple of the shared reach.
        served: steps the list has served (0 on the step that built it or took it over).
        age: steps since the step whose search points it holds (negative before it: a
            successor takes over ahead of its own step).
        retired: the list is not to serve again (so many drops would stray that the next step
            builds a new one beside the motion); it still passes on its skin.
        idle: steps in a row searched with no skin (lists that never served); after
            :data:`PROBE_INTERVAL` of them a list with a skin is tried again.
        end: the last age the list is expected to serve at, as the list before it did.
        prepare: the next step starts building a successor, to take over :data:`LEAD` - 1
            steps on: the list will have reached its ``end`` then, or so many drops would
            stray that it could not serve.
        successor: the list being built in the background to take over when this one wears
            out, or when it reaches its own step; ``launched`` steps ago.
        doubt: steps for which no successor is started, after one whose drops had strayed
            too far by the time it took over (water whose paths its prediction misses).
    """

    points: np.ndarray
    half: float
    pairs: np.ndarray
    parts: tuple[SearchPart, ...]
    ids: np.ndarray
    low: int
    table: np.ndarray | None
    rank: np.ndarray | None
    skin: float
    served: int = 0
    retired: bool = False
    idle: int = 0
    age: int = 0
    end: int = 1 << 30
    prepare: bool = False
    successor: Future | None = None
    launched: int = 0
    doubt: int = 0

    @staticmethod
    def tasks(points: np.ndarray, reach: np.ndarray, ids: np.ndarray, threads: int, skin: float):
        """Independent tasks whose results :meth:`of` assembles into a list over ``points``
        (N, 3) m with reaches ``reach`` (N,) m and particle ``ids`` (N,)."""
        shared = min(float(np.quantile(reach[::16], SHARED_REACH_QUANTILE)), float(reach.max()))
        half = shared * (1.0 + skin)
        return pair_tasks(points, half, threads), half

    @classmethod
    def of(cls, found: list, points: np.ndarray, ids: np.ndarray, half: float, skin: float, idle: int = 0) -> PairList:
        (low, table, rank), parts = _id_index(ids), tuple(found)
        if len(parts) == 1:  # a search of one task: its pairs as they are (no copy to page in)
            pairs = parts[0].pairs
        else:
            pairs = np.concatenate([part.pairs for part in parts]) if parts else np.zeros((0, 2), dtype=np.intp)
        # The list keeps the parts' trees; their pairs are in ``pairs``, not held twice.
        parts = tuple(dataclasses.replace(part, pairs=pairs[:0]) for part in parts)
        return cls(points, half, pairs, parts, ids, low, table, rank, skin, idle=idle)

    def next_skin(self, early: bool = False) -> float:
        """The skin of the list that replaces this one: thinner if this one held many pairs per
        drop (dense water), down to the thinnest of :data:`SKIN_RANGE` (reuse pays most where
        water is dense); thinner down to none if it served at most one step after its own (its
        drops strayed faster than any skin pays for: tall falls, impacts, splits, new drops;
        every step then searches afresh) until a probe after :data:`PROBE_INTERVAL` steps;
        thicker if it served :data:`LONG_SERVICE` steps or more.
        Neither a successor started ``early``, while this list still serves, nor one that took
        over before its own step is judged by the shortness of service."""
        if self.skin == 0:
            return SKIN if self.idle >= PROBE_INTERVAL else 0.0
        short = self.served < 2 and self.age >= self.served and not early  # not a successor taken over early
        if short:
            return 0.0 if self.skin <= SKIN_RANGE[0] else max(SKIN_RANGE[0], 0.5 * self.skin)
        if len(self.pairs) > LIST_PAIRS_PER_POINT * len(self.points):
            return max(SKIN_RANGE[0], 0.5 * self.skin)
        if self.served >= LONG_SERVICE:
            return min(SKIN_RANGE[1], 1.5 * self.skin)
        return self.skin

    def rows(self, ids: np.ndarray, parents: np.ndarray | None = None) -> np.ndarray:
        """(N,) the list row of each particle of ``ids`` (N,), -1 for particles not listed. A
        particle not listed under its own id is looked up under its ``parents`` (N,) id, if
        given: a blob keeps its heavier drop's id as its parent's, and the halves of a split
        their parent's, so water that merged or split since the list was built is matched to
        a listed drop it came from (whose id no particle holds any more)."""
        if ids is self.ids:
            return np.arange(len(ids))
        if self.table is not None:
            rows = np.empty(len(ids), dtype=np.intp)
            kernels.lookup(ids, NO_PARENTS if parents is None else parents, self.low, self.table, rows)
            return rows
        ordered = self.ids[self.rank]

        def listed(keys: np.ndarray) -> np.ndarray:
            where = np.minimum(np.searchsorted(ordered, keys), len(ordered) - 1)
            return np.where(ordered[where] == keys, self.rank[where], -1)

        rows = listed(ids)
        if parents is not None:
            missing = np.flatnonzero(rows < 0)
            rows[missing] = listed(parents[missing])
        return rows

    def view(
        self,
        points: np.ndarray,
        reach: np.ndarray,
        ids: np.ndarray,
        limit: float = STRAY_SHARE,
        parents: np.ndarray | None = None,
    ) -> ListView | None:
        """This step's candidates from the list, for search ``points`` (N, 3) m with ``reach``
        (N,) m of the drops ``ids`` (N,) with ``parents`` (N,) (see :meth:`rows`); None if more
        than a share ``limit`` of them stray."""
        count = len(ids)
        listed_row = self.rows(ids, parents)
        sample = np.flatnonzero(listed_row[::16] >= 0) * 16
        drift = Drift.of(points[sample, 2], points[sample] - self.points[listed_row[sample]])
        row_of = np.full(len(self.points), -1, dtype=np.intp)
        stray = np.zeros(count, dtype=bool)
        # Drifts, and the drops born or knocked off course since the list's own step, grow
        # about linearly with the steps between that step and this one, |a| (a: the age):
        # k steps more make them |a + k| / |a| as many (before its own step they shrink).
        age = self.age
        growth = abs(age + 1) / max(abs(age), 1)
        ahead = abs(age + LEAD) / max(abs(age), 1)
        strays, crossing, further = kernels.settle(
            listed_row,
            points,
            self.points,
            reach,
            drift.height,
            drift.value,
            1.0 + drift.slope,
            self.half,
            growth,
            ahead,
            row_of,
            stray,
        )
        if strays > limit * count:
            return None
        later = round(growth * strays) + crossing - strays
        coming = round(ahead * strays) + further - strays
        return ListView(self, points, reach, drift, row_of, np.flatnonzero(stray), later, coming)


def _id_index(ids: np.ndarray) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(low, table, rank) of :class:`PairList` for the particle ``ids`` (M,) of its rows."""
    if len(ids) == 0:
        return 0, np.zeros(0, dtype=np.intp), None
    low, span = int(ids.min()), int(ids.max() - ids.min()) + 1
    if span > ID_TABLE_SPAN * len(ids):
        return low, None, np.argsort(ids, kind="stable")
    table = np.full(span, -1, dtype=np.intp)
    table[ids - low] = np.arange(len(ids))
    return low, table, None


@dataclass(frozen=True)
class ListView:
    """One step's use of a :class:`PairList`: the settled drops' rows (``row_of``, (M,) the
    step's row of each list row, -1 if not settled), the ``strays`` (S,) rows, and the step's
    search ``points`` and ``reach``; ``drift`` is the water's shift since the list, C(z) at
    each drop's height now;
    ``later`` and ``coming`` the strays expected on the next step and :data:`LEAD` steps on,
    as drifts grow."""

    listed: PairList
    points: np.ndarray
    reach: np.ndarray
    drift: Drift
    row_of: np.ndarray
    strays: np.ndarray
    later: int = 0
    coming: int = 0

    @functools.cached_property
    def stray_tree(self) -> cKDTree:
        """A tree over the strays' search points (built at the first :meth:`near`)."""
        return build_tree(self.points[self.strays])

    def balls(self, centre: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(query, row): a superset of the settled drops j whose search points lie within
        ``reach`` (K,) m plus their own reach a_j of ``centre`` (K, 3) m.

        A settled j has m_j = p_j + C(z_j) + e_j with |e_j| = drift_j and a_j (1 + s) +
        drift_j <= half (s: the drift's slope), so |m_j - x| <= rho + a_j puts its listed point
        p_j within rho (1 + s) + half of x - C(z_x): those are asked of the list's trees."""
        queries, rows = [np.zeros(0, dtype=np.intp)], [np.zeros(0, dtype=np.intp)]
        drift = self.drift
        shifted = centre - drift.at(centre[:, 2])
        radius = reach * (1.0 + drift.slope) + self.listed.half
        for part in self.listed.parts:
            k, local = within(part.tree, shifted, radius)
            found = self.row_of[local if part.rows is None else part.rows[local]]
            queries.append(k[found >= 0])
            rows.append(found[found >= 0])
        return np.concatenate(queries), np.concatenate(rows)

    def pairs(self) -> np.ndarray:
        """(P, 2) pairs (i < j, sorted) within reach: the listed pairs of settled drops, the
        strays' pairs with settled drops (from the trees) and with each other."""
        listed = np.empty((len(self.listed.pairs), 2), dtype=np.intp)
        found = [listed[: kernels.listed_within(self.listed.pairs, self.row_of, self.points, self.reach, listed)]]
        strays = self.strays
        if len(strays):
            k, rows = self.balls(self.points[strays], self.reach[strays])
            pairs = np.column_stack([strays[k], rows])
            found.append(pairs[: kernels.keep_pairs(pairs, self.points, self.reach, EVERY, True)])
            if len(strays) > 1:
                found.append(strays[candidate_pairs(self.points[strays], self.reach[strays])])
        return unique_pairs(np.concatenate(found))

    def near(self, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """(Q, 2) (k, row): drops whose search point lies within ``reach`` (K,) m plus their
        own reach of ``points`` (K, 3) m (see :meth:`balls`)."""
        k, rows = self.balls(points, reach)
        found = [np.column_stack([k, rows])]
        strays = self.strays
        if len(strays):
            q, local = within(self.stray_tree, points, reach + float(self.reach[strays].max()))
            found.append(np.column_stack([q, strays[local]]))
        found = np.concatenate(found)
        return distinct_rows(found[:, 0], found[:, 1])


class PairSearch:
    """The step's search for pairs of water drops that can touch, on straight paths
    x(t) = origin + t rate over the step's fraction t in [0, 1], through a :class:`PairList`.

    The list of the previous step serves while few drops stray from it. A new list is built
    on the step's actual paths, or, for a large search on several threads, on the drops'
    *predicted* (drag-free) paths: while the water actually moves (:meth:`beside`), or, before
    the serving list wears out, for a step :data:`LEAD` steps ahead, in the background while
    the steps between go on. The actual paths then differ from the listed ones by a small
    drift, as on any later step. :meth:`candidates` returns the candidate pairs; later contact
    rounds ask which drops lie near a path that changed (:meth:`near`). Results do not depend
    on the thread count, on whether a list was reused, predicted or built in the background,
    or on its skin.
    """

    def __init__(self, enabled: bool = True, *, threads: int = 1, listed: PairList | None = None):
        self.enabled = enabled
        self.threads = threads
        listed = listed if enabled else None
        self._successor, self._launched = (None, 0) if listed is None else (listed.successor, listed.launched)
        self.listed = listed
        # A successor takes over at its own step, or a step before it once the list is
        # expected to wear out; one two steps younger lets the worn list serve on until its
        # strays are too many (see candidates); a still younger one waits while a list is built
        # beside the motion.
        self._retired = listed is not None and listed.retired
        self._view: ListView | None = None
        self._view_failed = self._taken_over = False
        self._drift = Drift.constant(np.zeros(3))
        self._doubt = 0 if listed is None else max(listed.doubt - 1, 0)
        if self._successor is not None and self._launched >= LEAD - (1 if self._retired else 0):
            self._take_over()
        elif self._successor is not None and self._launched >= LEAD - 2:
            self._retired = False

    def _take_over(self) -> PairList:
        """The successor list (waited for) becomes the list; it holds the search points of the
        step :data:`LEAD` steps after the one that launched it."""
        end = self._end()
        self.listed = dataclasses.replace(self._successor.result(), age=self._launched - LEAD, end=end)
        self._successor, self._retired, self._taken_over = None, False, True
        return self.listed

    def _end(self) -> int:
        """The last age a list taking over now is expected to serve at: the age this list
        served to (the last before now if it is worn out, else at least now)."""
        listed = self.listed
        if listed is None:
            return PairList.end
        return listed.age - 1 if self._retired or self._view_failed else max(listed.age, listed.end)

    def _build(self, points: np.ndarray, reach: np.ndarray, ids: np.ndarray, beside=None) -> PairList:
        """A new list over ``points`` (N, 3) m with ``reach`` (N,) m of the drops ``ids`` (N,),
        its tree work run on the threads beside the task ``beside`` (the motion), if given."""
        ids = ids.copy()
        skin, idle = self._skin(len(ids))
        end = self.listed.end if self._taken_over else self._end()  # a successor that failed knows the end
        tasks, half = PairList.tasks(points, reach, ids, self.threads, skin)
        found = parallel.run_all(tasks if beside is None else [beside, *tasks], self.threads)
        listed = PairList.of(found if beside is None else found[1:], points, ids, half, skin, idle)
        self.listed = dataclasses.replace(listed, end=end)
        self._retired = False  # a successor on its way stays: it succeeds this list
        return self.listed

    def _skin(self, count: int, early: bool = False) -> tuple[float, int]:
        """Skin and idle count of a new list over ``count`` drops (see :meth:`PairList.next_skin`)."""
        if count < LIST_POINTS:
            return 0.0, 0
        if self.listed is None:
            return SKIN, 0
        skin = self.listed.next_skin(early)
        return skin, (self.listed.idle + 1 if skin == 0 else 0)

    def beside(
        self,
        motion: Callable[[], None],
        flight: Flight,
        radius: np.ndarray,
        ids: np.ndarray,
        gravity: np.ndarray,
        dt: float,
    ):
        """Run ``motion``. A large search on several threads meanwhile builds a list on the
        drag-free paths of the ``flight`` (its drops start at ``flight.start`` with
        ``flight.velocity`` from step fraction ``flight.begin``), of ``radius`` (C,) m and
        ``ids`` (C,): for this step if there is no list to reuse, or, if the list is wearing
        out, in the background for the step :data:`LEAD` steps on."""
        count = flight.count
        if not self.enabled or not in_slabs(count, self.threads):
            motion()
            return
        if self.listed is not None and self.listed.prepare and self._successor is None:
            # Lists live short here: the one built now gets its successor on its way at once.
            self._successor, self._launched = self._launch(flight, radius[:count], ids[:count], gravity, dt), 0
        if self.listed is not None and not self._retired:
            motion()
            return
        points, reach = _predicted(flight, radius[:count], gravity, dt, 0)
        self._build(points, reach, ids[:count], beside=motion)

    def _launch(self, flight: Flight, radius: np.ndarray, ids: np.ndarray, gravity: np.ndarray, dt: float) -> Future:
        """Start building, in the background, a list on the drops' search points :data:`LEAD`
        steps on, as their drag-free paths predict them."""
        # Nothing writes a flight's launch values after emission; the step compacts the rest.
        ids, radius = ids.copy(), radius.copy()
        skin, idle = self._skin(len(ids), early=True)

        def build() -> PairList:
            points, reach = _predicted(flight, radius, gravity, dt, LEAD)
            # The step's own tasks keep the other threads; the background thread searches alone.
            tasks, half = PairList.tasks(points, reach, ids, max(self.threads - 1, 1), skin)
            return PairList.of([task() for task in tasks], points, ids, half, skin, idle)

        return parallel.background(build)

    def candidates(
        self,
        origin: np.ndarray,
        rate: np.ndarray,
        radius: np.ndarray,
        ids: np.ndarray,
        parents: np.ndarray | None = None,
    ) -> np.ndarray:
        """(P, 2) pairs (i < j, sorted) of drops whose spheres can touch on the actual paths
        ``origin`` + t ``rate`` (both (N, 3) m), t in [0, 1]; ``radius`` (N,) m, ``ids`` (N,),
        and their ``parents`` (N,) ids, if given (a drop born of a merge or a split since a
        list was built then reuses the list under its parent's id)."""
        if not self.enabled or len(radius) < 2:
            self.listed, self._view, self._successor = None, None, None
            return np.zeros((0, 2), dtype=np.intp)
        points, reach, self._drift = search_points(origin, rate, radius)
        # A successor that has just taken over serves whatever its strays: it is the newest list.
        limit = 1.0 if self._taken_over else STRAY_SHARE
        listed = None if self._retired else self.listed
        view = None if listed is None else listed.view(points, reach, ids, limit, parents)
        self._view_failed = view is None
        if view is None and self._successor is not None and self._launched >= LEAD - 2:
            # A successor at most two steps from its own step serves if few enough stray (a
            # younger one would have its drops' motion of more steps ahead to make up).
            view = self._take_over().view(points, reach, ids, 2 * STRAY_SHARE, parents)
            self._doubt = PROBE_INTERVAL if view is None else 0  # predictions fail here: pause them
        if view is None:
            listed = self._build(points, reach, ids)
            view = listed.view(points, reach, listed.ids, limit=1.0)
        self._view = view
        return view.pairs()

    def kept(self) -> PairList | None:
        """The list for the next step: this one, one step older, unless so many drops are
        expected to stray that the next step would rebuild it anyway (it then builds one
        beside the motion, or takes over the successor being built)."""
        view = self._view
        if view is None or len(view.reach) < LIST_POINTS:
            return None
        listed, limit = self.listed, STRAY_SHARE * len(view.reach)
        return dataclasses.replace(
            listed,
            served=listed.served + 1,
            age=listed.age + 1,
            retired=listed.skin == 0 or view.later > limit,
            prepare=listed.skin > 0
            and self._doubt == 0
            and (listed.age + LEAD - 1 >= listed.end or view.coming > limit),
            doubt=self._doubt,
            successor=self._successor,
            launched=self._launched + 1,
        )

    def near(self, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """(Q, 2) (k, row): drops ``row`` of the search whose path can come within ``reach``
        (K,) m of ``points`` (K, 3) m, where ``points`` are in the search's frame (see
        :meth:`frame`). A superset: the caller tests the touch exactly."""
        if self._view is None or len(points) == 0:
            return np.zeros((0, 2), dtype=np.intp)
        return self._view.near(points, reach)

    def frame(self, origin: np.ndarray, rate: np.ndarray, begin: np.ndarray, radius: np.ndarray):
        """Centres (K, 3) m and reaches (K,) m of the path parts origin + t rate, t in
        [begin, 1], in the search's frame: the search points are path midpoints and every
        drop's path stays within its reach of its midpoint once the common motion is taken
        out. Two parts can touch only if their centres are closer than the sum of reaches.

        With c = c(z of the part's own midpoint s) and the drift's slope s_c, the part in the
        search's frame, x(t) - (t - 1/2) c, runs within (1 - begin) / 2 |rate - c| of
        centre = s - begin c / 2; taking c for the other drop's c_j costs at most
        s_c (|centre - m_j| + begin |c| / 2) / 2, hence the reach
        (r + (1 - begin) |rate - c| / 2 + s_c begin |c| / 4) / (1 - s_c / 2)."""
        drift = self._drift
        own = origin + (0.5 * (1.0 + begin))[:, None] * rate
        common = drift.at(own[:, 2])
        centre = own - (0.5 * begin)[:, None] * common
        reach = radius + 0.5 * (1.0 - begin) * vec.norm(rate - common)
        if drift.slope > 0:
            reach += (0.25 * drift.slope) * begin * vec.norm(common)
            reach /= 1.0 - 0.5 * drift.slope
        return centre, reach


def _predicted(flight: Flight, radius: np.ndarray, gravity: np.ndarray, dt: float, ahead: int):
    """Search points (C, 3) m and reaches (C,) m of the step ``ahead`` steps on (0: this one)
    as the drag-free paths of the ``flight`` predict them: its drops start at ``flight.start``
    with ``flight.velocity`` from step fraction ``flight.begin`` and fall x0 + v s + g s^2 / 2
    (s counted from their start). Paths are straight over the step's fraction t in [0, 1]:
    this step's, for drops launched during it, is its chord extended back to t = 0."""
    count = flight.count
    start, begin, velocity = flight.start[:count], flight.begin[:count], flight.velocity[:count]
    if ahead:
        lag = (ahead - begin) * dt  # from each drop's start to the start of that step
        rate = velocity * dt + (dt * (lag + 0.5 * dt))[:, None] * gravity
        origin = start + velocity * lag[:, None] + (0.5 * lag * lag)[:, None] * gravity
        return search_points(origin, rate, radius)[:2]
    rate = velocity * dt
    rate += (0.5 * dt * dt) * gravity
    origin = start
    late = np.flatnonzero(begin)  # a shorter fall: v dt + g dt^2 (1 - begin) / 2 per step
    if len(late):
        rate[late] -= (0.5 * dt * dt) * begin[late, None] * gravity
        origin = start.copy()
        origin[late] -= begin[late, None] * rate[late]
    return search_points(origin, rate, radius)[:2]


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
    counts = np.empty(len(points), dtype=np.int64)
    along = (vec.along(points, axis / size) for axis, size in ((direction, depth), (u, width), (v, width)))
    kernels.cell_counts(*along, counts)
    return counts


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
    if values.shape[1] == 3 and float(np.prod(shape.astype(float))) <= max(8 * len(points), 1 << 22):
        mean = np.empty((len(query), 3))
        kernels.cell_means(query, points, values, size, origin.astype(np.int64), shape, mean)
        return mean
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
    return stable_argsort(code)


def stable_argsort(keys: np.ndarray) -> np.ndarray:
    """``np.argsort(keys, kind="stable")`` for integer ``keys`` (N,) with few ties, a quarter
    of the time: numpy's SIMD sort (not stable), then each run of equal keys put back in index
    order."""
    order = np.argsort(keys)
    ranked = keys[order]
    tie = np.flatnonzero(ranked[1:] == ranked[:-1])
    if len(tie):
        tied = np.zeros(len(keys), dtype=bool)
        tied[tie] = tied[tie + 1] = True
        rows = order[tied]  # grouped by key, the groups in key order
        order[tied] = rows[np.lexsort((rows, keys[rows]))]
    return order
