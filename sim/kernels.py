"""Compiled inner loops (numba): the triangle tests of :mod:`sim.solids` and the reuse of
the water's pair list in :mod:`sim.neighbors`.

A drop's swept sphere against a solid's triangles is a loop over (drop, triangle) pairs with a
handful of flops each; in numpy it is a chain of gathers and temporaries as long as the
candidate list, called several times a step (every contact round, and for the mist that stays
off the solids). Here it is one pass that keeps each drop's earliest hit. The arithmetic is the
same as the numpy expressions documented on each function, in the same order, so a hit is
the same hit; loops run in candidate order, so ties go to the first candidate, as the numpy
version's stable sort did. JIT results are cached on disk (``cache=True``): only the first run
after an install compiles.
"""

from __future__ import annotations

import numba

#: Barycentric tolerance of the inside-the-triangle test.
EDGE_TOLERANCE = 1e-9


@numba.njit(cache=True, nogil=True)
def _sweep(i, t, start, path, radius, a, normal, dual1, dual2, best, hit_normal, hit_contact) -> None:
    """Test drop ``i`` against triangle ``t``; keep it in ``best[i]`` if it is earlier.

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
    if fraction < best[i]:
        best[i] = fraction
        lift = min(height, 0.0)
        hit_normal[i, 0], hit_normal[i, 1], hit_normal[i, 2] = n0, n1, n2
        hit_contact[i, 0] = start[i, 0] + fraction * d0 - lift * n0
        hit_contact[i, 1] = start[i, 1] + fraction * d1 - lift * n1
        hit_contact[i, 2] = start[i, 2] + fraction * d2 - lift * n2


@numba.njit(cache=True, nogil=True)
def sweep_boxes(rows, start, path, radius, margin, a, normal, dual1, dual2, low, high, best, hit_normal, hit_contact):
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
                _sweep(i, t, start, path, radius, a, normal, dual1, dual2, best, hit_normal, hit_contact)


@numba.njit(cache=True, nogil=True)
def sweep_pairs(drops, triangles, start, path, radius, a, normal, dual1, dual2, best, hit_normal, hit_contact):
    """Each candidate pair (``drops[k]``, ``triangles[k]``), in order."""
    for k in range(len(drops)):
        _sweep(drops[k], triangles[k], start, path, radius, a, normal, dual1, dual2, best, hit_normal, hit_contact)


@numba.njit(cache=True, nogil=True)
def _on_face(i, t, points, reach, a, normal, dual1, dual2) -> bool:
    """Point i lies within ``reach[i]`` of triangle t's face: |height| < reach along the
    normal and its foot inside the outline (u, v >= 0, u + v <= 1)."""
    o0, o1, o2 = points[i, 0] - a[t, 0], points[i, 1] - a[t, 1], points[i, 2] - a[t, 2]
    height = o0 * normal[t, 0] + o1 * normal[t, 1] + o2 * normal[t, 2]
    if not abs(height) < reach[i]:
        return False
    q0, q1, q2 = o0 - height * normal[t, 0], o1 - height * normal[t, 1], o2 - height * normal[t, 2]
    u = q0 * dual1[t, 0] + q1 * dual1[t, 1] + q2 * dual1[t, 2]
    v = q0 * dual2[t, 0] + q1 * dual2[t, 1] + q2 * dual2[t, 2]
    return u >= 0 and v >= 0 and u + v <= 1


@numba.njit(cache=True, nogil=True)
def near_pairs(rows, triangles, points, reach, a, normal, dual1, dual2, near) -> None:
    """``near[rows[k]]`` |= the point lies within its reach of triangle ``triangles[k]``'s face."""
    for k in range(len(rows)):
        i = rows[k]
        if not near[i] and _on_face(i, triangles[k], points, reach, a, normal, dual1, dual2):
            near[i] = True


@numba.njit(cache=True, nogil=True)
def near_faces(points, reach, margin, a, normal, dual1, dual2, low, high, near) -> None:
    """``near[i]`` |= point i lies within ``reach[i]`` of a triangle's face: |height| < reach
    along the normal, its foot inside the outline (u, v >= 0, u + v <= 1); only triangles whose
    box, grown by ``margin``, holds the point."""
    for i in range(len(points)):
        if near[i]:
            continue
        for t in range(len(a)):
            if not (
                points[i, 0] + margin >= low[t, 0]
                and points[i, 0] - margin <= high[t, 0]
                and points[i, 1] + margin >= low[t, 1]
                and points[i, 1] - margin <= high[t, 1]
                and points[i, 2] + margin >= low[t, 2]
                and points[i, 2] - margin <= high[t, 2]
            ):
                continue
            if _on_face(i, t, points, reach, a, normal, dual1, dual2):
                near[i] = True
                break


@numba.njit(cache=True, nogil=True)
def settle(listed_row, points, listed_points, reach, common, half, growth, row_of, stray):
    """Sort this step's drops into settled and strays against a Verlet list (see
    :class:`sim.neighbors.PairList`): drop r, listed as row ``listed_row[r]`` (-1 if new), is
    settled if reach_r + drift_r <= ``half``, drift_r = |points_r - listed_points_row - common|;
    then ``row_of[row] = r``, else ``stray[r]`` is set. Returns the number of strays now, and
    the number there would be with every drift ``growth`` times longer."""
    strays = later = 0
    for r in range(len(listed_row)):
        row = listed_row[r]
        if row >= 0:
            d0 = points[r, 0] - listed_points[row, 0] - common[0]
            d1 = points[r, 1] - listed_points[row, 1] - common[1]
            d2 = points[r, 2] - listed_points[row, 2] - common[2]
            drift = (d0 * d0 + d1 * d1 + d2 * d2) ** 0.5
            if reach[r] + drift <= half:
                row_of[row] = r
                if reach[r] + growth * drift > half:
                    later += 1
                continue
        stray[r] = True
        strays += 1
    return strays, strays + later


@numba.njit(cache=True, nogil=True)
def listed_within(pairs, row_of, points, reach, out) -> int:
    """The listed ``pairs`` (P, 2) of list rows whose drops are both settled (``row_of`` >= 0)
    and within reach, |m_i - m_j|^2 <= (a_i + a_j)^2, written to ``out`` as this step's rows
    (i < j) in list order; returns how many."""
    found = 0
    for k in range(len(pairs)):
        i, j = row_of[pairs[k, 0]], row_of[pairs[k, 1]]
        if i < 0 or j < 0:
            continue
        g0 = points[i, 0] - points[j, 0]
        g1 = points[i, 1] - points[j, 1]
        g2 = points[i, 2] - points[j, 2]
        span = reach[i] + reach[j]
        if g0 * g0 + g1 * g1 + g2 * g2 <= span * span:
            out[found, 0], out[found, 1] = min(i, j), max(i, j)
            found += 1
    return found


@numba.njit(cache=True, nogil=True)
def lookup(ids, low, table, out) -> None:
    """``out[r] = table[ids[r] - low]`` where that lies inside ``table``, else -1."""
    size = len(table)
    for r in range(len(ids)):
        k = ids[r] - low
        out[r] = table[k] if 0 <= k < size else -1
