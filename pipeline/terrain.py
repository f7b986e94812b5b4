"""Terrain and obstacles from files, read where a scene file names them.

A ``kind = "mesh"`` solid may give ``file = "cliff.obj"`` instead of ``vertices`` and
``triangles``: any format trimesh reads (OBJ, STL, PLY, glTF/GLB, OFF, ...), its scenes
flattened with their node transforms. A ``kind = "heightfield"`` solid may give a grid file
instead of ``heights``: a PNG (16-bit grey, or 8-bit) whose top row is the far (+y) edge, as a
map is drawn, or a ``.npy`` array whose row k lies at y = origin.y + k cell.y. Paths are relative
to the scene file. The contents go into the scene as plain numbers before it is validated, so
the simulation core never reads a file; each file's SHA-256 joins the scene's hash, so a changed
mesh is a changed scene.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

#: Largest terrain file read, bytes.
MAX_FILE_BYTES = 512 * 1024 * 1024
#: Most triangles a mesh file may hold.
MAX_TRIANGLES = 2_000_000
#: Most samples a heightfield grid may hold (4097 x 4097: a 4k DEM tile).
MAX_GRID_SAMPLES = 4097 * 4097
#: File suffixes read as meshes (by trimesh) and as height grids.
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".gltf", ".glb", ".off")
GRID_SUFFIXES = (".png", ".npy")


class TerrainError(ValueError):
    """A terrain file cannot be used: ``path`` is the scene field, ``message`` says why."""

    def __init__(self, path: str, message: str):
        self.path, self.message = path, message
        super().__init__(f"{path}: {message}")


def resolve(data: dict, base: Path) -> tuple[tuple[str, str], ...]:
    """Read every solid's ``file`` in the parsed scene ``data`` (in place: the file's triangles
    or heights take its place; ``file`` stays as a label) relative to the folder ``base``.
    Returns (file as written, SHA-256) of the files read; raises :class:`TerrainError`."""
    solids = data.get("solids")
    if not isinstance(solids, list):
        return ()
    read = []
    for index, solid in enumerate(solids):
        if not isinstance(solid, dict) or "file" not in solid:
            continue
        field = f"solids.{index}.file"
        kind, name = solid.get("kind"), solid["file"]
        if not isinstance(name, str) or not name:
            raise TerrainError(field, f"expected a file name, got {name!r}")
        if kind == "mesh":
            for key in ("vertices", "triangles"):
                if key in solid:
                    raise TerrainError(f"solids.{index}.{key}", "give either file or vertices and triangles, not both")
            path, digest = _checked(base, name, MESH_SUFFIXES, field)
            vertices, triangles = read_mesh(path, field)
            solid["vertices"], solid["triangles"] = vertices.tolist(), triangles.tolist()
        elif kind == "heightfield":
            if "heights" in solid:
                raise TerrainError(f"solids.{index}.heights", "give either file or heights, not both")
            path, digest = _checked(base, name, GRID_SUFFIXES, field)
            solid["heights"] = read_grid(path, field).tolist()
        else:
            raise TerrainError(field, f"only mesh and heightfield solids read files, not {kind!r}")
        read.append((name, digest))
    return tuple(read)


def _checked(base: Path, name: str, suffixes: tuple[str, ...], field: str) -> tuple[Path, str]:
    """The path of ``name`` under ``base``, checked to be a readable regular file of a known
    kind and size, and its SHA-256."""
    path = base / name
    suffix = path.suffix.lower()
    if suffix not in suffixes:
        raise TerrainError(field, f"{name}: unknown file type {suffix or '(none)'!r}; use {', '.join(suffixes)}")
    if not path.exists():
        raise TerrainError(field, f"{path}: no such file")
    if not path.is_file():
        raise TerrainError(field, f"{path}: not a regular file")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise TerrainError(field, f"{path}: {size / 2**20:.0f} MiB; at most {MAX_FILE_BYTES / 2**20:.0f} MiB")
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as error:
        raise TerrainError(field, f"{path}: cannot read: {error.strerror or error}") from None
    return path, digest


def read_mesh(path: Path, field: str = "file") -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float vertices and (T, 3) int triangles of the mesh file ``path`` (trimesh; a
    scene's meshes are joined with their transforms applied)."""
    import trimesh

    try:
        loaded: Any = trimesh.load(str(path), force="mesh", process=False)
    except Exception as error:  # trimesh raises many kinds for damaged files
        raise TerrainError(field, f"{path}: cannot read as a mesh: {_reason(error)}") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    if len(faces) == 0:
        raise TerrainError(field, f"{path}: has no triangles")
    if len(faces) > MAX_TRIANGLES:
        raise TerrainError(field, f"{path}: has {len(faces)} triangles; at most {MAX_TRIANGLES}")
    if not np.isfinite(vertices).all():
        raise TerrainError(field, f"{path}: has NaN or infinite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise TerrainError(field, f"{path}: a triangle names a vertex that does not exist")
    return vertices, faces


def read_grid(path: Path, field: str = "file") -> np.ndarray:
    """(rows, cols) float heights of a grid file: a PNG's grey values (top row the far, +y,
    edge, so it is flipped to rows along +y) or a ``.npy`` array's values as they are."""
    if path.suffix.lower() == ".npy":
        try:
            grid = np.load(path, allow_pickle=False)
        except Exception as error:  # ValueError, OSError, EOFError for damaged arrays
            raise TerrainError(field, f"{path}: cannot read as a .npy array: {_reason(error)}") from None
        if grid.dtype.kind not in "iuf":
            raise TerrainError(field, f"{path}: holds {grid.dtype} values; expected numbers")
    else:
        from PIL import Image

        Image.MAX_IMAGE_PIXELS = MAX_GRID_SAMPLES
        try:
            with Image.open(path) as image:
                if image.mode not in ("I;16", "I;16B", "I;16L", "I", "L"):
                    raise TerrainError(field, f"{path}: a {image.mode} image; expected a greyscale (16- or 8-bit) PNG")
                grid = np.asarray(image)[::-1]
        except TerrainError:
            raise
        except Exception as error:  # PIL raises many kinds, including decompression bombs
            raise TerrainError(field, f"{path}: cannot read as a PNG: {_reason(error)}") from None
    if grid.ndim != 2 or min(grid.shape) < 2:
        raise TerrainError(field, f"{path}: a grid of shape {grid.shape}; expected rows x columns, at least 2 x 2")
    if grid.size > MAX_GRID_SAMPLES:
        raise TerrainError(field, f"{path}: {grid.size} samples; at most {MAX_GRID_SAMPLES}")
    grid = grid.astype(float)
    if not np.isfinite(grid).all():
        raise TerrainError(field, f"{path}: holds NaN or infinite heights")
    return grid


def _reason(error: BaseException) -> str:
    """One line saying what went wrong."""
    text = " ".join(str(error).split()) or type(error).__name__
    return text[:200]
