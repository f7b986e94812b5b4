"""The swept particle-solid tests: each particle's earliest contact with any solid over its
move, so that nothing tunnels.

A particle of radius r touches a sphere of radius R when its centre reaches R + r, and a plane
or triangle when its centre comes within r of it (the surface seen shifted towards the
particle by r). Planes are one-sided; rectangles, polygons and meshes are two-sided. The
inner loops are compiled passes (a drop against a triangle is a handful of flops; in numpy a
chain of gathers as long as the candidate list) that do the numpy expressions documented on
each, in the same order; loops run in candidate order, so ties go to the first candidate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import vec
from sim.jit import B1, F1, F2, I1, float64, helper, int64, kernel, void
from sim.search import build_tree
from sim.solids.compiled import Solids, TriangleGroup
from sim.solids.pool import pool_hits
from sim.vec import einsum_dot

#: Distance (m) a particle is left off a surface after contact.
CONTACT_GAP = 1e-6


@dataclass(frozen=True)
class Hits:
    """The earliest contact of each particle that touches a solid during its move:
    ``rows`` (K,) ascending particle indices, ``fraction`` (K,) of the path travelled at
    contact, unit ``normal`` (K, 3) facing the particle, ``solid`` (K,) index, ``contact``
    (K, 3) centre position at contact (m)."""

    rows: np.ndarray
    fraction: np.ndarray
    normal: np.ndarray
    solid: np.ndarray
    contact: np.ndarray


class _Candidates:
    """Collects candidate contacts from every solid; keeps each particle's earliest. Each
    offer is of one solid (or group), its rows ascending and distinct (it hits a drop once)."""

    def __init__(self) -> None:
        self.parts: list[tuple] = []

    def offer(
        self, index: np.ndarray, fraction: np.ndarray, normal: np.ndarray, solid: int, contact: np.ndarray
    ) -> None:
        if len(index):
            self.parts.append((index, fraction, normal, int(solid), contact))

    def earliest(self) -> Hits:
        if not self.parts:
            empty = np.zeros(0)
            return Hits(
                np.zeros(0, dtype=np.intp), empty, np.zeros((0, 3)), np.zeros(0, dtype=np.int32), np.zeros((0, 3))
            )
        if len(self.parts) == 1:  # one solid's hits: rows already ascending and distinct
            index, fraction, normal, solid, contact = self.parts[0]
            return Hits(index, fraction, normal, np.full(len(index), solid, dtype=np.int32), contact)
        # Each row's earliest offer, the first offered among equal fractions (a NaN fraction
        # only where nothing else was offered): one compiled pass over each offer, no sort.
        rows = max(int(part[0].max()) for part in self.parts) + 1
        best, taken, solid = np.full(rows, np.nan), np.zeros(rows, dtype=bool), np.empty(rows, dtype=np.int64)
        normal, contact = np.empty((rows, 3)), np.empty((rows, 3))
        for part in self.parts:
            keep_earliest(*part, best, taken, solid, normal, contact)
        hit = np.flatnonzero(taken)
        return Hits(hit, best[hit], normal[hit], solid[hit].astype(np.int32), contact[hit])


@kernel(void(I1, F1, F2, int64, F2, F1, B1, I1, F2, F2))
def keep_earliest(index, fraction, normal, solid, contact, best, taken, best_solid, best_normal, best_contact) -> None:
    """Offers the contacts of rows ``index`` (K,) with one ``solid`` at step ``fraction`` (K,):
    row i takes an offer if it has none yet (``taken[i]`` false), if the offer is earlier
    than ``best[i]``, or if ``best[i]`` is NaN and the offer is not; then the offer's
    fraction, solid, ``normal`` and ``contact`` (K, 3) are its ``best``."""
    for k in range(len(index)):
        i = index[k]
        f, held = fraction[k], best[i]
        if not taken[i] or f < held or (np.isnan(held) and not np.isnan(f)):
            taken[i] = True
            best[i], best_solid[i] = f, solid
            for d in range(3):
                best_normal[i, d] = normal[k, d]
                best_contact[i, d] = contact[k, d]


def _spheres(solids: Solids, start: np.ndarray, path: np.ndarray, radius: np.ndarray, hits: _Candidates) -> None:
    """Each sphere's hits, in one compiled pass over the moves (:func:`sphere_hits`)."""
    count = len(radius)
    rows, fraction = np.empty(count, dtype=np.intp), np.empty(count)
    normal, contact = np.empty((count, 3)), np.empty((count, 3))
    for center, sphere_radius, solid in zip(solids.sphere_center, solids.sphere_radius, solids.sphere_solid):
        found = sphere_hits(start, path, radius, center, float(sphere_radius), rows, fraction, normal, contact)
        if found:  # copied out, so that the scratch serves the next sphere and is freed with the call
            rows_hit, fraction_hit, contact_hit = rows[:found].copy(), fraction[:found].copy(), contact[:found].copy()
            hits.offer(rows_hit, fraction_hit, normal[:found].copy(), solid, contact_hit)


