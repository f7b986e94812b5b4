"""Geometry helpers: polygon triangulation, mesh checks, heightfields (no I/O)."""

from __future__ import annotations

import numpy as np


class GeometryError(ValueError):
    """A polygon or mesh is degenerate."""


def polygon_normal(vertices: np.ndarray) -> np.ndarray:
    """Newell normal of a closed polygon, (V, 3) -> unit (3,). Raises on zero area."""
    shifted = np.roll(vertices, -1, axis=0)
    normal = np.array(
        [
            np.sum((vertices[:, 1] - shifted[:, 1]) * (vertices[:, 2] + shifted[:, 2])),
            np.sum((vertices[:, 2] - shifted[:, 2]) * (vertices[:, 0] + shifted[:, 0])),
            np.sum((vertices[:, 0] - shifted[:, 0]) * (vertices[:, 1] + shifted[:, 1])),
        ]
    )
    length = np.linalg.norm(normal)
    scale = np.ptp(vertices, axis=0).max() if len(vertices) else 0.0
    if length <= 1e-12 * max(scale, 1e-12) ** 2:
        raise GeometryError("polygon has zero area")
    return normal / length


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> bool:
    """Proper intersection of 2D segments ab and cd (shared endpoints do not count)."""

    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    d1, d2 = orient(c, d, a), orient(c, d, b)
    d3, d4 = orient(a, b, c), orient(a, b, d)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def triangulate_polygon(vertices: np.ndarray) -> np.ndarray:
    """Ear-clip a planar simple polygon.

    Args:
        vertices: (V, 3) corners in order (either winding), V >= 3.

    Returns:
        (V - 2, 3) int array of vertex indices.
    """
    vertices = np.asarray(vertices, dtype=float)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
        raise GeometryError("a polygon needs at least 3 vertices of 3 coordinates")
    if not np.all(np.isfinite(vertices)):
        raise GeometryError("polygon vertices must be finite")
    normal = polygon_normal(vertices)
    size = np.ptp(vertices, axis=0).max()
    offsets = (vertices - vertices[0]) @ normal
    if np.abs(offsets).max() > 1e-6 * size:
        raise GeometryError(f"polygon is not planar (a vertex lies {np.abs(offsets).max():.3g} m off its plane)")
    # 2D coordinates in the plane, counter-clockwise about the normal.
    axis_u = vertices[1] - vertices[0]
    axis_u = axis_u - (axis_u @ normal) * normal
    if np.linalg.norm(axis_u) < 1e-12 * size:
        raise GeometryError("polygon has repeated vertices")
    axis_u /= np.linalg.norm(axis_u)
    axis_v = np.cross(normal, axis_u)
    flat = np.stack([(vertices - vertices[0]) @ axis_u, (vertices - vertices[0]) @ axis_v], axis=1)
    count = len(flat)
    edge_lengths = np.linalg.norm(flat - np.roll(flat, -1, axis=0), axis=1)
    if edge_lengths.min() <= 1e-9 * size:
        raise GeometryError("polygon has repeated vertices")
    for i in range(count):
        for j in range(i + 2, count):
            if i == 0 and j == count - 1:
                continue
            if _segments_cross(flat[i], flat[(i + 1) % count], flat[j], flat[(j + 1) % count]):
                raise GeometryError(f"polygon is not simple: edge {i} crosses edge {j}")

    def cross2(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    remaining = list(range(count))
    triangles = []
    guard = 0
    while len(remaining) > 3:
        guard += 1
        if guard > count * count:
            raise GeometryError("polygon could not be triangulated (degenerate shape)")
        clipped = False
        for k in range(len(remaining)):
            prev_i, cur_i, next_i = remaining[k - 1], remaining[k], remaining[(k + 1) % len(remaining)]
            a, b, c = flat[prev_i], flat[cur_i], flat[next_i]
            if cross2(a, b, c) <= 1e-14 * size * size:
                continue  # reflex or flat corner
            inside = False
            for other in remaining:
                if other in (prev_i, cur_i, next_i):
                    continue
                p = flat[other]
                if cross2(a, b, p) >= 0 and cross2(b, c, p) >= 0 and cross2(c, a, p) >= 0:
                    inside = True
                    break
            if inside:
                continue
            triangles.append((prev_i, cur_i, next_i))
            remaining.pop(k)
            clipped = True
            break
        if not clipped:
            raise GeometryError("polygon could not be triangulated (degenerate shape)")
    triangles.append((remaining[0], remaining[1], remaining[2]))
    return np.array(triangles, dtype=np.int64)


def check_mesh(vertices: np.ndarray, triangles: np.ndarray) -> None:
    """Raise :class:`GeometryError` unless every triangle indexes valid, non-collinear corners."""
    if len(triangles) == 0:
        raise GeometryError("a mesh needs at least one triangle")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise GeometryError(f"triangle indices must lie in [0, {len(vertices) - 1}]")
    corners = vertices[triangles]
    areas = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    scale = max(np.ptp(vertices, axis=0).max(), 1e-12)
    bad = np.flatnonzero(areas <= 1e-12 * scale * scale)
    if len(bad):
        raise GeometryError(f"triangle {int(bad[0])} is degenerate (zero area)")


def rotation(degrees: np.ndarray) -> np.ndarray:
    """(3, 3) rotation turning by ``degrees`` (3,) about x, then y, then z (fixed axes)."""
    rx, ry, rz = np.radians(degrees)
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    about_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    about_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    about_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return about_z @ about_y @ about_x


def placed(mesh) -> np.ndarray:
    """(V, 3) m vertices of a mesh spec where its transform puts them: translate + R (scale v)."""
    vertices = np.array(mesh.vertices, dtype=float).reshape(-1, 3) * np.array(mesh.scale)
    if any(mesh.rotate_deg):
        vertices = vertices @ rotation(np.array(mesh.rotate_deg)).T
    return vertices + np.array(mesh.translate)


def heightfield_mesh(origin: np.ndarray, cell: np.ndarray, heights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a grid of heights (rows along y, columns along x).

    Returns:
        vertices (R*C, 3) and triangles (2 (R-1)(C-1), 3).
    """
    rows, cols = heights.shape
    xs = origin[0] + cell[0] * np.arange(cols)
    ys = origin[1] + cell[1] * np.arange(rows)
    gx, gy = np.meshgrid(xs, ys)
    vertices = np.stack([gx.ravel(), gy.ravel(), origin[2] + heights.ravel()], axis=1)
    index = np.arange(rows * cols).reshape(rows, cols)
    a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
    c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return vertices, triangles


def rectangle_mesh(center: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles spanning center +- u/2 +- v/2."""
    corners = np.array([center - (u + v) / 2, center + (u - v) / 2, center + (u + v) / 2, center + (v - u) / 2])
    return corners, np.array([[0, 1, 2], [0, 2, 3]])
