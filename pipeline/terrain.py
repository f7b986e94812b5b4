"""Terrain and obstacles from files, read where a scene file names them.

A ``kind = "mesh"`` solid may give ``file = "cliff.obj"`` instead of ``vertices`` and
``triangles``: any format trimesh reads (OBJ, STL, PLY, glTF/GLB, OFF, ...), its scenes
flattened with their node transforms. A ``kind = "heightfield"`` solid may give a grid file
instead of ``heights``: a PNG (16-bit grey, or 8-bit) whose top row is the far (+y) edge, as a
map is drawn, or a ``.npy`` array whose row k lies at y = origin.y + k cell.y. Paths are relative
to the scene file. The contents go into the scene as plain numbers before it is validated, so
the simulation core never reads a file; each file's SHA-256 joins the scene's hash, so a changed
mesh is a changed scene.

A scene file may come from anyone, and a terrain file names further files (an OBJ its
``mtllib``, an .mtl its ``map_Kd`` textures, a glTF its buffers and images). So every file read
here lies in the scene file's folder or below it once symlinks are resolved (an absolute path,
``../``, or a symlink pointing out is refused), and is read only as a regular file of bounded
size, opened without following a symlink and without blocking: a FIFO would wait for a writer
forever and ``/dev/zero`` never ends. Only the geometry is used, so materials and textures are
never read at all; a glTF's buffers are. What decoding a file will cost in memory is judged from
its size or its header before it is decoded, against the memory the run may use.
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import stat
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: Largest terrain file read, bytes; a mesh file and the files it names share it.
MAX_FILE_BYTES = 512 * 1024 * 1024
#: Most triangles a mesh file may hold.
MAX_TRIANGLES = 2_000_000
#: Most samples a heightfield grid may hold (4097 x 4097: a 4k DEM tile).
MAX_GRID_SAMPLES = 4097 * 4097
#: File suffixes read as meshes (by trimesh) and as height grids.
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".gltf", ".glb", ".off")
GRID_SUFFIXES = (".png", ".npy")
#: Memory that decoding a mesh takes per byte of its files (trimesh's arrays and the scene's
#: lists of numbers: 11-21 B measured for OBJ, STL, PLY, GLB and OFF files of 330k triangles).
MESH_BYTES_PER_FILE_BYTE = 25
#: Memory a heightfield sample costs from reading to running: the scene's numbers, the
#: triangulated grid (two triangles a sample) and its search trees (~850 B measured on grids of
#: 257^2 to 1025^2 samples; a 4097 x 4097 DEM takes ~14 GB).
GRID_SAMPLE_BYTES = 1000
#: Memory a mesh triangle and a vertex cost in a run: the scene's numbers, the solid's arrays
#: and search trees (~500 B a triangle measured on a 330k-triangle sphere), and the swept
#: test's grid (30-60 B a triangle on 80k-330k-triangle spheres and a 320k-triangle terrain).
TRIANGLE_BYTES = 560
VERTEX_BYTES = 200

#: Judges the size in bytes of a file before it is read; raises to refuse it.
Judge = Callable[[int], None]


class TerrainError(ValueError):
    """A terrain file cannot be used: ``path`` is the scene field, ``message`` says why."""

    def __init__(self, path: str, message: str):
        self.path, self.message = path, message
        super().__init__(f"{path}: {message}")


class Refused(ValueError):
    """A file cannot be read; ``problem`` says why (the caller names the file and the field)."""

    def __init__(self, problem: str):
        self.problem = problem
        super().__init__(problem)


def resolve(data: dict, base: Path, memory: float = float("inf")) -> tuple[tuple[str, str], ...]:
    """Read every solid's ``file`` in the parsed scene ``data`` (in place: the file's triangles
    or heights take its place; ``file`` stays as a label) relative to the folder ``base``, to
    which every file read is confined. Decoding them may take ``memory`` bytes together (judged
    before each is decoded). Returns (file as written, SHA-256) of the files read, the files a
    mesh names as ``"scene.gltf:buffer.bin"``; raises :class:`TerrainError`."""
    solids = data.get("solids")
    if not isinstance(solids, list):
        return ()
    root = Path(os.path.realpath(base))
    read: list[tuple[str, str]] = []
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
            mesh = MeshFiles(root, field, name, memory)
            vertices, triangles = mesh.load(_checked(root, name, MESH_SUFFIXES, field, mesh.judge))
            memory -= len(triangles) * TRIANGLE_BYTES + len(vertices) * VERTEX_BYTES
            solid["vertices"], solid["triangles"] = vertices.tolist(), triangles.tolist()
            read.extend(mesh.read)
        elif kind == "heightfield":
            if "heights" in solid:
                raise TerrainError(f"solids.{index}.heights", "give either file or heights, not both")
            content = _checked(root, name, GRID_SUFFIXES, field)
            grid = grid_of(content, Path(name).suffix, field, name, memory)
            memory -= grid.size * GRID_SAMPLE_BYTES
            solid["heights"] = grid.tolist()
            read.append((name, hashlib.sha256(content).hexdigest()))
        else:
            raise TerrainError(field, f"only mesh and heightfield solids read files, not {kind!r}")
    return tuple(read)


def afford(need: float, memory: float, field: str, what: str) -> None:
    """Refuse (:class:`TerrainError`) ``what`` when its ``need`` bytes exceed the ``memory`` left."""
    if need > memory:
        raise TerrainError(
            field,
            f"{what} needs about {need / 1e9:.2f} GB of memory; {max(memory, 0.0) / 1e9:.2f} GB are left within "
            "the limit (raise it with --max-memory)",
        )


def _checked(root: Path, name: str, suffixes: tuple[str, ...], field: str, judge: Judge | None = None) -> bytes:
    """The bytes of the file ``name`` in the folder ``root``, checked to be of a known kind,
    confined to ``root`` (:func:`confined`) and read by :func:`read_bounded`."""
    suffix = Path(name).suffix.lower()
    if suffix not in suffixes:
        raise TerrainError(field, f"{name}: unknown file type {suffix or '(none)'!r}; use {', '.join(suffixes)}")
    try:
        return read_bounded(confined(root, root, name), MAX_FILE_BYTES, judge)
    except Refused as error:
        raise TerrainError(field, f"{name}: {error.problem}") from None


def confined(root: Path, folder: Path, name: str) -> Path:
    """The real path (symlinks resolved) of ``name`` relative to ``folder``; it must lie inside
    the folder ``root`` (a real path). An absolute ``name`` is refused, as is one that leads out."""
    if not name or "\0" in name:
        raise Refused("not a file name")
    if Path(name).is_absolute() or name.startswith("~"):
        raise Refused(f"an absolute path; terrain files are named relative to the scene file's folder {root}")
    path = Path(os.path.realpath(folder / name))
    if path == root or not path.is_relative_to(root):
        raise Refused(f"lies outside the scene file's folder {root} (symlinks resolved); terrain files must be in it")
    return path


def read_bounded(path: Path, limit: int, judge: Judge | None = None) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit`` bytes, opened without
    following a symlink and without blocking (``O_NOFOLLOW | O_NONBLOCK``): what was opened is
    checked by :func:`os.fstat` before a byte is read, so a FIFO, device or socket is refused
    and never waited on. ``judge`` sees the size first. Raises :class:`Refused`."""
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    try:
        handle = os.open(path, flags)
    except FileNotFoundError:
        raise Refused("no such file") from None
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise Refused("became a symlink while it was being opened") from None
        if error.errno == errno.ENXIO:  # a socket
            raise Refused("not a regular file (a pipe, device or socket)") from None
        raise Refused(f"cannot read: {error.strerror or error}") from None
    try:
        info = os.fstat(handle)
        if stat.S_ISDIR(info.st_mode):
            raise Refused("not a regular file (a folder)")
        if not stat.S_ISREG(info.st_mode):
            raise Refused("not a regular file (a pipe, device or socket)")
        if info.st_size > limit:
            raise Refused(f"{info.st_size / 2**20:.0f} MiB; at most {limit / 2**20:.0f} MiB are read")
        if judge is not None:
            judge(info.st_size)
        with io.FileIO(os.dup(handle), "rb") as stream:
            data = stream.read(info.st_size + 1)
    except OSError as error:
        raise Refused(f"cannot read: {error.strerror or error}") from None
    finally:
        os.close(handle)
    if len(data) > info.st_size:
        raise Refused("grew while it was being read")
    return data