def _planes(solids: Solids, start: np.ndarray, path: np.ndarray, radius: np.ndarray, hits: _Candidates) -> None:
    """Each plane's hits, in one compiled pass over the moves (:func:`sim.plane_hits`)."""
    count = len(radius)
    rows, fraction, contact = np.empty(count, dtype=np.intp), np.empty(count), np.empty((count, 3))
    for point, normal, solid in zip(solids.plane_point, solids.plane_normal, solids.plane_solid):
        found = plane_hits(start, path, radius, float(point @ normal), normal, rows, fraction, contact)
        if found:
            # Copied out, so that the scratch serves the next plane and is freed with the call.
            normals = np.broadcast_to(normal, (found, 3)).copy()
            hits.offer(rows[:found].copy(), fraction[:found].copy(), normals, solid, contact[:found].copy())


def near_group(group: TriangleGroup, start: np.ndarray, path: np.ndarray, margin: float, active) -> np.ndarray:
    """Rows among ``active`` whose swept box (``start`` to ``start`` + ``path``, (N, 3) m, grown
    by ``margin`` m) overlaps the group's bounding box."""
    rows = np.empty(len(start), dtype=np.intp)
    return rows[: near_box(start, path, margin, group.low.min(axis=0), group.high.max(axis=0), active, rows)]


def tree_candidates(group: TriangleGroup, centre: np.ndarray, rows: np.ndarray, extra: float):
    """(row, triangle) pairs of a large group: the triangles whose centroid lies within their
    size class's reach plus ``extra`` m of a ``centre`` (K, 3) m of ``rows`` (K,)."""
    found = build_tree(centre)
    drops, triangles = [np.zeros(0, dtype=np.intp)], [np.zeros(0, dtype=np.intp)]
    for part in group.trees:
        pairs = found.sparse_distance_matrix(part.tree, part.reach + extra, output_type="ndarray")
        drops.append(rows[pairs["i"]])
        triangles.append(part.triangles[pairs["j"]])
    return np.concatenate(drops), np.concatenate(triangles)


def _triangles(solids: Solids, start, path, radius, hits: _Candidates, active) -> None:
    """Each drop's earliest hit on each solid made of triangles (see :func:`sim.sweep_boxes`)."""
    n = len(start)
    margin = float(radius.max(initial=0.0))
    best, chosen = np.full(n, np.inf), np.full(n, -1, dtype=np.int64)
    normal, contact = np.empty((n, 3)), np.empty((n, 3))
    for group in solids.triangle_groups:
        near = near_group(group, start, path, margin, active)
        if len(near) == 0:
            continue
        geometry = (group.a, group.normal, group.dual1, group.dual2)
        boxes = (group.low, group.high)
        if group.grid is None:
            sweep_boxes(near, start, path, radius, margin, *geometry, *boxes, best, chosen, normal, contact)
        else:
            grid = group.grid
            cells = (grid.origin, grid.size, grid.cells, grid.first, grid.members, grid.large)
            seen = np.full(len(group.a), -1, dtype=np.int64)
            sweep_grid(
                near, start, path, radius, margin, *geometry, *boxes, *cells, seen, best, chosen, normal, contact
            )
        hit = near[np.isfinite(best[near])]
        if len(hit):
            hits.offer(hit, best[hit], normal[hit], group.solid, contact[hit])
            best[hit], chosen[hit] = np.inf, -1


