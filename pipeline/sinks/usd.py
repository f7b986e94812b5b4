"""Point caches for DCC tools: an OpenUSD stage and PLY files per frame.

``recording.usdc`` holds ``/World/Water`` and ``/World/Mist`` as ``UsdGeomPoints`` sampled at
the recorded frames, and ``/World/Solids`` as meshes and spheres. A scene with pools adds
``/World/Foam`` and ``/World/Bubbles`` (points prims as the water's, sampled at the water
frames) and ``/World/Pools/<name>``, each pool's surface as a ``UsdGeomMesh`` whose ``points``
(the inside cells' centres at z = level + wave height), ``extent`` and vertex
``primvars:displayColor`` (water blue to white by the foam per cell) are sampled at the water
frames and whose triangles are fixed; the pool's still polygon in ``/World/Solids`` is made
invisible (it would hide the surface). A moving solid's prim keeps its geometry where the scene
places it (a sphere about its own origin) and has a single ``xformOp:transform`` (matrix4d)
sampled at the water frames: its pose at the frame's time (``model.solids.pose``: a point the
scene places at x is at R x + offset), written in USD's row-vector convention (a point p is
moved as p M: the upper 3 x 3 of M is R transposed, its last row the translation, for a sphere
R c + offset with c its centre), so that DCC tools play the motion. Time codes are the water's
frame numbers (``timeCodesPerSecond`` = ``recording.fps``): the frame recorded at the step
ending nearest simulated time k / fps has time code k (mist frames, at their lower rate, land on
the same axis); recording every step (fps >= 1 / dt) samples at t fps instead. Z is up and the
unit is the metre, as in the simulation. The root layer names the run (``run_id``: the run
folder's name, also for a cache that ``falls export`` rebuilt) and its key facts.

Each points prim carries the names DCC importers translate:

* the schema attributes ``points``, ``velocities`` (m/s), ``widths`` (m, drawn diameter) and
  ``ids`` (the particle id, unique over the run), which importers map to their own names
  themselves (Houdini's ``P``, ``v``, point size and ``id``; Blender's USD importer,
  ``usd_reader_points.cc``, to the point cloud's positions, ``velocity``, ``radius`` =
  width / 2 and ``id``, a 32-bit int). Extra ``v`` or ``id`` primvars would only duplicate
  them.
* the primvars ``state`` (int32, :class:`sim.ParticleState`) and ``physical_radius`` (float,
  m; not ``radius``, which Blender's importer would copy over the radius it takes from the
  widths, shrinking the mist to its physical size). Blender copies an array primvar into a
  point attribute only if its type has a Blender counterpart (float, int32, uint8, float3,
  colour, bool, quaternion ...; there is no 64-bit integer attribute), and its point reader
  stops at the first primvar it cannot convert: the int64 ``particle_id`` primvar of earlier
  stages dropped itself and every primvar after it (``state``). So no primvar here is 64-bit;
  the id travels in ``ids`` (exact in Blender's int32 while ids stay below 2**31).
* mist is drawn ``2 x recording.mist_display_radius`` wide (its puffs are tens of microns):
  ``widths`` are display widths, ``primvars:physical_radius`` the physical size.
* ``extent``: the bounds of every point's sphere (half its width around it), as UsdGeom
  computes it; a frame with no points gets UsdGeom's empty range (min +FLT_MAX, max -FLT_MAX),
  which bounding-box caches read as "nothing here".

``ply/water_00042.ply`` (and ``mist_``, ``foam_``, ``bubbles_``: :data:`FRAME_NAME`) hold one
recorded frame each:
binary little-endian PLY vertices with x, y, z, vx, vy, vz (m/s), radius (physical, m), pscale
(the drawn radius, m: Houdini's point size; the mist's display radius), state (uint8) and id
(int32), the lowest common denominator of point-cloud readers.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pipeline import files
from pipeline.frames import Drawn, PoolGrid, surface_triangles
from pipeline.sinks.base import (
    POOL_COLOR,
    SOLID_COLOR,
    RunContext,
    StepFrame,
    pool_outlines,
    solid_drawables,
    surface_colors,
)

#: Water and mist colours in the stage (display colours, linear 0-1).
WATER_COLOR = (0.16, 0.43, 1.0)
MIST_COLOR = (0.88, 0.92, 0.96)
FOAM_COLOR = (0.98, 0.99, 1.0)
BUBBLE_COLOR = (0.67, 0.86, 1.0)


def row_matrix(pose: tuple[np.ndarray, np.ndarray], center: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) USD matrix (row vectors: p' = p M) of a solid's pose (R, offset) for a prim whose
    points the scene places (or, with ``center``, a sphere about its own origin at ``center``)."""
    rotation, offset = pose
    matrix = np.eye(4)
    matrix[:3, :3] = rotation.T
    matrix[3, :3] = offset if center is None else rotation @ center + offset
    return matrix