class MeshFiles:
    """The files of one mesh solid (``field``, its file ``name`` relative to the folder
    ``root``): the mesh file and what it names (a glTF's buffers), each confined to ``root``
    relative to the mesh's folder (:func:`confined`), read by :func:`read_bounded` within
    :data:`MAX_FILE_BYTES` together, and their decoding judged against ``memory`` bytes before
    it starts. Also the resolver handed to trimesh: trimesh swallows some errors of its
    resolver, so the first refusal is kept and raised after it returns."""

    def __init__(self, root: Path, field: str, name: str, memory: float = float("inf")):
        self.root, self.field, self.name, self.memory = root, field, name, memory
        self.folder = Path(os.path.realpath(root / name)).parent
        self.total = 0
        self.read: list[tuple[str, str]] = []
        self.refused: TerrainError | None = None

    def judge(self, size: int) -> None:
        what = f"{self.name} (with the files it names)" if self.total else self.name
        afford((self.total + size) * MESH_BYTES_PER_FILE_BYTE, self.memory, self.field, f"decoding {what}")

    def _took(self, label: str, data: bytes) -> bytes:
        self.total += len(data)
        self.read.append((label, hashlib.sha256(data).hexdigest()))
        return data

    def load(self, content: bytes) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) float vertices and (T, 3) int triangles of the mesh file whose bytes are
        ``content`` (trimesh, materials and textures skipped; a scene's meshes are joined with
        their transforms applied)."""
        import trimesh

        self._took(self.name, content)
        resolver: Any = self  # trimesh's Resolver interface (get, keys, namespaced, write), not its class
        try:
            loaded: Any = trimesh.load(
                io.BytesIO(content),
                file_type=Path(self.name).suffix.lower().lstrip("."),
                resolver=resolver,
                force="mesh",
                process=False,
                skip_materials=True,
            )
        except Exception as error:  # trimesh raises many kinds for damaged files
            if self.refused is not None:
                raise self.refused from None
            raise TerrainError(self.field, f"{self.name}: cannot read as a mesh: {_reason(error)}") from None
        if self.refused is not None:
            raise self.refused
        return _checked_mesh(loaded, self.field, self.name)

    # The resolver interface trimesh calls (trimesh.resolvers.Resolver).

    def get(self, name: str) -> bytes:
        reference = urllib.parse.unquote(str(name).strip())
        try:
            if "://" in reference:
                raise Refused("is a URL; only files beside the mesh are read")
            path = confined(self.root, self.folder, reference)
            return self._took(f"{self.name}:{reference}", read_bounded(path, MAX_FILE_BYTES - self.total, self.judge))
        except (Refused, TerrainError) as error:
            if self.refused is None:
                self.refused = (
                    error
                    if isinstance(error, TerrainError)
                    else TerrainError(self.field, f"{self.name}: names {reference!r}: {error.problem}")
                )
            raise OSError(str(self.refused)) from None

    __getitem__ = get

    def namespaced(self, namespace: str) -> MeshFiles:
        raise OSError("terrain files cannot name archives")

    def keys(self):
        return iter(())

    def write(self, name: str, data) -> None:
        raise OSError("terrain files are only read")


def read_mesh(path: Path, field: str = "file") -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float vertices and (T, 3) int triangles of the mesh file ``path``, read as
    :func:`resolve` reads one (the files it names confined to its folder)."""
    real = Path(os.path.realpath(path))
    mesh = MeshFiles(real.parent, field, real.name)
    try:
        return mesh.load(read_bounded(real, MAX_FILE_BYTES))
    except Refused as error:
        raise TerrainError(field, f"{path}: {error.problem}") from None