def first_hits(
    solids: Solids,
    start: np.ndarray,
    path: np.ndarray,
    radius: np.ndarray,
    *,
    span: tuple = (0.0, 1.0),
) -> Hits:
    """Earliest contact of each particle moving from ``start`` by ``path`` (N, 3) m with
    ``radius`` (N,) m. ``span``: the step fractions at which the moves begin and end (numbers
    or (N,) arrays; the whole step by default), where the moving solids are met
    (:mod:`sim.solids.motion`)."""
    n = len(start)
    found = _Candidates()
    if n == 0 or solids.count == 0:
        return found.earliest()
    active = np.ones(n, dtype=bool)  # the movers' and triangle groups' broad phases take a mask
    if solids.movers:
        tau0, tau1 = (np.broadcast_to(np.asarray(s, dtype=float), (n,)) for s in span)
        _moving(solids, start, path, radius, active, tau0, tau1, found)
    # Spheres, planes and pools test every row in one compiled pass each; offers keep this
    # order, which settles ties.
    if len(solids.sphere_solid):
        _spheres(solids, start, path, radius, found)
    if len(solids.plane_solid):
        _planes(solids, start, path, radius, found)
    if solids.triangle_groups:
        _triangles(solids, start, path, radius, found, active)
    for standing in solids.standing:
        rows, fraction, normal, contact = pool_hits(standing, start, path, radius)
        found.offer(rows, fraction, normal, standing.basin.solid, contact)
    return found.earliest()


def _moving(solids: Solids, start, path, radius, active, tau0, tau1, found: _Candidates) -> None:
    """Each drop's earliest hit on each moving solid: its moves (from ``start`` by ``path``
    over step fractions ``tau0`` .. ``tau1``) carried into the solids' frames at both ends, in
    one pass over every (drop, solid) pair that may meet, and swept there as chords against
    the solids' own geometry (:mod:`sim.solids.motion`); the contacts carried back."""
    near = list(movers_near(solids.frames, start, path, radius, active))
    if not near:
        return
    frames = solids.frames
    rows = np.concatenate([r for _, r in near])
    which = np.concatenate([np.full(len(r), k) for k, r in near])
    p, t0, t1 = len(rows), tau0[rows], tau1[rows]
    ends = frames.to_body(np.concatenate([start[rows], start[rows] + path[rows]]), np.r_[which, which], np.r_[t0, t1])
    begin, chord = ends[:p], ends[p:] - ends[:p]
    small = solids.mover_triangles
    batched = _small_movers_hits(small, which, begin, chord, radius[rows]) if small is not None else None
    pairs, fraction, normal, contact, lo = [], [], [], [], 0
    for k, mine in near:
        hi = lo + len(mine)
        if batched is not None and small.count[k] > 0:  # swept with the other small ones, above
            best, hit_normal, hit_contact = batched
            hit = lo + np.flatnonzero(np.isfinite(best[lo:hi]))
            pairs.append(hit)
            fraction.append(best[hit])
            normal.append(hit_normal[hit])
            contact.append(hit_contact[hit])
        else:
            hits = first_hits(solids.movers[k].body, begin[lo:hi], chord[lo:hi], radius[mine])
            pairs.append(lo + hits.rows)
            fraction.append(hits.fraction)
            normal.append(hits.normal)
            contact.append(hits.contact)
        lo = hi
    pair = np.concatenate(pairs)
    if len(pair) == 0:
        return
    f = np.concatenate(fraction)
    tau = t0[pair] + f * (t1[pair] - t0[pair])
    at = frames.to_world(np.concatenate(contact), which[pair], tau)
    facing = vec.unit(frames.turn(np.concatenate(normal), which[pair], tau))
    sizes = np.cumsum([0] + [len(x) for x in pairs])
    for (k, _), a, b in zip(near, sizes[:-1], sizes[1:]):
        if b > a:
            found.offer(rows[pair[a:b]], f[a:b], facing[a:b], solids.movers[k].solid, at[a:b])


@dataclass(frozen=True)
class MoverTriangles:
    """The triangles of the moving solids made of a few (at most DENSE_TRIANGLES: rectangles,
    polygons, paddle wheels), where the scene places them, in one set of arrays: mover k's are
    ``first[k]`` .. ``first[k] + count[k]`` (count 0: a sphere, a plane or a large mesh, swept
    on its own). Every (drop, mover) pair is then swept against its mover's triangles in one
    compiled pass instead of a call per mover."""

    first: np.ndarray  # (M,)
    count: np.ndarray  # (M,)
    a: np.ndarray
    normal: np.ndarray
    dual1: np.ndarray
    dual2: np.ndarray

    @classmethod
    def of(cls, movers: tuple) -> MoverTriangles | None:
        groups = []
        for mover in movers:
            body = mover.body
            (group,) = body.triangle_groups if len(body.triangle_groups) == 1 else (None,)
            simple = group is not None and not group.trees and not len(body.sphere_solid) and not len(body.plane_solid)
            groups.append(group if simple else None)
        if not any(g is not None for g in groups):
            return None
        count = np.array([len(g.a) if g is not None else 0 for g in groups], dtype=np.intp)
        first = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.intp)
        kept = [g for g in groups if g is not None]
        stack = lambda name: np.concatenate([getattr(g, name) for g in kept])  # noqa: E731
        return cls(first, count, stack("a"), stack("normal"), stack("dual1"), stack("dual2"))


