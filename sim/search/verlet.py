"""Verlet's neighbour list (Verlet 1967) of the water, and one step's use of it.

A list holds every pair of one step's search points within 2 ``half`` of each other. A later
step's drops are matched to its rows by particle id; a drop whose search point has drifted
little enough from its listed one, once the water's common motion since is taken out, is
*settled*, and two settled drops within reach are in the list. The rest (strays, and drops
born since) search the list's trees for their own neighbourhoods.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from sim.jit import B1, F1, F2, I1, I2, UniTuple, float64, int64, kernel, void
from sim.search.drift import Drift, drift_component, knot
from sim.search.policy import DEFAULT, SearchPolicy
from sim.search.trees import (
    EVERY,
    SearchPart,
    build_tree,
    candidate_pairs,
    distinct_rows,
    keep_pairs,
    pair_tasks,
    sample_quantile,
    unique_pairs,
    within,
)
from sim.search.trees import _within_reach as within_reach

#: ``parents`` of :func:`lookup` when drops are looked up by their own ids only.
NO_PARENTS = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class PairList:
    """Every pair of the search points of one step that lie within 2 ``half`` of each other.

    A later step's drops are matched to the list's rows by particle id (water merged or split
    since, by its parent's; see :meth:`rows`), at most one drop to a row. A drop i whose search
    point m_i lies within drift_i of its listed point p_i once the water's shift since the list,
    C(z) at its height (a :class:`Drift` of slope s), is taken out, and whose reach a_i
    satisfies a_i (1 + s) + drift_i <= ``half``, is *settled*: two settled drops within reach
    (|m_i - m_j| <= a_i + a_j, so their heights differ by at most that) have
    |p_i - p_j| <= |m_i - m_j| (1 + s) + drift_i + drift_j <= 2 half, so the list holds their
    pair, whichever drops the rows were listed for. The list's skin is what its half exceeds
    the reach shared by nearly all drops by: it changes the work but never the pairs found.

    Attributes:
        points: (M, 3) m, the search points the list was built on.
        half: m, half the list radius.
        pairs: (P, 2) rows of ``points`` within 2 ``half`` of each other.
        parts: the trees over ``points`` (one per slab).
        ids: (M,) the particle ids of the rows.
        skin: the skin, as a multiple of the shared reach.
        id_table_span: ``policy.id_table_span`` (see :attr:`index`).
    """

    points: np.ndarray
    half: float
    pairs: np.ndarray
    parts: tuple[SearchPart, ...]
    ids: np.ndarray
    skin: float
    id_table_span: int = DEFAULT.id_table_span

    @functools.cached_property
    def index(self) -> tuple[int, np.ndarray | None, np.ndarray | None]:
        """(low, table, rank): the row of each particle id from ``low`` on in ``table`` (-1 for
        ids not listed), if the ids span at most ``id_table_span`` times the rows; else
        ``rank``, the rows sorted by id, serves a binary search. A list with a skin builds it
        with itself (beside the motion or in the background: it is to serve later steps); a
        list without one serves only the step that built it, whose drops are its rows, and
        builds it only if asked."""
        return _id_index(self.ids, self.id_table_span)

    @property
    def table(self) -> np.ndarray | None:
        return self.index[1]

    @property
    def rank(self) -> np.ndarray | None:
        return self.index[2]

    @staticmethod
    def tasks(points: np.ndarray, reach: np.ndarray, threads: int, skin: float, policy: SearchPolicy = DEFAULT):
        """Independent tasks whose results :meth:`of` assembles into a list over ``points``
        (N, 3) m with reaches ``reach`` (N,) m, and the list's half radius."""
        shared = min(sample_quantile(reach, policy.shared_reach_quantile), float(reach.max()))
        half = shared * (1.0 + skin)
        return pair_tasks(points, half, threads, policy), half

    @classmethod
    def of(
        cls, found: list, points: np.ndarray, ids: np.ndarray, half: float, skin: float, policy: SearchPolicy = DEFAULT
    ) -> PairList:
        parts = tuple(found)
        if len(parts) == 1:  # a search of one task: its pairs as they are (no copy to page in)
            pairs = parts[0].pairs
        else:
            pairs = np.concatenate([part.pairs for part in parts]) if parts else np.zeros((0, 2), dtype=np.intp)
        # The list keeps the parts' trees; their pairs are in ``pairs``, not held twice.
        parts = tuple(replace(part, pairs=pairs[:0]) for part in parts)
        listed = cls(points, half, pairs, parts, ids, skin, policy.id_table_span)
        if skin > 0:
            listed.index  # noqa: B018 (built now, on the thread that builds the list)
        return listed

    def rows(self, ids: np.ndarray, parents: np.ndarray | None = None) -> np.ndarray:
        """(N,) the list row of each particle of ``ids`` (N,), -1 for particles not listed. A
        particle not listed under its own id is looked up under its ``parents`` (N,) id, if
        given: a blob keeps its heavier drop's id as its parent's, and the halves of a split
        their parent's, so water that merged or split since the list was built is matched to
        a listed drop it came from (whose id no particle holds any more)."""
        if ids is self.ids:
            return np.arange(len(ids))
        low, table, rank = self.index
        if table is not None:
            rows = np.empty(len(ids), dtype=np.intp)
            lookup(ids, NO_PARENTS if parents is None else parents, low, table, rows)
            return rows
        assert rank is not None
        ordered = self.ids[rank]

        def listed(keys: np.ndarray) -> np.ndarray:
            where = np.minimum(np.searchsorted(ordered, keys), len(ordered) - 1)
            return np.where(ordered[where] == keys, rank[where], -1)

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
        age: int = 0,
        limit: float = 1.0,
        parents: np.ndarray | None = None,
        policy: SearchPolicy = DEFAULT,
    ) -> ListView | None:
        """This step's candidates from the list, for search ``points`` (N, 3) m with ``reach``
        (N,) m of the drops ``ids`` (N,) with ``parents`` (N,) (see :meth:`rows`), ``age``
        steps after the list's own step; None if more than a share ``limit`` of them stray."""
        count = len(ids)
        listed_row = self.rows(ids, parents)
        sample = np.flatnonzero(listed_row[::16] >= 0) * 16
        drift = Drift.of(points[sample, 2], points[sample] - self.points[listed_row[sample]], policy)
        row_of = np.full(len(self.points), -1, dtype=np.intp)
        stray = np.zeros(count, dtype=bool)
        # Drifts, and the drops born or knocked off course since the list's own step, grow
        # about linearly with the steps between that step and this one, |a| (a: the age):
        # k steps more make them |a + k| / |a| as many (before its own step they shrink).
        growth = abs(age + 1) / max(abs(age), 1)
        ahead = abs(age + policy.lead) / max(abs(age), 1)
        strays, crossing, further = settle(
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
        return ListView(self, points, reach, drift, row_of, np.flatnonzero(stray), later, coming, policy)


def _id_index(ids: np.ndarray, table_span: int) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(low, table, rank) of :attr:`PairList.index` for the particle ``ids`` (M,) of its rows,
    a table if they span at most ``table_span`` times the rows."""
    if len(ids) == 0:
        return 0, np.zeros(0, dtype=np.intp), None
    low, span = int(ids.min()), int(ids.max() - ids.min()) + 1
    if span > table_span * len(ids):
        return low, None, np.argsort(ids, kind="stable")
    table = np.full(span, -1, dtype=np.intp)
    table[ids - low] = np.arange(len(ids))
    return low, table, None


@dataclass(frozen=True)
class ListView:
    """One step's use of a :class:`PairList`: the settled drops' rows (``row_of``, (M,) the
    step's row of each list row, -1 if not settled), the ``strays`` (S,) rows, and the step's
    search ``points`` and ``reach``; ``drift`` is the water's shift since the list, C(z) at
    each drop's height now; ``later`` and ``coming`` the strays expected on the next step and
    ``policy.lead`` steps on, as drifts grow."""

    listed: PairList
    points: np.ndarray
    reach: np.ndarray
    drift: Drift
    row_of: np.ndarray
    strays: np.ndarray
    later: int = 0
    coming: int = 0
    policy: SearchPolicy = DEFAULT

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
            assert part.tree is not None
            k, local = within(part.tree, shifted, radius, self.policy)
            found = self.row_of[local if part.rows is None else part.rows[local]]
            queries.append(k[found >= 0])
            rows.append(found[found >= 0])
        return np.concatenate(queries), np.concatenate(rows)

    def pairs(self) -> np.ndarray:
        """(P, 2) pairs (i < j, sorted) within reach: the listed pairs of settled drops, the
        strays' pairs with settled drops (from the trees) and with each other."""
        listed = np.empty((len(self.listed.pairs), 2), dtype=np.intp)
        found = [listed[: listed_within(self.listed.pairs, self.row_of, self.points, self.reach, listed)]]
        strays = self.strays
        if len(strays):
            k, rows = self.balls(self.points[strays], self.reach[strays])
            pairs = np.column_stack([strays[k], rows])
            found.append(pairs[: keep_pairs(pairs, self.points, self.reach, EVERY, True)])
            if len(strays) > 1:
                found.append(strays[candidate_pairs(self.points[strays], self.reach[strays], policy=self.policy)])
        return unique_pairs(np.concatenate(found))

    def near(self, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """(Q, 2) (k, row): drops whose search point lies within ``reach`` (K,) m plus their
        own reach of ``points`` (K, 3) m (see :meth:`balls`)."""
        k, rows = self.balls(points, reach)
        found = [np.column_stack([k, rows])]
        strays = self.strays
        if len(strays):
            q, local = within(self.stray_tree, points, reach + float(self.reach[strays].max()), self.policy)
            found.append(np.column_stack([q, strays[local]]))
        joined = np.concatenate(found)
        return distinct_rows(joined[:, 0], joined[:, 1])


@kernel(UniTuple(int64, 3)(I1, F2, F2, F1, F1, F2, float64, float64, float64, float64, I1, B1))
def settle(listed_row, points, listed_points, reach, height, value, widen, half, growth, ahead, row_of, stray):
    """Sort this step's drops into settled and strays against a :class:`PairList`: drop r,
    listed as row ``listed_row[r]`` (-1 if new), is settled if reach_r widen + drift_r <=
    ``half``, drift_r = |points_r - listed_points_row - C(z_r)| with C the drift since the
    list (knots ``height``, ``value``) at the drop's height, and no earlier drop has settled
    on that row (two halves of a split may be listed as their parent); then
    ``row_of[row] = r`` (``row_of`` holds -1 on entry), else ``stray[r]`` is set. Returns the
    number of strays now, and the numbers there would be with every drift ``growth`` and
    ``ahead`` times longer."""
    strays = later = further = 0
    for r in range(len(listed_row)):
        row = listed_row[r]
        if row >= 0:
            j, f = knot(points[r, 2], height)
            d0 = points[r, 0] - listed_points[row, 0] - drift_component(j, f, value, 0)
            d1 = points[r, 1] - listed_points[row, 1] - drift_component(j, f, value, 1)
            d2 = points[r, 2] - listed_points[row, 2] - drift_component(j, f, value, 2)
            drift = (d0 * d0 + d1 * d1 + d2 * d2) ** 0.5
            own = reach[r] * widen
            if own + drift <= half and row_of[row] < 0:
                row_of[row] = r
                # Counted without branches: which drops cross is as good as random.
                later += own + growth * drift > half
                further += own + ahead * drift > half
                continue
        stray[r] = True
        strays += 1
    return strays, strays + later, strays + further


@kernel(int64(I2, I1, F2, F1, I2))
def listed_within(pairs, row_of, points, reach, out) -> int:
    """The listed ``pairs`` (P, 2) of list rows whose drops are both settled (``row_of`` >= 0)
    and within reach of each other, written to ``out`` as this step's rows (i < j) in list
    order; returns how many."""
    found = 0
    for k in range(len(pairs)):
        i, j = row_of[pairs[k, 0]], row_of[pairs[k, 1]]
        if i >= 0 and j >= 0 and within_reach(points, reach, i, j):
            out[found, 0], out[found, 1] = min(i, j), max(i, j)
            found += 1
    return found


@kernel(void(I1, I1, int64, I1, I1))
def lookup(ids, parents, low, table, out) -> None:
    """``out[r] = table[ids[r] - low]`` where that lies inside ``table`` and is a row (>= 0),
    else the same for ``parents[r]`` (if ``parents`` is not empty), else -1."""
    size = len(table)
    aliased = len(parents) > 0
    for r in range(len(ids)):
        k = ids[r] - low
        row = table[k] if 0 <= k < size else -1
        if row < 0 and aliased:
            k = parents[r] - low
            row = table[k] if 0 <= k < size else -1
        out[r] = row
