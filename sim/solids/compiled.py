"""Solids compiled for the swept tests: spheres and planes as arrays, everything else as
triangles (rectangles, polygons, meshes, heightfields), grouped per solid, with trees over
the centroids of large groups."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from sim import geometry
from sim.spec import (
    HeightfieldSpec,
    MeshSpec,
    PlaneSpec,
    PolygonSpec,
    PoolSpec,
    RectangleSpec,
    SceneSpec,
    SphereSpec,
)

#: Triangle groups up to this size are culled by testing every bounding box; larger ones use a
#: KD-tree over triangle centroids.
DENSE_TRIANGLES = 256
#: Ratio of triangle sizes that share one centroid tree.
SIZE_CLASS = 2.0
#: Most cells of a large group's grid per triangle (:func:`triangle_grid`); a triangle whose
#: box spans more than GRID_SPAN cells on an axis is one every move tests by its box.
GRID_CELLS_PER_TRIANGLE = 8
GRID_SPAN = 4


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
class TriangleGrid:
    """A large group's triangles binned by their bounding boxes in a uniform grid of ``cells``
    (3,) cubes of side ``size`` m from ``origin`` (3,): cell c = (x ny + y) nz + z holds
    ``members[first[c]:first[c + 1]]`` (ascending), every triangle whose box meets it, but the
    ``large`` ones, whose box spans more than GRID_SPAN cells on some axis (a cliff's faces):
    every move tests those by their boxes."""

    origin: np.ndarray
    size: float
    cells: np.ndarray
    first: np.ndarray
    members: np.ndarray
    large: np.ndarray


def _cell(x: np.ndarray, origin: np.ndarray, size: float, cells: np.ndarray) -> np.ndarray:
    """Cell indices (clipped to the grid) along each axis of points ``x`` (N, 3)."""
    return np.clip(np.floor((x - origin) / size), 0, cells - 1).astype(np.int64)


def triangle_grid(low: np.ndarray, high: np.ndarray) -> TriangleGrid:
    """The grid of triangles with boxes ``low``..``high`` (T, 3) m: cells twice the median
    triangle's longest side (so a triangle meets a few), coarser if there would be more than
    GRID_CELLS_PER_TRIANGLE a triangle (a closed mesh's empty inside)."""
    origin, top = low.min(axis=0), high.max(axis=0)
    size = max(2.0 * float(np.median((high - low).max(axis=1))), 1e-6 * float((top - origin).max()), 1e-9)
    while np.prod(np.floor((top - origin) / size) + 1) > GRID_CELLS_PER_TRIANGLE * len(low):
        size *= 2.0
    cells = (np.floor((top - origin) / size) + 1).astype(np.int64)
    lo, hi = _cell(low, origin, size, cells), _cell(high, origin, size, cells)
    span = hi - lo + 1
    large = np.flatnonzero((span > GRID_SPAN).any(axis=1))
    small = np.flatnonzero((span <= GRID_SPAN).all(axis=1))
    count = np.prod(span[small], axis=1)
    triangle = np.repeat(small, count)
    k = np.arange(len(triangle)) - np.repeat(np.cumsum(count) - count, count)  # each one's own cells
    sy, sz = span[triangle, 1], span[triangle, 2]
    x, y, z = lo[triangle, 0] + k // (sy * sz), lo[triangle, 1] + (k // sz) % sy, lo[triangle, 2] + k % sz
    cell = (x * cells[1] + y) * cells[2] + z
    order = np.argsort(cell, kind="stable")  # by cell, each cell's triangles ascending
    first = np.searchsorted(cell[order], np.arange(int(np.prod(cells)) + 1)).astype(np.int64)
    return TriangleGrid(origin, size, cells, first, triangle[order].astype(np.int64), large.astype(np.int64))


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
    grid: TriangleGrid | None = None  # for large groups (with ``trees``): the swept test's cull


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
    #: The pools (:class:`sim.waves.Basin`), and their surfaces as they stand during a step
    #: (:class:`sim.solids.pool.Standing`; empty: still, see :meth:`standing_as`).
    pools: tuple = ()
    standing: tuple = ()
    #: The moving solids (:class:`sim.solids.motion.Rigid`, each with its own geometry; the
    #: arrays above hold the resting ones only), posed for a step by :meth:`moving_at`.
    movers: tuple = ()
    #: The movers' poses over the step as arrays (:class:`sim.solids.motion.Frames`), and the
    #: triangles of the small ones in one set (:class:`sim.solids.sweep.MoverTriangles`).
    frames: Any = None
    mover_triangles: Any = None

    def standing_as(self, standing: tuple) -> Solids:
        """These solids with the pools' surfaces ``standing`` (one per pool)."""
        return dataclasses.replace(self, standing=standing)

    def moving_at(self, t0: float, dt: float) -> Solids:
        """These solids with the moving ones posed for the step [t0, t0 + dt]."""
        from sim.solids.motion import Frames

        return dataclasses.replace(self, frames=Frames.at(self.movers, t0, dt))

    def mover(self, solid: int):
        """The :class:`~sim.solids.motion.Rigid` of solid index ``solid``, or None if it rests."""
        return next((m for m in self.movers if m.solid == solid), None)

    def surface_velocity(self, solid: np.ndarray, contact: np.ndarray, tau: np.ndarray) -> np.ndarray | None:
        """(K, 3) m/s of the surfaces of ``solid`` (K,) at ``contact`` (K, 3) at step fractions
        ``tau`` (K,); None when none of them moves."""
        if not self.movers:
            return None
        which = self.mover_index[solid]
        moving = np.flatnonzero(which >= 0)
        if len(moving) == 0:
            return None
        velocity = np.zeros_like(contact)
        velocity[moving] = self.frames.velocity(contact[moving], which[moving], tau[moving])
        return velocity

    @functools.cached_property
    def mover_index(self) -> np.ndarray:
        """(S,) each solid's index among the movers, -1 for a resting one."""
        index = np.full(len(self.names), -1, dtype=np.intp)
        index[[m.solid for m in self.movers]] = np.arange(len(self.movers))
        return index

    def pose(self, solid: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), offset (3,)): where solid ``solid`` is at time ``t`` s (a point the scene
        places at x is at R x + offset; the identity for a resting solid)."""
        mover = self.mover(solid)
        return mover.pose(t) if mover is not None else (np.eye(3), np.zeros(3))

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
    large = len(triangles) > DENSE_TRIANGLES
    trees = centroid_trees(centroid, corners) if large else ()
    low, high = corners.min(axis=1), corners.max(axis=1)
    return TriangleGroup(
        solid=solid,
        a=a,
        e1=e1,
        e2=e2,
        normal=normal,
        dual1=dual1,
        dual2=dual2,
        low=low,
        high=high,
        centroid=centroid,
        trees=trees,
        grid=triangle_grid(low, high) if large else None,
    )


def compile_solids(spec: SceneSpec) -> Solids:
    """The scene's solids: the resting ones in the arrays, each moving one with its own."""
    from sim.solids.motion import compile_rigid

    resting = [(i, s) for i, s in enumerate(spec.solids) if not s.motion.moves]
    solids = _compile(resting, spec)
    movers = []
    for index, solid in enumerate(spec.solids):
        if solid.motion.moves:
            body = _compile([(index, solid)], spec)
            centre, reach = _bounding_ball(body)
            movers.append(compile_rigid(solid.motion, index, body, centre, reach))
    names = tuple(solid.name or f"{solid.kind}_{index}" for index, solid in enumerate(spec.solids))
    kinds = tuple(solid.kind for solid in spec.solids)
    meshes = sorted(solids.meshes + tuple(m for mover in movers for m in mover.body.meshes), key=lambda m: m[0])
    from sim.solids.sweep import MoverTriangles

    return dataclasses.replace(
        solids,
        names=names,
        kinds=kinds,
        meshes=tuple(meshes),
        movers=tuple(movers),
        mover_triangles=MoverTriangles.of(tuple(movers)),
    )


def _bounding_ball(body: Solids) -> tuple[np.ndarray, float]:
    """A ball holding one solid's geometry (infinite for a plane)."""
    if len(body.plane_solid):
        return np.zeros(3), float("inf")
    if len(body.sphere_solid):
        return body.sphere_center[0].copy(), float(body.sphere_radius[0])
    vertices = body.meshes[0][1]
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    centre = 0.5 * (low + high)
    return centre, float(np.linalg.norm(vertices - centre, axis=1).max())


def _compile(items: list, spec: SceneSpec) -> Solids:
    from sim import waves
    from sim.solids.pool import Standing

    spheres, planes, groups, meshes, names, kinds, pools = [], [], [], [], [], [], []
    for index, solid in items:
        names.append(solid.name or f"{solid.kind}_{index}")
        kinds.append(solid.kind)
        if isinstance(solid, PoolSpec):  # swept against its moving surface; drawn still here
            pools.append(waves.compile_basin(solid, index, names[-1], spec.physics))
            _, _, outline = waves.region(solid)
            vertices = np.column_stack([outline, np.full(len(outline), pools[-1].level)])
            meshes.append((index, vertices, geometry.triangulate_polygon(vertices)))
            continue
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
        pools=tuple(pools),
        standing=tuple(Standing.still(basin) for basin in pools),
    )