def _small_movers_hits(small: MoverTriangles, which: np.ndarray, begin, chord, radius):
    """Each pair's earliest hit on its mover's triangles (pairs of movers with none: inf):
    (best (P,) fraction, normal (P, 3), contact (P, 3)), as :func:`sweep_boxes` finds them (the
    same exact test per triangle, ties to the lower triangle)."""
    per = small.count[which]
    pair = np.repeat(np.arange(len(which)), per)
    offset = np.arange(len(pair)) - np.repeat(np.cumsum(per) - per, per)
    triangle = small.first[which][pair] + offset
    best, chosen = np.full(len(which), np.inf), np.full(len(which), -1, dtype=np.int64)
    normal, contact = np.empty((len(which), 3)), np.empty((len(which), 3))
    geometry = (small.a, small.normal, small.dual1, small.dual2)
    sweep_pairs(pair, triangle, begin, chord, radius, *geometry, best, chosen, normal, contact)
    return best, normal, contact


#: Moving solids up to this many are culled one by one (a compiled pass over the moves each);
#: more share one tree over their swept balls.
FEW_MOVERS = 4


def movers_near(frames, start: np.ndarray, path: np.ndarray, radius: np.ndarray, active: np.ndarray):
    """(k, rows) for each moving solid k some ``active`` move may reach: the rows (ascending)
    whose move, from ``start`` by ``path``, comes within its drop's ``radius`` of the solid's
    swept ball over the step (:class:`sim.solids.motion.Frames`; every row for a plane). A
    superset of the contacts: the exact test is the mover's."""
    for k in np.flatnonzero(~np.isfinite(frames.radius)):
        yield int(k), np.flatnonzero(active)
    bounded = frames.bounded
    if len(bounded) <= FEW_MOVERS:
        found = np.empty(len(start), dtype=np.intp)
        for k in bounded:
            rows = found[: near_sphere(start, path, radius, frames.centre[k], float(frames.radius[k]), found)]
            rows = rows[active[rows]]
            if len(rows):
                yield int(k), rows.copy()
        return
    index = np.flatnonzero(active)
    if len(index) == 0:
        return
    centre, balls = frames.centre[bounded], frames.radius[bounded]
    capacity = 4 * len(index) + 64
    while True:  # pairs beyond the capacity are counted, not written: grow and ask again
        row, mover = np.empty(capacity, dtype=np.int64), np.empty(capacity, dtype=np.int64)
        found = balls_near(centre, balls, index, start, path, radius, row, mover)
        if found <= capacity:
            break
        capacity = found
    # Found by drop (ascending) and then by ball: a stable sort by ball keeps each one's rows ascending.
    order = np.argsort(mover[:found], kind="stable")
    row, mover = row[:found][order], mover[:found][order]
    bounds = np.searchsorted(mover, np.arange(len(bounded) + 1))
    for n, k in enumerate(bounded):
        if bounds[n + 1] > bounds[n]:
            yield int(k), row[bounds[n] : bounds[n + 1]]


#: Cells a side, at most, of the grid :func:`balls_near` bins the balls in.
GRID_CELLS = 64