def _checked_mesh(loaded: Any, field: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    if len(faces) == 0:
        raise TerrainError(field, f"{name}: has no triangles")
    if len(faces) > MAX_TRIANGLES:
        raise TerrainError(field, f"{name}: has {len(faces)} triangles; at most {MAX_TRIANGLES}")
    if not np.isfinite(vertices).all():
        raise TerrainError(field, f"{name}: has NaN or infinite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise TerrainError(field, f"{name}: a triangle names a vertex that does not exist")
    return vertices, faces


def grid_of(content: bytes, suffix: str, field: str, name: str, memory: float = float("inf")) -> np.ndarray:
    """(rows, cols) float heights of the grid file ``name`` whose bytes are ``content``: a PNG's
    grey values (top row the far, +y, edge, so it is flipped to rows along +y) or a ``.npy``
    array's values as they are. Its dimensions are read from its header and checked (samples,
    and their memory against ``memory`` bytes) before it is decoded."""
    if suffix.lower() == ".npy":
        try:
            stream = io.BytesIO(content)
            version = np.lib.format.read_magic(stream)
            header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in header:
                raise ValueError(f"format version {version[0]}.{version[1]}; 1.0 and 2.0 are read")
            shape, _, dtype = header[version](stream)  # the header only: the data is decoded below
        except Exception as error:  # ValueError, OSError, EOFError for damaged arrays
            raise TerrainError(field, f"{name}: cannot read as a .npy array: {_reason(error)}") from None
        if dtype.kind not in "iuf":
            raise TerrainError(field, f"{name}: holds {dtype} values; expected numbers")
        _check_dims(tuple(shape), field, name, memory)
        try:
            grid = np.load(io.BytesIO(content), allow_pickle=False)
        except Exception as error:
            raise TerrainError(field, f"{name}: cannot read as a .npy array: {_reason(error)}") from None
    else:
        from PIL import Image

        Image.MAX_IMAGE_PIXELS = MAX_GRID_SAMPLES
        try:
            with Image.open(io.BytesIO(content)) as image:  # reads the header; decodes on np.asarray
                if image.mode not in ("I;16", "I;16B", "I;16L", "I", "L"):
                    raise TerrainError(field, f"{name}: a {image.mode} image; expected a greyscale (16- or 8-bit) PNG")
                _check_dims((image.height, image.width), field, name, memory)
                grid = np.asarray(image)[::-1]
        except TerrainError:
            raise
        except Exception as error:  # PIL raises many kinds, including decompression bombs
            raise TerrainError(field, f"{name}: cannot read as a PNG: {_reason(error)}") from None
    _check_dims(grid.shape, field, name, memory)
    grid = grid.astype(float)
    if not np.isfinite(grid).all():
        raise TerrainError(field, f"{name}: holds NaN or infinite heights")
    return grid


def _check_dims(shape: tuple[int, ...], field: str, name: str, memory: float) -> None:
    if len(shape) != 2 or min(shape) < 2:
        raise TerrainError(field, f"{name}: a grid of shape {shape}; expected rows x columns, at least 2 x 2")
    samples = shape[0] * shape[1]
    if samples > MAX_GRID_SAMPLES:
        raise TerrainError(field, f"{name}: {samples} samples; at most {MAX_GRID_SAMPLES}")
    afford(samples * GRID_SAMPLE_BYTES, memory, field, f"{name}: a {shape[0]} x {shape[1]} grid")


def read_grid(path: Path, field: str = "file") -> np.ndarray:
    """(rows, cols) float heights of the grid file ``path`` (see :func:`grid_of`), read as
    :func:`resolve` reads one."""
    try:
        content = read_bounded(Path(os.path.realpath(path)), MAX_FILE_BYTES)
    except Refused as error:
        raise TerrainError(field, f"{path}: {error.problem}") from None
    return grid_of(content, Path(path).suffix, field, str(path))


def resident_bytes(solid: Any) -> float:
    """Memory the terrain of a scene's solid (a sim.SolidSpec) holds through a run: its
    heightfield samples or its mesh triangles and vertices, inline or read from a file."""
    samples = sum(len(row) for row in getattr(solid, "heights", ()))
    triangles, vertices = len(getattr(solid, "triangles", ())), len(getattr(solid, "vertices", ()))
    return samples * GRID_SAMPLE_BYTES + triangles * TRIANGLE_BYTES + vertices * VERTEX_BYTES


def _reason(error: BaseException) -> str:
    """One line saying what went wrong."""
    text = " ".join(str(error).split()) or type(error).__name__
    return text[:200]
