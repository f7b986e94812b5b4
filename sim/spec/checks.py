"""Checks that span fields of a scene: non-zero directions, finite vectors, windows, meshes
that triangulate, materials that exist, emission that can fit."""

from __future__ import annotations

import math
import re

import numpy as np

from sim.spec.curve import Curve, key_values
from sim.spec.fields import CHECKS, MAX_GUST_KNOTS, MAX_LIP_POINTS, MAX_POLYGON_VERTICES, SpecError
from sim.spec.scene import (
    AreaSpec,
    BoundsSpec,
    DropSizeSpec,
    HeightfieldSpec,
    LipSpec,
    MeshSpec,
    MotionSpec,
    NozzleSpec,
    PlaneSpec,
    PolygonSpec,
    PoolSpec,
    RectangleSpec,
    SceneSpec,
    SphereSpec,
    WindKind,
    WindSpec,
)


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _nonzero(vector: tuple[float, ...], path: str) -> None:
    if not all(math.isfinite(c) for c in vector) or math.hypot(*vector) < 1e-12:
        raise SpecError(path, f"must be a finite non-zero vector, got {list(vector)}")


def _finite(vector: tuple[float, ...], path: str) -> None:
    if not all(math.isfinite(c) for c in vector):
        raise SpecError(path, f"must be finite, got {list(vector)}")


def _each(value, path: str, check) -> None:
    """``check(value, path)`` on a plain value, or on each key's value of a curve."""
    if isinstance(value, Curve):
        for i, v in enumerate(value.values):
            check(v, f"{path}.keys.{i}.1")
    else:
        check(value, path)


def _check_drops(spec: DropSizeSpec, path: str) -> None:
    for radius in key_values(spec.radius):
        low = spec.min_radius or radius / 4
        high = spec.max_radius if math.isfinite(spec.max_radius) else radius * 4
        if not low <= radius <= high:
            raise SpecError(_join(path, "radius"), f"must lie in [min_radius, max_radius] = [{low}, {high}]")


def _nonzero_curve(value, path: str) -> None:
    """A direction: non-zero at every key and, between keys, never turning through zero
    (sampled densely: linear keys pointing opposite ways pass through it)."""
    _each(value, path, _nonzero)
    if isinstance(value, Curve) and len(value.keys) > 1:
        from sim.curves import compile_track

        track = compile_track(value)
        times = np.array(value.times)
        t = (times[:-1, None] + np.diff(times)[:, None] * np.linspace(0.0, 1.0, 65)[None, :]).ravel()
        sizes = np.linalg.norm(track.values(t), axis=1)
        keys = np.linalg.norm(np.array(value.values, dtype=float), axis=1)
        if sizes.min() < 1e-3 * keys.min():
            at = float(t[np.argmin(sizes)])
            raise SpecError(path, f"passes through zero near t = {at:g} s: a direction must never vanish")


def _check_window(spec: NozzleSpec | LipSpec | AreaSpec, path: str) -> None:
    if spec.stop <= spec.start:
        raise SpecError(_join(path, "stop"), f"must be > start ({spec.start}), got {spec.stop}")


def _check_nozzle(spec: NozzleSpec, path: str) -> None:
    _each(spec.position, _join(path, "position"), _finite)
    _nonzero_curve(spec.direction, _join(path, "direction"))
    _check_window(spec, path)


def _check_lip(spec: LipSpec, path: str) -> None:
    if not 2 <= len(spec.points) <= MAX_LIP_POINTS:
        raise SpecError(_join(path, "points"), f"needs 2 to {MAX_LIP_POINTS} points, got {len(spec.points)}")
    for i, p in enumerate(spec.points):
        _finite(p, _join(path, f"points.{i}"))
    segments = np.diff(np.array(spec.points)[:, :2], axis=0)
    if np.any(np.hypot(segments[:, 0], segments[:, 1]) < 1e-9):
        raise SpecError(_join(path, "points"), "consecutive points must differ horizontally")
    _each(spec.velocity, _join(path, "velocity"), _finite)
    _each(spec.offset, _join(path, "offset"), _finite)
    _check_window(spec, path)