@kernel(int64(F2, F1, I1, F2, F2, F1, I1, I1), ahead=False)
def balls_near(centre, ball, index, start, path, radius, row, mover) -> int:
    """The (row, ball) pairs, rows from ``index``, whose move from ``start`` by ``path`` (N, 3)
    may bring a drop of ``radius`` within reach of ball b (``centre`` (B, 3), radius ``ball``
    (B,)): |middle - centre| - half < ball + r, with middle the move's midpoint and half half
    its length (a relative slack of 1e-9: the caller's test is exact). Written to ``row`` and
    ``mover`` by row (in ``index``'s order) and then by ball; returns how many there are
    (beyond the arrays' length, counted only).

    The balls are binned in a uniform grid of at most GRID_CELLS a side over their bounding
    box (cells at least the largest ball's diameter), each in every cell its box meets; a
    move looks in the cells its own box meets, each ball once. Overlapping intervals meet a
    common cell (the cell of a shared point: the binning is monotonic), so no pair is lost."""
    count = len(ball)
    slack = 2e-9
    lo = np.empty(3)
    hi = np.empty(3)
    for d in range(3):
        lo[d] = np.inf
        hi[d] = -np.inf
    largest = 0.0
    for b in range(count):
        grown = ball[b] * (1 + slack) + slack
        largest = max(largest, grown)
        for d in range(3):
            lo[d] = min(lo[d], centre[b, d] - grown)
            hi[d] = max(hi[d], centre[b, d] + grown)
    size = 2 * largest
    for d in range(3):
        size = max(size, (hi[d] - lo[d]) / GRID_CELLS)
    cells = np.empty(3, dtype=np.int64)
    for d in range(3):
        cells[d] = min(int((hi[d] - lo[d]) / size) + 1, GRID_CELLS)
    first = np.zeros(cells[0] * cells[1] * cells[2] + 1, dtype=np.int64)
    span = np.empty((count, 6), dtype=np.int64)
    for b in range(count):  # each ball's cell range, and the count per cell
        grown = ball[b] * (1 + slack) + slack
        for d in range(3):
            span[b, d] = min(max(int((centre[b, d] - grown - lo[d]) / size), 0), cells[d] - 1)
            span[b, 3 + d] = min(max(int((centre[b, d] + grown - lo[d]) / size), 0), cells[d] - 1)
        for x in range(span[b, 0], span[b, 3] + 1):
            for y in range(span[b, 1], span[b, 4] + 1):
                for z in range(span[b, 2], span[b, 5] + 1):
                    first[(x * cells[1] + y) * cells[2] + z + 1] += 1
    for c in range(len(first) - 1):
        first[c + 1] += first[c]
    filled = first[:-1].copy()
    members = np.empty(first[-1], dtype=np.int64)
    for b in range(count):
        for x in range(span[b, 0], span[b, 3] + 1):
            for y in range(span[b, 1], span[b, 4] + 1):
                for z in range(span[b, 2], span[b, 5] + 1):
                    c = (x * cells[1] + y) * cells[2] + z
                    members[filled[c]] = b
                    filled[c] += 1
    seen = np.full(count, -1, dtype=np.int64)
    middle = np.empty(3)
    low = np.empty(3, dtype=np.int64)
    high = np.empty(3, dtype=np.int64)
    found = 0
    for n in range(len(index)):
        i = index[n]
        half = 0.5 * (path[i, 0] * path[i, 0] + path[i, 1] * path[i, 1] + path[i, 2] * path[i, 2]) ** 0.5
        reach = half + radius[i] * (1 + slack) + slack
        inside = True
        for d in range(3):
            middle[d] = start[i, d] + 0.5 * path[i, d]
            if middle[d] + reach < lo[d] or middle[d] - reach > hi[d]:
                inside = False
            low[d] = min(max(int((middle[d] - reach - lo[d]) / size), 0), cells[d] - 1)
            high[d] = min(max(int((middle[d] + reach - lo[d]) / size), 0), cells[d] - 1)
        if not inside:
            continue
        for x in range(low[0], high[0] + 1):
            for y in range(low[1], high[1] + 1):
                for z in range(low[2], high[2] + 1):
                    c = (x * cells[1] + y) * cells[2] + z
                    for m in range(first[c], first[c + 1]):
                        b = members[m]
                        if seen[b] == n:
                            continue
                        seen[b] = n
                        r0, r1, r2 = middle[0] - centre[b, 0], middle[1] - centre[b, 1], middle[2] - centre[b, 2]
                        distance = (r0 * r0 + r1 * r1 + r2 * r2) ** 0.5
                        if distance - half < (ball[b] + radius[i]) * (1 + 1e-9) + 1e-9:
                            if found < len(row):
                                row[found] = i
                                mover[found] = b
                            found += 1
    return found


#: Barycentric tolerance of the inside-the-triangle test.
EDGE_TOLERANCE = 1e-9