def time_code(time: float, fps: float, dt: float) -> float:
    """The stage time code of a frame recorded at simulated ``time`` s (see the module docstring)."""
    code = time * fps
    return float(round(code)) if fps * dt < 1.0 else code


class UsdSink:
    """Writes ``recording.usdc`` (see the module docstring); the stage is saved at close."""

    name = "usd"
    draws = True
    file_name = "recording.usdc"

    def open(self, context: RunContext) -> None:
        from pxr import Sdf, Usd, UsdGeom

        self.context = context
        # USD picks the file format by extension, so the partial file keeps ".usdc" last.
        self.path = context.partial_path(self.file_name)
        self.stage = Usd.Stage.CreateNew(str(self.path))
        stage, fps = self.stage, context.run.recording.fps
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        stage.SetStartTimeCode(0.0)
        stage.SetEndTimeCode(context.duration * fps)
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())
        layer = stage.GetRootLayer()
        layer.documentation = f"falls run {context.run_id}: scene {context.run.scene.name}, seed {context.seed}"
        layer.customLayerData = {key: str(value) for key, value in context.metadata.items()} | {
            "run_id": context.run_id
        }
        self.mist_radius = float(context.run.recording.mist_display_radius)
        self.points = {}
        kinds = [("Water", WATER_COLOR), ("Mist", MIST_COLOR)]
        if context.model.solids.pools:
            kinds += [("Foam", FOAM_COLOR), ("Bubbles", BUBBLE_COLOR)]
        for name, color in kinds:
            points = UsdGeom.Points.Define(stage, f"/World/{name}")
            points.CreateDisplayColorAttr([color])
            api = UsdGeom.PrimvarsAPI(points)
            primvars = (
                api.CreatePrimvar("state", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex),
                api.CreatePrimvar("physical_radius", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex),
            )
            self.points[name] = (points, *primvars)
        self._define_solids()
        self._define_pools()
        self.frames = 0

    def _define_pools(self) -> None:
        from pxr import UsdGeom

        self.surfaces = {}
        if not self.context.model.solids.pools:
            return
        UsdGeom.Scope.Define(self.stage, "/World/Pools")
        used: set[str] = set()
        for basin in self.context.model.solids.pools:
            mesh = UsdGeom.Mesh.Define(self.stage, f"/World/Pools/{_prim_name(basin.name, used)}")
            _, triangles = surface_triangles(np.asarray(basin.inside, dtype=bool))
            mesh.CreateFaceVertexCountsAttr(np.full(len(triangles), 3, dtype=np.int32))
            mesh.CreateFaceVertexIndicesAttr(triangles.astype(np.int32).ravel())
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            mesh.CreateDoubleSidedAttr(True)
            color = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
            self.surfaces[basin.name] = (mesh, color)

    def _define_solids(self) -> None:
        from pxr import Gf, UsdGeom

        UsdGeom.Scope.Define(self.stage, "/World/Solids")
        used: set[str] = set()
        #: (solid index, its xformOp:transform, a sphere's centre or None) of each moving solid.
        self.movers: list[tuple[int, UsdGeom.XformOp, np.ndarray | None]] = []
        outlines = pool_outlines(self.context.model)
        for index, item in enumerate(solid_drawables(self.context.model)):
            name = _prim_name(item["name"], used)
            color = tuple(float(c) / 255 for c in (POOL_COLOR if item["absorb"] else SOLID_COLOR)[:3])
            path = f"/World/Solids/{name}"
            if "radius" in item:
                sphere = UsdGeom.Sphere.Define(self.stage, path)
                sphere.CreateRadiusAttr(item["radius"])
                center = np.asarray(item["center"], dtype=float)
                if item["moves"]:  # its centre moves with it: the transform's samples place it
                    self.movers.append((index, sphere.AddTransformOp(), center))
                else:
                    UsdGeom.XformCommonAPI(sphere).SetTranslate(Gf.Vec3d(*map(float, center)))
                radius = item["radius"]
                sphere.CreateExtentAttr([(-radius, -radius, -radius), (radius, radius, radius)])
                sphere.CreateDisplayColorAttr([color])
                continue
            mesh = UsdGeom.Mesh.Define(self.stage, path)
            vertices = np.asarray(item["vertices"], dtype=np.float32)
            triangles = np.asarray(item["triangles"], dtype=np.int32)
            mesh.CreatePointsAttr(vertices)
            mesh.CreateFaceVertexCountsAttr(np.full(len(triangles), 3, dtype=np.int32))
            mesh.CreateFaceVertexIndicesAttr(triangles.ravel())
            mesh.CreateExtentAttr([tuple(map(float, vertices.min(axis=0))), tuple(map(float, vertices.max(axis=0)))])
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            mesh.CreateDoubleSidedAttr(True)
            mesh.CreateDisplayColorAttr([color])
            if index in outlines:  # a pool: its moving surface is /World/Pools/<name>
                mesh.MakeInvisible()
            if item["moves"]:
                self.movers.append((index, mesh.AddTransformOp(), None))

    def write(self, frame: StepFrame) -> None:
        if frame.drawing is None:
            return
        code = time_code(frame.time, self.context.run.recording.fps, self.context.run.scene.dt)
        drawing = frame.drawing
        for name, drawn in (
            ("Water", drawing.water),
            ("Mist", drawing.mist),
            ("Foam", drawing.foam),
            ("Bubbles", drawing.bubbles),
        ):
            if drawn is not None:
                self._sample(name, drawn, code)
        for grid in drawing.surfaces(self.context.model.solids.pools):
            self._sample_surface(grid, code)
        if drawing.water is not None:
            self._sample_movers(frame.time, code)
        self.frames += 1

    def _sample_movers(self, time: float, code: float) -> None:
        from pxr import Gf

        for index, op, center in self.movers:
            matrix = row_matrix(self.context.model.solids.pose(index, time), center)
            op.Set(Gf.Matrix4d(matrix.tolist()), code)

    def _sample_surface(self, grid: PoolGrid, code: float) -> None:
        from pxr import Vt

        mesh, color = self.surfaces[grid.name]
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(grid.vertices), code)
        if len(grid.vertices):
            extent = [tuple(map(float, grid.vertices.min(axis=0))), tuple(map(float, grid.vertices.max(axis=0)))]
            mesh.GetExtentAttr().Set(extent, code)
        rgb = (surface_colors(grid)[:, :3].astype(np.float32) / 255.0).astype(np.float32)
        color.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(rgb)), code)

    def _sample(self, name: str, drawn: Drawn, code: float) -> None:
        from pxr import UsdGeom, Vt

        points, state, physical_radius = self.points[name]
        position = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(drawn.position, dtype=np.float32))
        shown = np.full(len(drawn), self.mist_radius) if name == "Mist" else drawn.radius
        widths = Vt.FloatArray.FromNumpy((2.0 * shown).astype(np.float32))
        points.GetPointsAttr().Set(position, code)
        points.GetVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(drawn.velocity)), code)
        points.GetWidthsAttr().Set(widths, code)
        points.GetIdsAttr().Set(Vt.Int64Array.FromNumpy(drawn.id.astype(np.int64)), code)
        state.Set(Vt.IntArray.FromNumpy(drawn.state.astype(np.int32)), code)
        physical_radius.Set(Vt.FloatArray.FromNumpy(drawn.radius.astype(np.float32)), code)
        # UsdGeom's own bounds of the points' spheres (the empty range for no points).
        points.GetExtentAttr().Set(UsdGeom.Points.ComputeExtent(position, widths), code)

    def close(self, status: str) -> None:
        self.stage.GetRootLayer().customLayerData = {
            **self.stage.GetRootLayer().customLayerData,
            "status": status,
        }
        self.stage.Save()
        self.stage = None