def _check_area(spec: AreaSpec, path: str) -> None:
    _each(spec.center, _join(path, "center"), _finite)
    if min(spec.size) <= 0 or not all(math.isfinite(s) for s in spec.size):
        raise SpecError(_join(path, "size"), f"must be two positive lengths, got {list(spec.size)}")
    _each(spec.velocity, _join(path, "velocity"), _finite)
    _check_window(spec, path)


def _check_sphere(spec: SphereSpec, path: str) -> None:
    _finite(spec.center, _join(path, "center"))


def _check_plane(spec: PlaneSpec, path: str) -> None:
    _finite(spec.point, _join(path, "point"))
    _nonzero(spec.normal, _join(path, "normal"))


def _check_rectangle(spec: RectangleSpec, path: str) -> None:
    _finite(spec.center, _join(path, "center"))
    _nonzero(spec.u, _join(path, "u"))
    _nonzero(spec.v, _join(path, "v"))
    if np.linalg.norm(np.cross(spec.u, spec.v)) < 1e-9 * np.linalg.norm(spec.u) * np.linalg.norm(spec.v) + 1e-18:
        raise SpecError(_join(path, "v"), "must not be parallel to u (degenerate rectangle)")


def _check_polygon(spec: PolygonSpec, path: str) -> None:
    from sim.geometry import GeometryError, triangulate_polygon

    if len(spec.vertices) > MAX_POLYGON_VERTICES:
        raise SpecError(
            _join(path, "vertices"),
            f"has {len(spec.vertices)} vertices; a polygon has at most {MAX_POLYGON_VERTICES} "
            '(use kind = "mesh" for more)',
        )
    try:
        triangulate_polygon(np.array(spec.vertices, dtype=float))
    except GeometryError as error:
        raise SpecError(_join(path, "vertices"), str(error)) from None


def _check_mesh(spec: MeshSpec, path: str) -> None:
    from sim.geometry import GeometryError, check_mesh, placed

    if not spec.vertices and spec.file:
        raise SpecError(_join(path, "file"), "is read by the scene loader (pipeline.scenes.load); sim reads no files")
    if not spec.vertices or not spec.triangles:
        raise SpecError(_join(path, "vertices"), "a mesh needs vertices and triangles, or a file")
    _finite(spec.translate, _join(path, "translate"))
    _finite(spec.rotate_deg, _join(path, "rotate_deg"))
    if not all(math.isfinite(c) and c != 0 for c in spec.scale):
        raise SpecError(_join(path, "scale"), f"must be three finite non-zero factors, got {list(spec.scale)}")
    try:
        check_mesh(placed(spec), np.array(spec.triangles).reshape(-1, 3))
    except GeometryError as error:
        raise SpecError(_join(path, "triangles"), str(error)) from None


def _check_heightfield(spec: HeightfieldSpec, path: str) -> None:
    if not spec.heights and spec.file:
        raise SpecError(_join(path, "file"), "is read by the scene loader (pipeline.scenes.load); sim reads no files")
    rows = {len(r) for r in spec.heights}
    if len(spec.heights) < 2 or len(rows) != 1 or rows.pop() < 2:
        raise SpecError(_join(path, "heights"), "must be a rectangular grid of at least 2 x 2 numbers")
    if min(spec.cell) <= 0:
        raise SpecError(_join(path, "cell"), f"must be two positive lengths, got {list(spec.cell)}")