@helper
def _sweep(i, t, start, path, radius, a, normal, dual1, dual2, best, chosen, hit_normal, hit_contact) -> None:
    """Test drop ``i`` against triangle ``t``; keep it in ``best[i]`` (and ``chosen[i]``) if it is
    earlier, or as early and of a lower index (ties never depend on the candidates' order).

    With offset = x0 - a, the normal n turned to the drop's side, h = offset . n - r and
    w = path . n: the drop crosses the plane when w < 0 and h + w < 0, at fraction
    f = clip(h / -w, 0, 1); it hits if q = offset + f path has barycentric u, v >= 0, u + v <= 1.
    """
    o0, o1, o2 = start[i, 0] - a[t, 0], start[i, 1] - a[t, 1], start[i, 2] - a[t, 2]
    side = 1.0 if o0 * normal[t, 0] + o1 * normal[t, 1] + o2 * normal[t, 2] >= 0 else -1.0
    n0, n1, n2 = normal[t, 0] * side, normal[t, 1] * side, normal[t, 2] * side
    height = o0 * n0 + o1 * n1 + o2 * n2 - radius[i]
    d0, d1, d2 = path[i, 0], path[i, 1], path[i, 2]
    rate = d0 * n0 + d1 * n1 + d2 * n2
    if not (rate < 0 and height + rate < 0):
        return
    fraction = min(max(height / -rate, 0.0), 1.0)
    q0, q1, q2 = o0 + fraction * d0, o1 + fraction * d1, o2 + fraction * d2
    u = q0 * dual1[t, 0] + q1 * dual1[t, 1] + q2 * dual1[t, 2]
    v = q0 * dual2[t, 0] + q1 * dual2[t, 1] + q2 * dual2[t, 2]
    if not (u >= -EDGE_TOLERANCE and v >= -EDGE_TOLERANCE and u + v <= 1 + EDGE_TOLERANCE):
        return
    if fraction < best[i] or (fraction == best[i] and t < chosen[i]):
        best[i], chosen[i] = fraction, t
        lift = min(height, 0.0)
        hit_normal[i, 0], hit_normal[i, 1], hit_normal[i, 2] = n0, n1, n2
        hit_contact[i, 0] = start[i, 0] + fraction * d0 - lift * n0
        hit_contact[i, 1] = start[i, 1] + fraction * d1 - lift * n1
        hit_contact[i, 2] = start[i, 2] + fraction * d2 - lift * n2


@kernel(void(I1, F2, F2, F1, float64, F2, F2, F2, F2, F2, F2, F1, I1, F2, F2))
def sweep_boxes(
    rows, start, path, radius, margin, a, normal, dual1, dual2, low, high, best, chosen, hit_normal, hit_contact
):
    """Every drop of ``rows`` against every triangle whose box overlaps the drop's swept box
    (min(x0, x0 + path) - margin .. max(...) + margin), triangles in order."""
    for i in rows:
        e0, e1, e2 = start[i, 0] + path[i, 0], start[i, 1] + path[i, 1], start[i, 2] + path[i, 2]
        lo0, hi0 = min(start[i, 0], e0) - margin, max(start[i, 0], e0) + margin
        lo1, hi1 = min(start[i, 1], e1) - margin, max(start[i, 1], e1) + margin
        lo2, hi2 = min(start[i, 2], e2) - margin, max(start[i, 2], e2) + margin
        for t in range(len(a)):
            if (
                hi0 >= low[t, 0]
                and lo0 <= high[t, 0]
                and hi1 >= low[t, 1]
                and lo1 <= high[t, 1]
                and hi2 >= low[t, 2]
                and lo2 <= high[t, 2]
            ):
                _sweep(i, t, start, path, radius, a, normal, dual1, dual2, best, chosen, hit_normal, hit_contact)


