"""Solids: compiled geometry and the swept particle-solid tests (the response is :mod:`sim.impacts`).

Every test is swept along the particle's path over the step, so nothing tunnels. A particle of
radius r touches a sphere of radius R when its centre reaches R + r, and a plane or triangle
when its centre comes within r of it (the surface seen shifted towards the particle by r).
Planes are one-sided; rectangles, polygons and meshes are two-sided.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sim import geometry, kernels, neighbors, vec
from sim.spec import (
    HeightfieldSpec,
    MeshSpec,
    PlaneSpec,
    PolygonSpec,
    RectangleSpec,
    SceneSpec,
    SphereSpec,
)

#: Distance (m) a particle is left off a surface after contact.
CONTACT_GAP = 1e-6
#: Triangle groups up to this size are culled by testing every bounding box; larger ones use a
#: KD-tree over triangle centroids.
DENSE_TRIANGLES = 256
#: Ratio of triangle sizes that share one centroid tree.
SIZE_CLASS = 2.0


@dataclass(frozen=True)
class CentroidTree:
    """A tree over the centroids of the group's ``triangles`` (K,) whose corners all lie within
    ``reach`` m of their centroid."""

    tree: cKDTree
    reach: float
    triangles: np.ndarray


def centroid_trees(centroid: np.ndarray, corners: np.ndarray) -> tuple[CentroidTree, ...]:
    """Trees over triangle centroids (T, 3) m, one per size class: triangles whose reach
    (largest centroid-to-corner distance) lies within a factor :data:`SIZE_CLASS` of each
    other share one, so each is searched only as far as its own triangles need."""
    reach = np.linalg.norm(corners - centroid[:, None, :], axis=2).max(axis=1)
    smallest = max(float(reach.min()), 1e-9)
    size_class = np.floor(np.log(np.maximum(reach, smallest) / smallest) / np.log(SIZE_CLASS)).astype(np.int64)
    trees = []
    for k in np.unique(size_class):
        members = np.flatnonzero(size_class == k)
        trees.append(CentroidTree(cKDTree(centroid[members]), float(reach[members].max()), members))
    return tuple(trees)


@dataclass(frozen=True)
class TriangleGroup:
    """The triangles of one solid: corner ``a`` (T, 3), edges ``e1``, ``e2`` (T, 3), unit
    ``normal`` (T, 3), ``dual1``/``dual2`` (T, 3) with q . dual = barycentric coordinate,
    bounding boxes ``low``/``high`` (T, 3), and for large groups ``trees`` over the centroids
    of triangles of similar size (a few large triangles, such as a cliff's faces, then do not
    widen every drop's search)."""

    solid: int
    a: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    normal: np.ndarray
    dual1: np.ndarray
    dual2: np.ndarray
    low: np.ndarray
    high: np.ndarray
    centroid: np.ndarray
    trees: tuple[CentroidTree, ...]


@dataclass(frozen=True)
class Solids:
    """All solids of a scene. ``names``/``kinds`` (S,) label each solid index; spheres and
    planes as arrays; triangles grouped per solid; ``meshes`` holds the drawable triangles."""

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    sphere_center: np.ndarray
    sphere_radius: np.ndarray
    sphere_solid: np.ndarray
    plane_point: np.ndarray
    plane_normal: np.ndarray
    plane_solid: np.ndarray
    triangle_groups: tuple[TriangleGroup, ...]
    meshes: tuple[tuple[int, np.ndarray, np.ndarray], ...]  # (solid, vertices, triangles)

    @property
    def count(self) -> int:
        return len(self.names)


def _triangle_group(solid: int, vertices: np.ndarray, triangles: np.ndarray) -> TriangleGroup:
    corners = vertices[triangles]
    a, e1, e2 = corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    normal = np.cross(e1, e2)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    # Dual basis in the plane: q = u e1 + v e2  =>  u = q . dual1, v = q . dual2.
    dual1 = np.cross(e2, normal)
    dual1 /= np.einsum("ij,ij->i", e1, dual1)[:, None]
    dual2 = np.cross(normal, e1)
    dual2 /= np.einsum("ij,ij->i", e2, dual2)[:, None]
    centroid = corners.mean(axis=1)
    trees = centroid_trees(centroid, corners) if len(triangles) > DENSE_TRIANGLES else ()
    return TriangleGroup(
        solid=solid,
        a=a,
        e1=e1,
        e2=e2,
        normal=normal,
        dual1=dual1,
        dual2=dual2,
        low=corners.min(axis=1),
        high=corners.max(axis=1),
        centroid=centroid,
        trees=trees,
    )


def compile_solids(spec: SceneSpec) -> Solids:
    spheres, planes, groups, meshes, names, kinds = [], [], [], [], [], []
    for index, solid in enumerate(spec.solids):
        names.append(solid.name or f"{solid.kind}_{index}")
        kinds.append(solid.kind)
        if isinstance(solid, SphereSpec):
            spheres.append((solid.center, solid.radius, index))
            continue
        if isinstance(solid, PlaneSpec):
            planes.append((solid.point, np.array(solid.normal) / np.linalg.norm(solid.normal), index))
            continue
        if isinstance(solid, RectangleSpec):
            vertices, triangles = geometry.rectangle_mesh(np.array(solid.center), np.array(solid.u), np.array(solid.v))
        elif isinstance(solid, PolygonSpec):
            vertices = np.array(solid.vertices, dtype=float)
            triangles = geometry.triangulate_polygon(vertices)
        elif isinstance(solid, MeshSpec):
            vertices, triangles = geometry.placed(solid), np.array(solid.triangles, dtype=np.int64)
        elif isinstance(solid, HeightfieldSpec):
            heights = solid.vertical_scale * np.array(solid.heights, dtype=float)
            vertices, triangles = geometry.heightfield_mesh(np.array(solid.origin), np.array(solid.cell), heights)
        else:
            raise TypeError(f"unknown solid {solid!r}")
        groups.append(_triangle_group(index, vertices, triangles))
        meshes.append((index, vertices, triangles))
    vec = lambda rows, k: np.array([r[k] for r in rows], dtype=float).reshape(-1, 3)  # noqa: E731
    return Solids(
        names=tuple(names),
        kinds=tuple(kinds),
        sphere_center=vec(spheres, 0),
        sphere_radius=np.array([s[1] for s in spheres], dtype=float),
        sphere_solid=np.array([s[2] for s in spheres], dtype=np.int32),
        plane_point=vec(planes, 0),
        plane_normal=vec(planes, 1),
        plane_solid=np.array([p[2] for p in planes], dtype=np.int32),
        triangle_groups=tuple(groups),
        meshes=tuple(meshes),
    )


# ---------------------------------------------------------------------------------------------
# Swept tests
# ---------------------------------------------------------------------------------------------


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
    offer's rows are ascending and distinct (one solid, or one group, hits a drop once)."""

    def __init__(self) -> None:
        self.parts: list[tuple] = []

    def offer(self, index: np.ndarray, fraction: np.ndarray, normal: np.ndarray, solid, contact: np.ndarray) -> None:
        if len(index):
            self.parts.append(
                (index, fraction, normal, np.broadcast_to(np.asarray(solid, dtype=np.int32), index.shape), contact)
            )

    def earliest(self) -> Hits:
        if not self.parts:
            empty = np.zeros(0)
            return Hits(
                np.zeros(0, dtype=np.intp), empty, np.zeros((0, 3)), np.zeros(0, dtype=np.int32), np.zeros((0, 3))
            )
        if len(self.parts) == 1:  # one solid's hits: rows already ascending and distinct
            index, fraction, normal, solid, contact = self.parts[0]
            return Hits(index, fraction, normal, np.ascontiguousarray(solid), contact)
        # Each row's earliest offer, the first offered among equal fractions (a NaN fraction
        # only where nothing else was offered): one pass over the offers, no sort.
        index, fraction, normal, solid, contact = (np.concatenate(column) for column in zip(*self.parts))
        rows = int(index.max()) + 1
        best, chosen = np.full(rows, np.nan), np.full(rows, -1, dtype=np.intp)
        ends = np.cumsum([len(part[0]) for part in self.parts])
        for start, end in zip(np.r_[0, ends[:-1]], ends):
            at, offered = index[start:end], fraction[start:end]
            held = best[at]
            better = (chosen[at] < 0) | (offered < held) | (np.isnan(held) & ~np.isnan(offered))
            best[at[better]] = offered[better]
            chosen[at[better]] = start + np.flatnonzero(better)
        keep = chosen[chosen >= 0]
        return Hits(index[keep], fraction[keep], normal[keep], solid[keep], contact[keep])


def _spheres(solids: Solids, start: np.ndarray, path: np.ndarray, radius: np.ndarray, hits: _Candidates) -> None:
    rows = np.empty(len(start), dtype=np.intp)
    for center, sphere_radius, solid in zip(solids.sphere_center, solids.sphere_radius, solids.sphere_solid):
        # A compiled pass finds the few drops that may come near; numpy tests them exactly.
        rows_near = rows[: kernels.near_sphere(start, path, radius, center, float(sphere_radius), rows)]
        reach = sphere_radius + radius[rows_near]
        relative = start[rows_near] - center
        distance = np.sqrt(np.einsum("ij,ij->i", relative, relative))
        path_length = np.sqrt(np.einsum("ij,ij->i", path[rows_near], path[rows_near]))
        close = np.flatnonzero(distance - path_length < reach)
        near = rows_near[close]
        if len(near) == 0:
            continue
        rel, d, r_total = relative[close], path[near], reach[close]
        a = np.einsum("ij,ij->i", d, d)
        b = np.einsum("ij,ij->i", rel, d)
        c = np.einsum("ij,ij->i", rel, rel) - r_total**2
        inside = c < 0
        disc = b * b - a * c
        root = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.where(a > 0, a, 1.0)
        hit = inside | ((a > 0) & (b < 0) & (disc >= 0) & (root <= 1.0))
        fraction = np.where(inside, 0.0, root)[hit]
        at = rel[hit] + fraction[:, None] * d[hit]
        normal = vec.unit(at)
        contact = center + normal * r_total[hit][:, None]
        hits.offer(near[hit], fraction, normal, solid, contact)


def _planes(solids: Solids, start: np.ndarray, path: np.ndarray, radius: np.ndarray, hits: _Candidates) -> None:
    """Each plane's hits, in one compiled pass over the moves (:func:`sim.kernels.plane_hits`)."""
    count = len(radius)
    rows, fraction, contact = np.empty(count, dtype=np.intp), np.empty(count), np.empty((count, 3))
    for point, normal, solid in zip(solids.plane_point, solids.plane_normal, solids.plane_solid):
        found = kernels.plane_hits(start, path, radius, float(point @ normal), normal, rows, fraction, contact)
        if found:
            # Copied out, so that the scratch serves the next plane and is freed with the call.
            normals = np.broadcast_to(normal, (found, 3)).copy()
            hits.offer(rows[:found].copy(), fraction[:found].copy(), normals, solid, contact[:found].copy())


def _near_group(group: TriangleGroup, start: np.ndarray, path: np.ndarray, margin: float, active) -> np.ndarray:
    """Rows among ``active`` whose swept box (``start`` to ``start`` + ``path``, (N, 3) m, grown
    by ``margin`` m) overlaps the group's bounding box."""
    rows = np.empty(len(start), dtype=np.intp)
    return rows[: kernels.near_box(start, path, margin, group.low.min(axis=0), group.high.max(axis=0), active, rows)]


def _tree_candidates(group: TriangleGroup, centre: np.ndarray, rows: np.ndarray, extra: float):
    """(row, triangle) pairs of a large group: the triangles whose centroid lies within their
    size class's reach plus ``extra`` m of a ``centre`` (K, 3) m of ``rows`` (K,)."""
    found = neighbors.build_tree(centre)
    drops, triangles = [np.zeros(0, dtype=np.intp)], [np.zeros(0, dtype=np.intp)]
    for part in group.trees:
        pairs = found.sparse_distance_matrix(part.tree, part.reach + extra, output_type="ndarray")
        drops.append(rows[pairs["i"]])
        triangles.append(part.triangles[pairs["j"]])
    return np.concatenate(drops), np.concatenate(triangles)


def _triangles(solids: Solids, start, path, radius, hits: _Candidates, active) -> None:
    """Each drop's earliest hit on each solid made of triangles (see :func:`sim.kernels.sweep_boxes`)."""
    n = len(start)
    margin = float(radius.max(initial=0.0))
    best = np.full(n, np.inf)
    normal, contact = np.empty((n, 3)), np.empty((n, 3))
    for group in solids.triangle_groups:
        near = _near_group(group, start, path, margin, active)
        if len(near) == 0:
            continue
        geometry = (group.a, group.normal, group.dual1, group.dual2)
        if not group.trees:
            boxes = (group.low, group.high)
            kernels.sweep_boxes(near, start, path, radius, margin, *geometry, *boxes, best, normal, contact)
        else:
            begin = start[near]
            end = begin + path[near]
            middle = 0.5 * (begin + end)
            half = 0.5 * vec.norm(end - begin).max()
            drops, triangles = _tree_candidates(group, middle, near, half + margin)
            kernels.sweep_pairs(drops, triangles, start, path, radius, *geometry, best, normal, contact)
        hit = near[np.isfinite(best[near])]
        if len(hit):
            hits.offer(hit, best[hit], normal[hit], group.solid, contact[hit])
            best[hit] = np.inf


def first_hits(
    solids: Solids, start: np.ndarray, path: np.ndarray, radius: np.ndarray, active: np.ndarray | None = None
) -> Hits:
    """Earliest contact of each particle moving from ``start`` by ``path`` (N, 3) m with
    ``radius`` (N,) m; only rows where ``active`` (N,) bool are tested."""
    n = len(start)
    found = _Candidates()
    if n == 0 or solids.count == 0:
        return found.earliest()
    if active is None:
        active = np.ones(n, dtype=bool)
    if len(solids.sphere_solid) or len(solids.plane_solid):
        index = np.flatnonzero(active)
        # Testing everyone and dropping the inactive is cheaper than gathering most rows.
        everyone = len(index) > n // 2
        sub = _Candidates()
        arrays = (start, path, radius) if everyone else (start[index], path[index], radius[index])
        if len(solids.sphere_solid):
            _spheres(solids, *arrays, sub)
        if len(solids.plane_solid):
            _planes(solids, *arrays, sub)
        for rows, fraction, normal, solid, contact in sub.parts:
            if everyone:
                keep = active[rows]
                found.offer(rows[keep], fraction[keep], normal[keep], solid[keep], contact[keep])
            else:
                found.offer(index[rows], fraction, normal, solid, contact)
    if solids.triangle_groups:
        _triangles(solids, start, path, radius, found, active)
    return found.earliest()


def near_surface(solids: Solids, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(N,) bool: ``points`` (N, 3) m within ``reach`` (N,) m of a solid's surface (for
    triangles: of a face, measured along its normal inside its outline; for one-sided planes:
    on or behind it)."""
    near = np.zeros(len(points), dtype=bool)
    if len(points) == 0 or solids.count == 0:
        return near
    for center, sphere_radius in zip(solids.sphere_center, solids.sphere_radius):
        gap = points - center
        near |= vec.norm(gap) < sphere_radius + reach
    for point, normal in zip(solids.plane_point, solids.plane_normal):
        near |= vec.along(points, normal) - float(point @ normal) < reach
    margin = float(reach.max())
    still = np.zeros_like(points)
    for group in solids.triangle_groups:
        rows = _near_group(group, points, still, margin, ~near)
        if len(rows) == 0:
            continue
        if group.trees:
            candidates, triangles = _tree_candidates(group, points[rows], rows, margin)
            kernels.near_pairs(
                candidates, triangles, points, reach, group.a, group.normal, group.dual1, group.dual2, near
            )
            continue
        found = np.zeros(len(rows), dtype=bool)
        geometry = (group.a, group.normal, group.dual1, group.dual2, group.low, group.high)
        kernels.near_faces(points[rows], reach[rows], margin, *geometry, found)
        near[rows[found]] = True
    return near
