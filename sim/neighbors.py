"""Neighbour searches behind small functions, so a faster structure can replace them.

Pairs come from ``scipy.spatial.cKDTree``; density counts and local means use a uniform grid
(a bincount over cell indices), which is O(N) and exact for its cells.
"""

from __future__ import annotations

import threading

import numpy as np
from scipy.spatial import cKDTree

from sim import vec

#: Above this many points the pair search splits into two slabs searched on two threads.
PARALLEL_POINTS = 40_000
#: Bits per axis of the Morton code used to sort particles spatially.
MORTON_BITS = 10


def build_tree(points: np.ndarray) -> cKDTree:
    """A KD-tree tuned for a rebuild every step (unbalanced, uncompacted: ~2x faster build)."""
    return cKDTree(points, leafsize=16, balanced_tree=False, compact_nodes=False)


def _pairs(points: np.ndarray, radius: float) -> np.ndarray:
    if len(points) < 2:
        return np.zeros((0, 2), dtype=np.intp)
    return build_tree(points).query_pairs(radius, output_type="ndarray")


def candidate_pairs(points: np.ndarray, radius: float) -> np.ndarray:
    """(P, 2) index pairs (i, j) of ``points`` (N, 3) closer than ``radius`` (m).

    Large sets are cut at the median of their longest axis into two slabs overlapping by
    ``radius``, searched on two threads (cKDTree releases the GIL); a pair found in both
    slabs is kept once. The output order is deterministic.
    """
    if len(points) < 2 or radius <= 0:
        return np.zeros((0, 2), dtype=np.intp)
    if len(points) < PARALLEL_POINTS:
        return _pairs(points, radius)
    axis = int(np.argmax(vec.column_max(points) - vec.column_min(points)))
    coordinate = points[:, axis]
    cut = float(np.median(coordinate))
    slabs = [np.flatnonzero(coordinate < cut + radius), np.flatnonzero(coordinate >= cut)]
    found: list[np.ndarray] = [np.zeros((0, 2), dtype=np.intp)] * 2

    def search(k: int) -> None:
        found[k] = slabs[k][_pairs(points[slabs[k]], radius)]

    worker = threading.Thread(target=search, args=(1,))
    worker.start()
    search(0)
    worker.join()
    low, high = found
    # Pairs wholly inside the overlap belong to the upper slab.
    low = low[(coordinate[low[:, 0]] < cut) | (coordinate[low[:, 1]] < cut)]
    return np.concatenate([low, high])


def cell_index(columns: list[np.ndarray]) -> tuple[np.ndarray, int]:
    """Compact cell numbers of points given as three (N,) coordinate columns in cell units,
    and the number of cells; dense numbering when the occupied box is small, else sorted."""
    cells = [np.floor(c).astype(np.int64) for c in columns]
    if len(cells[0]) == 0:
        return np.zeros(0, dtype=np.int64), 0
    linear = np.zeros(len(cells[0]), dtype=np.int64)
    total = 1
    for c in cells:
        low = c.min()
        size = int(c.max() - low) + 1
        linear *= size
        linear += c
        linear -= low
        total *= size
    if total <= max(4 * len(linear), 1 << 20):
        return linear, total
    unique, inverse = np.unique(linear, return_inverse=True)
    return inverse.ravel(), len(unique)


def count_in_wind_cells(points: np.ndarray, direction: np.ndarray, width: float, depth: float) -> np.ndarray:
    """Other points sharing each point's cell of a grid aligned with unit ``direction``: cells
    ``depth`` deep along it and ``width`` x ``width`` across (m), so a cell is a patch of the
    plane normal to the direction. (N,) int."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(direction, helper)
    u /= np.linalg.norm(u)
    v = np.cross(direction, u)
    index, total = cell_index([points @ (direction / depth), points @ (u / width), points @ (v / width)])
    return np.bincount(index, minlength=total)[index] - 1


def cell_mean(query: np.ndarray, points: np.ndarray, values: np.ndarray, size: float) -> np.ndarray:
    """Mean of ``values`` (N, 3) over the ``points`` (N, 3) sharing each query point's cell of a
    grid ``size`` (m) wide; zero where a query's cell holds no point. (Q, 3).

    Cost O(N log Q): only the cells holding a query are numbered.
    """
    if len(points) == 0 or len(query) == 0:
        return np.zeros((len(query), values.shape[1]))
    low = np.minimum(vec.column_min(query), vec.column_min(points))

    def keys(p: np.ndarray) -> np.ndarray:
        cells = [np.floor((p[:, k] - low[k]) / size).astype(np.int64) for k in range(3)]
        return (cells[0] << 42) | (cells[1] << 21) | cells[2]  # 2^21 cells per axis

    query_keys = keys(query)
    cells, query_cell = np.unique(query_keys, return_inverse=True)
    point_keys = keys(points)
    slot = np.minimum(np.searchsorted(cells, point_keys), len(cells) - 1)
    hit = cells[slot] == point_keys
    slot = slot[hit]
    counts = np.bincount(slot, minlength=len(cells))
    sums = np.stack(
        [np.bincount(slot, weights=values[hit, k], minlength=len(cells)) for k in range(values.shape[1])], 1
    )
    return sums[query_cell.ravel()] / np.maximum(counts[query_cell.ravel()], 1)[:, None]


def _spread_bits(values: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 10 bits (for a 3D Morton code)."""
    x = values.astype(np.uint64) & np.uint64(0x3FF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x030000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x0300F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x030C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x09249249)
    return x


def morton_order(points: np.ndarray) -> np.ndarray:
    """(N,) permutation sorting ``points`` (N, 3) along a Z-order curve over their bounding box."""
    if len(points) < 2:
        return np.arange(len(points))
    low = vec.column_min(points)
    extent = np.maximum(vec.column_max(points) - low, 1e-12)
    scaled = ((points - low) / extent * ((1 << MORTON_BITS) - 1)).astype(np.int64)
    code = (
        _spread_bits(scaled[:, 0])
        | (_spread_bits(scaled[:, 1]) << np.uint64(1))
        | (_spread_bits(scaled[:, 2]) << np.uint64(2))
    )
    return np.argsort(code, kind="stable")