def _check_pool(spec: PoolSpec, path: str) -> None:
    from sim import waves
    from sim.geometry import GeometryError, triangulate_polygon

    if spec.vertices:
        if len(spec.vertices) > MAX_POLYGON_VERTICES:
            count = len(spec.vertices)
            raise SpecError(_join(path, "vertices"), f"has {count} vertices; at most {MAX_POLYGON_VERTICES}")
        flat = np.column_stack([np.array(spec.vertices, dtype=float), np.zeros(len(spec.vertices))])
        try:
            triangulate_polygon(flat)
        except GeometryError as error:
            raise SpecError(_join(path, "vertices"), str(error)) from None
    elif not all(hi > lo for lo, hi in zip(spec.min, spec.max)):
        raise SpecError(
            _join(path, "max"),
            f"a pool is the rectangle [min, max] (x, y) or a polygon of vertices: max must exceed min, "
            f"got min={list(spec.min)} max={list(spec.max)}",
        )
    low, high, _ = waves.region(spec)
    size = (float(high[0] - low[0]), float(high[1] - low[1]))
    ny, nx = waves.grid_shape(size, spec.cell)
    if ny * nx > waves.MAX_CELLS:
        smallest = math.sqrt(size[0] * size[1] / waves.MAX_CELLS)
        raise SpecError(
            _join(path, "cell"),
            f"{spec.cell:g} m asks for {nx} x {ny} = {nx * ny} wave cells; at most {waves.MAX_CELLS} "
            f"(cell >= {smallest:.3g} m)",
        )


def _check_wind(spec: WindSpec, path: str) -> None:
    _nonzero_curve(spec.direction, _join(path, "direction"))
    if spec.kind is WindKind.REGION:
        if isinstance(spec.region_min, Curve) or isinstance(spec.region_max, Curve):
            _check_moving_region(spec, path)
            return
        if any(lo >= hi for lo, hi in zip(spec.region_min, spec.region_max)):
            raise SpecError(_join(path, "region_max"), "must exceed region_min on every axis")
        if all(math.isinf(c) for c in spec.region_min + spec.region_max):
            raise SpecError(_join(path, "region_min"), "a region wind needs region_min/region_max")


def _check_moving_region(spec: WindSpec, path: str) -> None:
    """A region that follows curves: region_max exceeds region_min on every axis at every key
    of either and densely between them (a curve's values are finite)."""
    from sim.curves import compile_track

    times = sorted({t for v in (spec.region_min, spec.region_max) if isinstance(v, Curve) for t in v.times})
    grid = np.array(times, dtype=float)
    if len(grid) > 1:
        grid = np.unique(np.concatenate([grid, np.linspace(grid[0], grid[-1], 64 * len(grid))]))

    def at(value) -> np.ndarray:
        if isinstance(value, Curve):
            return compile_track(value).values(grid)
        return np.broadcast_to(np.array(value, dtype=float), (len(grid), 3))

    low, high = at(spec.region_min), at(spec.region_max)
    bad = np.flatnonzero(np.any(low >= high, axis=1))
    if len(bad):
        when = f"fails at t = {grid[bad[0]]:g} s"
        raise SpecError(_join(path, "region_max"), f"must exceed region_min on every axis ({when})")


def _check_motion(spec: MotionSpec, path: str) -> None:
    if math.hypot(*spec.axis) < 1e-12:
        raise SpecError(_join(path, "axis"), f"a rotation axis must have a length, got {list(spec.axis)}")
    _finite(spec.pivot, _join(path, "pivot"))
    _each(spec.translate, _join(path, "translate"), _finite)


def _check_moving_solids(spec: SceneSpec) -> None:
    """Pools stay put; a moving solid turns at most MAX_TURN_DEG in a step (its frame's chord
    stays near the true relative path)."""
    from sim.solids.motion import MAX_TURN_DEG, largest_turn_rate

    for i, solid in enumerate(spec.solids):
        if not solid.motion.moves:
            continue
        if isinstance(solid, PoolSpec):
            raise SpecError(f"solids.{i}.motion", "a pool cannot move (its waves live on a grid fixed in the world)")
        per_step = largest_turn_rate(solid.motion) * spec.dt
        if per_step > MAX_TURN_DEG:
            raise SpecError(
                f"solids.{i}.motion",
                f"turns up to {per_step:.3g} degrees in a step of {spec.dt:g} s; at most {MAX_TURN_DEG:g} "
                f"(dt <= {MAX_TURN_DEG / largest_turn_rate(solid.motion):.3g} s, or turn slower)",
            )