@kernel(
    void(I1, F2, F2, F1, float64, F2, F2, F2, F2, F2, F2, F1, float64, I1, I1, I1, I1, I1, F1, I1, F2, F2), ahead=False
)
def sweep_grid(
    rows, start, path, radius, margin, a, normal, dual1, dual2, low, high,
    origin, size, cells, first, members, large, seen, best, chosen, hit_normal, hit_contact,
):  # fmt: skip
    """:func:`sweep_boxes` for a large group through its grid
    (:class:`sim.solids.compiled.TriangleGrid`): each drop of ``rows`` tests the triangles of
    the cells its swept box meets (each once: ``seen`` (T,) holds -1 on entry, then the last
    drop to test each) and the grid's ``large`` ones, by the same box test and then exactly. A
    box meeting a triangle's box meets a cell the triangle was binned in (the cells of a shared
    point; the binning is monotonic, and the box is grown by a millionth of a cell beyond
    :func:`sweep_boxes`' for rounding), so the hits are those of testing every box."""
    slack = 1e-6 * size
    low_cell = np.empty(3, dtype=np.int64)
    high_cell = np.empty(3, dtype=np.int64)
    box = np.empty(6)
    for i in rows:
        for d in range(3):
            end = start[i, d] + path[i, d]
            box[d] = min(start[i, d], end) - margin
            box[3 + d] = max(start[i, d], end) + margin
            low_cell[d] = min(max(int(np.floor((box[d] - slack - origin[d]) / size)), 0), cells[d] - 1)
            high_cell[d] = min(max(int(np.floor((box[3 + d] + slack - origin[d]) / size)), 0), cells[d] - 1)
        for x in range(low_cell[0], high_cell[0] + 1):
            for y in range(low_cell[1], high_cell[1] + 1):
                for z in range(low_cell[2], high_cell[2] + 1):
                    c = (x * cells[1] + y) * cells[2] + z
                    for m in range(first[c], first[c + 1]):
                        t = members[m]
                        if seen[t] == i:
                            continue
                        seen[t] = i
                        if _boxes_meet(box, low, high, t):
                            _sweep(
                                i,
                                t,
                                start,
                                path,
                                radius,
                                a,
                                normal,
                                dual1,
                                dual2,
                                best,
                                chosen,
                                hit_normal,
                                hit_contact,
                            )
        for t in large:
            if _boxes_meet(box, low, high, t):
                _sweep(i, t, start, path, radius, a, normal, dual1, dual2, best, chosen, hit_normal, hit_contact)


@helper
def _boxes_meet(box, low, high, t) -> bool:
    """The box (lo0, lo1, lo2, hi0, hi1, hi2) meets triangle ``t``'s box (:func:`sweep_boxes`' test)."""
    return (
        box[3] >= low[t, 0]
        and box[0] <= high[t, 0]
        and box[4] >= low[t, 1]
        and box[1] <= high[t, 1]
        and box[5] >= low[t, 2]
        and box[2] <= high[t, 2]
    )


@kernel(void(I1, I1, F2, F2, F1, F2, F2, F2, F2, F1, I1, F2, F2))
def sweep_pairs(drops, triangles, start, path, radius, a, normal, dual1, dual2, best, chosen, hit_normal, hit_contact):
    """Each candidate pair (``drops[k]``, ``triangles[k]``), in order."""
    for k in range(len(drops)):
        _sweep(
            drops[k], triangles[k], start, path, radius, a, normal, dual1, dual2, best, chosen, hit_normal, hit_contact
        )


@kernel(int64(F2, F2, F1, F1, float64, I1))
def near_sphere(start, path, radius, center, sphere_radius, out) -> int:
    """Writes to ``out`` the rows whose move from ``start`` by ``path`` (N, 3) may bring a drop
    of ``radius`` (N,) within reach of the sphere at ``center`` (3,): |start - center| -
    |path| < sphere_radius + radius, with a relative slack of 1e-9 (the caller tests exactly).
    Returns how many."""
    found = 0
    for i in range(len(radius)):
        r0, r1, r2 = start[i, 0] - center[0], start[i, 1] - center[1], start[i, 2] - center[2]
        distance = (r0 * r0 + r1 * r1 + r2 * r2) ** 0.5
        length = (path[i, 0] * path[i, 0] + path[i, 1] * path[i, 1] + path[i, 2] * path[i, 2]) ** 0.5
        reach = sphere_radius + radius[i]
        if distance - length < reach + 1e-9 * (distance + length + reach):
            out[found] = i
            found += 1
    return found


