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

Each kernel is compiled for one signature (:func:`kernel`), with arrays of any layout: the
water's column-major arrays, the mist's row-major ones and views of either run the same machine
code, so a fresh install compiles each kernel once rather than once per layout it meets.
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable

import numba
import numpy as np
from numba import boolean, float64, int64, void
from numba.types import UniTuple

#: Argument types: arrays of any layout (C, Fortran or strided views) of one and two axes.
F1, F2 = float64[:], float64[:, :]
I1, I2 = int64[:], int64[:, :]
B1 = boolean[:]

_compiling = threading.Lock()

#: Every kernel by name, in the order of this module (what a warm-up can compile ahead).
KERNELS: dict[str, Callable] = {}
#: If set, called with a kernel's name just before the kernel is compiled (or loaded from the
#: disk cache) in this process: a warm-up compiling the kernels into the cache in another
#: process (:mod:`pipeline.warmup`) has this process wait for the one it is compiling.
before_compile: Callable[[str], None] | None = None


def kernel(signature):
    """``numba.njit`` (cached, releasing the GIL) for exactly one ``signature``, compiled or
    loaded from the disk cache on the kernel's first call (or its ``compile()``) and never
    again: other argument types are converted to it (C or Fortran arrays to any-layout ones,
    ints to floats) rather than compiled for, and a type that cannot be converted is a
    TypeError, not a silent compile."""

    def wrap(function):
        dispatcher = numba.njit(cache=True, nogil=True)(function)
        compiled = threading.Event()

        def compile_once() -> None:
            with _compiling:  # a background list build may make the first call too
                if not compiled.is_set():
                    if before_compile is not None:
                        before_compile(function.__name__)
                    dispatcher.compile(signature)
                    dispatcher.disable_compile()
                    compiled.set()

        @functools.wraps(function)
        def call(*args):
            if not compiled.is_set():
                compile_once()
            return dispatcher(*args)

        call.dispatcher = dispatcher
        call.compile = compile_once
        KERNELS[function.__name__] = call
        return call

    return wrap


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


@kernel(void(I1, F2, F2, F1, float64, F2, F2, F2, F2, F2, F2, F1, F2, F2))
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


@kernel(void(I1, I1, F2, F2, F1, F2, F2, F2, F2, F1, F2, F2))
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


@kernel(void(I1, I1, F2, F1, F2, F2, F2, F2, B1))
def near_pairs(rows, triangles, points, reach, a, normal, dual1, dual2, near) -> None:
    """``near[rows[k]]`` |= the point lies within its reach of triangle ``triangles[k]``'s face."""
    for k in range(len(rows)):
        i = rows[k]
        if not near[i] and _on_face(i, triangles[k], points, reach, a, normal, dual1, dual2):
            near[i] = True


@kernel(void(F2, F1, float64, F2, F2, F2, F2, F2, F2, B1))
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


@kernel(UniTuple(int64, 3)(I1, F2, F2, F1, F1, F2, float64, float64, float64, float64, I1, B1))
def settle(listed_row, points, listed_points, reach, height, value, widen, half, growth, ahead, row_of, stray):
    """Sort this step's drops into settled and strays against a Verlet list (see
    :class:`sim.neighbors.PairList`): drop r, listed as row ``listed_row[r]`` (-1 if new), is
    settled if reach_r widen + drift_r <= ``half``, drift_r = |points_r - listed_points_row -
    C(z_r)| with C the drift since the list (knots ``height``, ``value``) at the drop's height,
    and no earlier drop has settled on that row (two halves of a split may be listed as their
    parent); then ``row_of[row] = r`` (``row_of`` holds -1 on entry), else ``stray[r]`` is set.
    Returns the number of strays now, and the numbers there would be with every drift
    ``growth`` and ``ahead`` times longer."""
    strays = later = further = 0
    for r in range(len(listed_row)):
        row = listed_row[r]
        if row >= 0:
            j, f = _knot(points[r, 2], height)
            d0 = points[r, 0] - listed_points[row, 0] - _drift(j, f, value, 0)
            d1 = points[r, 1] - listed_points[row, 1] - _drift(j, f, value, 1)
            d2 = points[r, 2] - listed_points[row, 2] - _drift(j, f, value, 2)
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


@numba.njit(cache=True, nogil=True, inline="always")
def _within_reach(points, reach, i, j) -> bool:
    """Points i and j lie within the sum of their reaches: |p_i - p_j|^2 <= (a_i + a_j)^2."""
    g0 = points[i, 0] - points[j, 0]
    g1 = points[i, 1] - points[j, 1]
    g2 = points[i, 2] - points[j, 2]
    span = reach[i] + reach[j]
    return g0 * g0 + g1 * g1 + g2 * g2 <= span * span


@kernel(int64(I2, I1, F2, F1, I2))
def listed_within(pairs, row_of, points, reach, out) -> int:
    """The listed ``pairs`` (P, 2) of list rows whose drops are both settled (``row_of`` >= 0)
    and within reach (:func:`_within_reach`), written to ``out`` as this step's rows
    (i < j) in list order; returns how many."""
    found = 0
    for k in range(len(pairs)):
        i, j = row_of[pairs[k, 0]], row_of[pairs[k, 1]]
        if i >= 0 and j >= 0 and _within_reach(points, reach, i, j):
            out[found, 0], out[found, 1] = min(i, j), max(i, j)
            found += 1
    return found