class PlySink:
    """Writes ``ply/<class>_<frame>.ply`` per recorded frame (see the module docstring); the
    folder is ``ply.partial`` until the run completes."""

    name = "ply"
    draws = True
    file_name = "ply"  # a folder

    def open(self, context: RunContext) -> None:
        self.folder = context.partial_folder(self.file_name)
        self.counts = {"water": 0, "mist": 0, "foam": 0, "bubbles": 0}
        self.fps = context.run.recording.fps
        mist = float(context.run.recording.mist_display_radius)
        self.display_radius: dict[str, float | None] = {"water": None, "mist": mist, "foam": None, "bubbles": None}

    def write(self, frame: StepFrame) -> None:
        if frame.drawing is None:
            return
        number = round(frame.time * self.fps)  # the frame number, as the stage's time code
        drawing = frame.drawing
        for name, drawn in (
            ("water", drawing.water),
            ("mist", drawing.mist),
            ("foam", drawing.foam),
            ("bubbles", drawing.bubbles),
        ):
            if drawn is not None:
                write_ply(self.folder / f"{name}_{number:05d}.ply", drawn, frame.time, self.display_radius[name])
                self.counts[name] += 1

    def close(self, status: str) -> None:
        pass


#: The names of the PLY sink's frame files (what a later run may remove of an earlier run's ``ply``).
FRAME_NAME = re.compile(r"(water|mist|foam|bubbles)_[0-9]{5,}\.ply")