def _check_bounds_box(spec: BoundsSpec, path: str) -> None:
    if any(lo >= hi for lo, hi in zip(spec.min, spec.max)):
        raise SpecError(
            _join(path, "max"), f"must exceed min on every axis, got min={list(spec.min)} max={list(spec.max)}"
        )


CHECKS.update(
    {
        DropSizeSpec: _check_drops,
        NozzleSpec: _check_nozzle,
        LipSpec: _check_lip,
        AreaSpec: _check_area,
        SphereSpec: _check_sphere,
        PlaneSpec: _check_plane,
        RectangleSpec: _check_rectangle,
        PolygonSpec: _check_polygon,
        MeshSpec: _check_mesh,
        HeightfieldSpec: _check_heightfield,
        PoolSpec: _check_pool,
        WindSpec: _check_wind,
        MotionSpec: _check_motion,
        BoundsSpec: _check_bounds_box,
        SceneSpec: lambda spec, _path: _check_scene(spec),
    }
)


#: A scene name becomes folder and file names (outputs/<name>/, baselines/<name>.json): letters,
#: digits, '_', '.', '-', starting with a letter or digit, at most 64 characters.
SCENE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def _check_pools(spec: SceneSpec) -> None:
    """Pools lie inside the bounds, and their rectangles (where their waves live) do not overlap."""
    from sim import waves

    boxes: list[tuple[int, tuple[np.ndarray, np.ndarray]]] = []
    for i, pool in spec.pools:
        low, high, _ = waves.region(pool)
        inside = all(spec.bounds.min[a] <= low[a] and high[a] <= spec.bounds.max[a] for a in range(2))
        levels = key_values(pool.level)  # a curve stays between its keys
        if not (inside and all(spec.bounds.min[2] < level < spec.bounds.max[2] for level in levels)):
            shown = f"{levels[0]:g}" if len(levels) == 1 else f"{min(levels):g} to {max(levels):g}"
            raise SpecError(
                f"solids.{i}",
                f"pool [{low[0]:g}, {high[0]:g}] x [{low[1]:g}, {high[1]:g}] at level {shown} m must lie "
                f"inside the bounds {list(spec.bounds.min)} .. {list(spec.bounds.max)}",
            )
        for j, (other_low, other_high) in boxes:
            if all(low[a] < other_high[a] and other_low[a] < high[a] for a in range(2)):
                raise SpecError(
                    f"solids.{i}", f"pool overlaps the pool solids.{j}: their bounding rectangles must not overlap"
                )
        boxes.append((i, (low, high)))


def _check_scene(spec: SceneSpec) -> None:
    if not SCENE_NAME.fullmatch(spec.name):
        raise SpecError(
            "name",
            f"{spec.name[:80]!r} cannot name files: use letters, digits, '_', '.' and '-', "
            "starting with a letter or digit, at most 64 characters",
        )
    names = {name for name, _ in spec.materials} | {"default"}
    for i, solid in enumerate(spec.solids):
        if solid.material not in names:
            raise SpecError(
                f"solids.{i}.material", f"unknown material {solid.material!r}; defined: {', '.join(sorted(names))}"
            )
    _check_pools(spec)
    _check_moving_solids(spec)
    for i, wind in enumerate(spec.winds):
        if spec.duration / wind.gust_period > MAX_GUST_KNOTS:  # every wind draws its gust noise
            raise SpecError(
                f"winds.{i}.gust_period",
                f"{wind.gust_period:g} s asks for {spec.duration / wind.gust_period:.3g} gust changes over the "
                f"{spec.duration:g} s run; at most {MAX_GUST_KNOTS} "
                f"(gust_period >= {spec.duration / MAX_GUST_KNOTS:.3g} s)",
            )
    per_step = sum(max(key_values(e.rate)) for e in spec.emitters) * spec.dt
    if per_step > spec.max_particles:
        raise SpecError(
            "max_particles",
            f"emitters release {per_step:.0f} drops per step (sum of rates x dt) which can never fit in "
            f"max_particles = {spec.max_particles}; raise max_particles or lower the rates",
        )