@kernel(void(F2, F1, F1))
def along(a, direction, out) -> None:
    """``out[i]`` = a_i . direction for the rows of ``a`` (N, 3), summed in axis order."""
    d0, d1, d2 = direction[0], direction[1], direction[2]
    for i in range(a.shape[0]):
        out[i] = a[i, 0] * d0 + a[i, 1] * d1 + a[i, 2] * d2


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


@kernel(void(F2, F2, F2, float64, I1, I1, F2))
def cell_means(query, points, values, size, origin, shape, out) -> None:
    """``out[q]`` = the mean of ``values`` (N, 3) over the ``points`` (N, 3) in query q's cell of
    a grid ``size`` m wide, zero if none: cells numbered over the box of ``shape`` (3,) cells
    from cell ``origin`` (3,), which holds every query; points beyond it are skipped. Sums run
    in point order, as numpy's bincount adds them."""
    table = np.full(shape[0] * shape[1] * shape[2], -1, dtype=np.int64)
    slot = np.empty(len(query), dtype=np.int64)
    slots = 0
    for q in range(len(query)):
        linear = 0
        for k in range(3):
            linear = linear * shape[k] + (math.floor(query[q, k] / size) - origin[k])
        if table[linear] < 0:
            table[linear] = slots
            slots += 1
        slot[q] = table[linear]
    counts = np.zeros(slots)
    sums = np.zeros((slots, 3))
    for i in range(len(points)):
        linear = 0
        for k in range(3):
            c = math.floor(points[i, k] / size) - origin[k]
            if c < 0 or c >= shape[k]:
                linear = -1
                break
            linear = linear * shape[k] + c
        if linear < 0 or table[linear] < 0:
            continue
        s = table[linear]
        counts[s] += 1.0
        for k in range(3):
            sums[s, k] += values[i, k]
    for q in range(len(query)):
        s = slot[q]
        for k in range(3):
            out[q, k] = sums[s, k] / max(counts[s], 1.0)


@numba.njit(cache=True, nogil=True, inline="always")
def _knot(z, height):
    """(j, f): the piecewise-linear drift (see :class:`sim.neighbors.Drift`) at height z is
    value[j - 1] + f (value[j] - value[j - 1]); constant beyond the evenly spaced knots
    ``height`` (K,). (Rounding may put z a hair beyond its segment, which it then extends.)"""
    last = len(height) - 1
    if last == 0 or z <= height[0]:
        return 1, 0.0 if last > 0 else 1.0
    if z >= height[last]:
        return last, 1.0
    j = min(int((z - height[0]) / (height[1] - height[0])) + 1, last)  # evenly spaced knots
    return j, (z - height[j - 1]) / (height[j] - height[j - 1])


@numba.njit(cache=True, nogil=True, inline="always")
def _drift(j, f, value, k):
    """Component k of the drift at the knot place (j, f) of :func:`_knot`."""
    if len(value) == 1:
        return value[0, k]
    return value[j - 1, k] + f * (value[j, k] - value[j - 1, k])


@kernel(void(F1, F1, F2, F2))
def drift_at(z, height, value, out) -> None:
    """``out[i]`` (N, 3) = the drift at heights ``z`` (N,)."""
    for i in range(len(z)):
        j, f = _knot(z[i], height)
        for k in range(3):
            out[i, k] = _drift(j, f, value, k)


@kernel(void(F2, F2, F1, F1, F2, float64, F2, F1))
def search_points(origin, rate, radius, height, value, widen, midpoint, reach) -> None:
    """Midpoints m = origin + rate / 2 (N, 3) and reaches (r + |rate - c(m_z)| / 2) widen (N,)
    of straight paths, c the drift with knots ``height``, ``value``."""
    for i in range(len(radius)):
        m2 = origin[i, 2] + 0.5 * rate[i, 2]
        midpoint[i, 0] = origin[i, 0] + 0.5 * rate[i, 0]
        midpoint[i, 1] = origin[i, 1] + 0.5 * rate[i, 1]
        midpoint[i, 2] = m2
        j, f = _knot(m2, height)
        d0 = rate[i, 0] - _drift(j, f, value, 0)
        d1 = rate[i, 1] - _drift(j, f, value, 1)
        d2 = rate[i, 2] - _drift(j, f, value, 2)
        reach[i] = (radius[i] + 0.5 * (d0 * d0 + d1 * d1 + d2 * d2) ** 0.5) * widen