PLY_DTYPE = np.dtype(
    [(name, "<f4") for name in ("x", "y", "z", "vx", "vy", "vz", "radius", "pscale")] + [("state", "u1"), ("id", "<i4")]
)


def write_ply(path: Path, drawn: Drawn, time: float, display_radius: float | None = None) -> None:
    """One frame's particles as a binary little-endian PLY file (plyfile); ``pscale`` is the
    drawn radius: ``display_radius`` m for all (mist), else each particle's own radius."""
    from plyfile import PlyData, PlyElement

    records = np.empty(len(drawn), dtype=PLY_DTYPE)
    for k, axis in enumerate("xyz"):
        records[axis] = drawn.position[:, k]
        records[f"v{axis}"] = drawn.velocity[:, k] if len(drawn.velocity) else 0.0
    if len(drawn) and int(drawn.id.max()) >= 2**31:  # PLY has no 64-bit integers; DCC ids are int32
        raise ValueError("particle ids beyond 2^31 do not fit a PLY int property; use the usd sink")
    records["radius"], records["state"], records["id"] = drawn.radius, drawn.state, drawn.id
    records["pscale"] = drawn.radius if display_radius is None else display_radius
    element = PlyElement.describe(records, "vertex")
    ply = PlyData([element], text=False, byte_order="<", comments=[f"falls frame at t = {time:.6f} s, Z up, metres"])
    with files.create_new(path) as stream:  # a new file: never one someone put there, nor a symlink's target
        ply.write(stream)


def _prim_name(name: str, used: set[str]) -> str:
    """A valid, unique USD prim name for a solid's name."""
    clean = "".join(c if c.isalnum() or c == "_" else "_" for c in name) or "solid"
    if clean[0].isdigit():
        clean = f"_{clean}"
    unique, k = clean, 1
    while unique in used:
        k += 1
        unique = f"{clean}_{k}"
    used.add(unique)
    return unique
