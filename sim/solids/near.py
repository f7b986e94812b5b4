"""Whether points lie near a solid's surface: a drop pressed against a rock cannot bounce off
another drop (see :mod:`sim.pairs`)."""

from __future__ import annotations

import numpy as np

from sim import vec
from sim.jit import B1, F1, F2, I1, float64, helper, kernel, void
from sim.solids.compiled import Solids
from sim.solids.sweep import movers_near, near_group, tree_candidates


def near_surface(solids: Solids, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(N,) bool: ``points`` (N, 3) m within ``reach`` (N,) m of a solid's surface (for
    triangles: of a face, measured along its normal inside its outline; for one-sided planes:
    on or behind it)."""
    near = np.zeros(len(points), dtype=bool)
    if len(points) == 0 or solids.count == 0:
        return near
    if solids.movers:  # each as it stands mid-step, for the points within its swept ball
        still = np.zeros_like(points)
        every = np.ones(len(points), dtype=bool)
        for k, rows in movers_near(solids.frames, points, still, reach, every):
            body = solids.frames.to_body(points[rows], np.full(len(rows), k), np.full(len(rows), 0.5))
            near[rows] |= near_surface(solids.movers[k].body, body, reach[rows])
    for center, sphere_radius in zip(solids.sphere_center, solids.sphere_radius):
        gap = points - center
        near |= vec.norm(gap) < sphere_radius + reach
    for point, normal in zip(solids.plane_point, solids.plane_normal):
        near |= vec.along(points, normal) - float(point @ normal) < reach
    margin = float(reach.max())
    still = np.zeros_like(points)
    for group in solids.triangle_groups:
        rows = near_group(group, points, still, margin, ~near)
        if len(rows) == 0:
            continue
        if group.trees:
            candidates, triangles = tree_candidates(group, points[rows], rows, margin)
            near_pairs(candidates, triangles, points, reach, group.a, group.normal, group.dual1, group.dual2, near)
            continue
        found = np.zeros(len(rows), dtype=bool)
        geometry = (group.a, group.normal, group.dual1, group.dual2, group.low, group.high)
        near_faces(points[rows], reach[rows], margin, *geometry, found)
        near[rows[found]] = True
    return near


@helper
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