def cell_counts(a, b, c, out) -> None:
    """``out[i]`` = the other points sharing point i's cell of the unit grid over coordinate
    columns ``a``, ``b``, ``c`` (N,) given in cell units (cells: floor a, floor b, floor c).
    Counted in a table over the occupied box when it has at most 24 N + 2^20 cells (4 bytes
    each; Niagara's 300 000 drops span 5.6 million cells of its wind, counted in 10 ms where
    a hash took 16), else in an open-addressing hash table: O(N) however far apart the points
    lie. (The hash is its own kernel, compiled only by a scene whose water spreads that wide.)"""
    if len(a) and not _counted_in_a_table(a, b, c, out):
        _counted_in_a_hash(a, b, c, out)


@kernel(boolean(F1, F1, F1, I1))
def _counted_in_a_table(a, b, c, out) -> bool:
    """:func:`cell_counts` in a table over the occupied box; False (nothing written) if the box
    has more than 24 N + 2^20 cells."""
    n = len(a)
    low0 = high0 = math.floor(a[0])
    low1 = high1 = math.floor(b[0])
    low2 = high2 = math.floor(c[0])
    for i in range(n):
        c0, c1, c2 = math.floor(a[i]), math.floor(b[i]), math.floor(c[i])
        low0, high0 = min(low0, c0), max(high0, c0)
        low1, high1 = min(low1, c1), max(high1, c1)
        low2, high2 = min(low2, c2), max(high2, c2)
    limit = 24 * n + (1 << 20)
    s0, s1, s2 = high0 - low0 + 1, high1 - low1 + 1, high2 - low2 + 1
    if not (s0 <= limit and s1 <= limit and s2 <= limit and s0 * s1 <= limit and s0 * s1 * s2 <= limit):
        return False
    table = np.zeros(s0 * s1 * s2, dtype=np.int32)
    for i in range(n):
        out[i] = ((math.floor(a[i]) - low0) * s1 + math.floor(b[i]) - low1) * s2 + math.floor(c[i]) - low2
        table[out[i]] += 1
    for i in range(n):
        out[i] = table[out[i]] - 1
    return True


@kernel(void(F1, F1, F1, I1))
def _counted_in_a_hash(a, b, c, out) -> None:
    """:func:`cell_counts` in an open-addressing hash table of at least 2 N slots, probed
    linearly from the cell's hash (Teschner et al. 2003: the coordinates times three large
    primes, exclusive-or'ed)."""
    n = len(a)
    bits = 1
    while (1 << bits) < 2 * n:
        bits += 1
    mask = (1 << bits) - 1
    keys = np.empty((mask + 1, 3), dtype=np.int64)
    counts = np.zeros(mask + 1, dtype=np.int64)
    for i in range(n):
        c0, c1, c2 = math.floor(a[i]), math.floor(b[i]), math.floor(c[i])
        h = ((c0 * 73856093) ^ (c1 * 19349663) ^ (c2 * 83492791)) & mask
        while counts[h] > 0 and not (keys[h, 0] == c0 and keys[h, 1] == c1 and keys[h, 2] == c2):
            h = (h + 1) & mask
        if counts[h] == 0:
            keys[h, 0], keys[h, 1], keys[h, 2] = c0, c1, c2
        counts[h] += 1
        out[i] = h
    for i in range(n):
        out[i] = counts[out[i]] - 1


@kernel(void(F2, F2, F1, F1, F1, float64, boolean, F1))
def add_wind(total, positions, base, low, high, falloff, region, shield) -> None:
    """``total`` (N, 3) += one wind's air velocity at ``positions`` (N, 3): ``base`` (3,) m/s,
    weighted inside a ``region`` box [``low``, ``high``] (by the product over the axes of
    clip(depth inside / ``falloff``, 0, 1), or 1 inside and 0 outside if ``falloff`` is 0), and
    scaled by the ``shield`` factor of each point (an empty array: none). One pass per wind,
    where numpy made a temporary of every factor."""
    shielded = len(shield) > 0
    for i in range(len(positions)):
        weight = 1.0
        if region:
            if falloff > 0:
                for k in range(3):
                    inside = min(positions[i, k] - low[k], high[k] - positions[i, k]) / falloff
                    inside = min(max(inside, 0.0), 1.0)
                    weight = inside if k == 0 else weight * inside
            else:
                for k in range(3):
                    if not (positions[i, k] >= low[k] and positions[i, k] <= high[k]):
                        weight = 0.0
        for k in range(3):
            velocity = weight * base[k] if region else base[k]
            total[i, k] += velocity * shield[i] if shielded else velocity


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


@kernel(int64(F2, F2, F1, float64, F1, I1, F1, F2))
def plane_hits(start, path, radius, offset, normal, rows, fraction, contact) -> int:
    """The moves from ``start`` by ``path`` (N, 3) of spheres of ``radius`` (N,) that meet the
    plane x . ``normal`` = ``offset`` (from its front; ``normal`` (3,) a unit vector): with the
    height h = start . n - (offset + r) and the rate v = path . n, those already touching
    (h < 0) or reaching it in the move (v < 0, h + v < 0). Writes each one's row to ``rows``,
    its step ``fraction`` (0 if touching, else h / -v) and its ``contact`` start + fraction
    path - min(h, 0) n (pushed back out of the plane); returns how many. The numpy expressions
    of :func:`sim.solids.first_hits`, in the same order."""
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