@kernel(int64(F2, F2, F1, F1, float64, I1, F1, F2, F2))
def sphere_hits(start, path, radius, center, sphere_radius, rows, fraction, normal, contact) -> int:
    """The moves from ``start`` by ``path`` (N, 3) of spheres of ``radius`` (N,) that meet the
    sphere at ``center`` (3,) of ``sphere_radius``: a drop touches it when its centre comes
    within R = sphere_radius + r. With the offset o = start - center and the move d: those
    already inside (c = o . o - R^2 < 0, fraction 0) or reaching it (a = d . d > 0, b = o . d <
    0, the discriminant b^2 - a c >= 0 and the root (-b - sqrt(b^2 - a c)) / a <= 1); those
    whose |o| - |d| >= R cannot and are skipped first. Writes each one's row to ``rows``, its
    step ``fraction``, the unit ``normal`` at contact (o + fraction d over its length, at
    least 1e-300) and the ``contact`` center + normal R; returns how many.

    The numpy expressions this pass replaced, in the same order, so that it finds the same
    hits to the last bit: their dot products are numpy's ``einsum`` over rows gathered into
    row-major arrays, which sums a row of three as (x0 y0 + x2 y2) + x1 y1 (:func:`sim.vec.einsum_dot`)."""
    found = 0
    for i in range(len(radius)):
        r0, r1, r2 = start[i, 0] - center[0], start[i, 1] - center[1], start[i, 2] - center[2]
        d0, d1, d2 = path[i, 0], path[i, 1], path[i, 2]
        reach = sphere_radius + radius[i]
        cc = einsum_dot(r0, r1, r2, r0, r1, r2)
        a = einsum_dot(d0, d1, d2, d0, d1, d2)
        if not (np.sqrt(cc) - np.sqrt(a) < reach):
            continue
        b = einsum_dot(r0, r1, r2, d0, d1, d2)
        c = cc - reach * reach
        inside = c < 0
        disc = b * b - a * c
        root = (-b - np.sqrt(max(disc, 0.0))) / (a if a > 0 else 1.0)
        if not (inside or (a > 0 and b < 0 and disc >= 0 and root <= 1.0)):
            continue
        f = 0.0 if inside else root
        q0, q1, q2 = r0 + f * d0, r1 + f * d1, r2 + f * d2
        length = max(np.sqrt(einsum_dot(q0, q1, q2, q0, q1, q2)), 1e-300)
        n0, n1, n2 = q0 / length, q1 / length, q2 / length
        rows[found] = i
        fraction[found] = f
        normal[found, 0], normal[found, 1], normal[found, 2] = n0, n1, n2
        contact[found, 0] = center[0] + n0 * reach
        contact[found, 1] = center[1] + n1 * reach
        contact[found, 2] = center[2] + n2 * reach
        found += 1
    return found


@kernel(int64(F2, F2, F1, float64, F1, I1, F1, F2))
def plane_hits(start, path, radius, offset, normal, rows, fraction, contact) -> int:
    """The moves from ``start`` by ``path`` (N, 3) of spheres of ``radius`` (N,) that meet the
    plane x . ``normal`` = ``offset`` (from its front; ``normal`` (3,) a unit vector): with the
    height h = start . n - (offset + r) and the rate v = path . n, those already touching
    (h < 0) or reaching it in the move (v < 0, h + v < 0). Writes each one's row to ``rows``,
    its step ``fraction`` (0 if touching, else h / -v) and its ``contact`` start + fraction
    path - min(h, 0) n (pushed back out of the plane); returns how many. The numpy expressions
    of :func:`first_hits`, in the same order."""
    n0, n1, n2 = normal[0], normal[1], normal[2]
    found = 0
    for i in range(len(radius)):
        height = (start[i, 0] * n0 + start[i, 1] * n1 + start[i, 2] * n2) - (offset + radius[i])
        rate = path[i, 0] * n0 + path[i, 1] * n1 + path[i, 2] * n2
        if height < 0 or (rate < 0 and height + rate < 0):
            f = 0.0 if height < 0 else height / (-rate if rate < 0 else 1.0)
            inside = min(height, 0.0)
            rows[found] = i
            fraction[found] = f
            contact[found, 0] = start[i, 0] + f * path[i, 0] - inside * n0
            contact[found, 1] = start[i, 1] + f * path[i, 1] - inside * n1
            contact[found, 2] = start[i, 2] + f * path[i, 2] - inside * n2
            found += 1
    return found


@kernel(int64(F2, F2, float64, F1, F1, B1, I1))
def near_box(start, path, margin, low, high, active, out) -> int:
    """Writes to ``out`` the ``active`` rows whose swept box, min(start, start + path) -
    ``margin`` .. max(...) + ``margin``, overlaps the box [``low``, ``high``] (3,); returns how
    many. The same comparisons as numpy's on the same numbers."""
    found = 0
    for i in range(len(start)):
        if not active[i]:
            continue
        overlaps = True
        for k in range(3):
            end = start[i, k] + path[i, k]
            if max(start[i, k], end) + margin < low[k] or min(start[i, k], end) - margin > high[k]:
                overlaps = False
                break
        if overlaps:
            out[found] = i
            found += 1
    return found
