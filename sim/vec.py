"""Small fast helpers for (N, 3) row-vector arrays.

Particle vectors are (N, 3) arrays laid out column by column (Fortran order, see
:func:`empty_rows`): numpy then runs elementwise work along each component's contiguous
column. In row-major order its inner loop runs over the three components of one row, and
broadcasting a per-row scalar or a constant vector costs several times more (figures in the
benchmarks/README.md).

numpy reduces an (N, 3) array along axis 0, or takes row norms with ``linalg.norm``, several
times slower than column-wise or ``einsum`` forms; these are the hot-path spellings. Products
with ``@`` (``np.dot``) go to BLAS, whose thread pool then spins on the cores the step's own
threads need (a third of the CPU time of a large step on two cores): the
hot path projects with :func:`along` instead.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim.jit import F1, F2, helper, kernel, void

#: Rows per block for chains of elementwise work: a block's temporaries stay in the CPU cache.
BLOCK_ROWS = 8192


def empty_rows(count: int) -> np.ndarray:
    """An uninitialised (count, 3) array in the particle layout (column-major)."""
    return np.empty((count, 3), order="F")


def zero_rows(count: int) -> np.ndarray:
    """A zeroed (count, 3) array in the particle layout; its pages are touched only when used."""
    return np.zeros((count, 3), order="F")


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) row-wise dot products of (N, 3) arrays."""
    return np.einsum("ij,ij->i", a, b)


def along(a: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(N,) components of the rows of ``a`` (N, 3) along ``direction`` (3,): a @ direction,
    without BLAS, in one compiled pass over either layout (column by column in numpy, a
    row-major array would take three strided passes)."""
    out = np.empty(len(a))
    _along(a, np.asarray(direction, dtype=float), out)
    return out


@kernel(void(F2, F1, F1))
def _along(a, direction, out) -> None:
    """``out[i]`` = a_i . direction for the rows of ``a`` (N, 3), summed in axis order."""
    d0, d1, d2 = direction[0], direction[1], direction[2]
    for i in range(a.shape[0]):
        out[i] = a[i, 0] * d0 + a[i, 1] * d1 + a[i, 2] * d2


@helper
def einsum_dot(x0, x1, x2, y0, y1, y2) -> float:
    """x . y as :func:`dot` sums a row of row-major (N, 3) arrays (rows gathered by an index
    array always are): numpy's ``einsum`` inner loop takes two lanes, (x0 y0 + x2 y2) + x1 y1.
    Compiled passes that replace such numpy expressions sum in this order, and so give their
    numbers to the last bit."""
    return (x0 * y0 + x2 * y2) + x1 * y1


def norm(a: np.ndarray) -> np.ndarray:
    """(N,) row lengths of an (N, 3) array."""
    return np.sqrt(np.einsum("ij,ij->i", a, a))


def unit(a: np.ndarray) -> np.ndarray:
    """(N, 3) rows scaled to unit length (zero rows stay zero)."""
    return a / np.maximum(norm(a), 1e-300)[:, None]


def column_min(a: np.ndarray) -> np.ndarray:
    return np.array([a[:, k].min() for k in range(a.shape[1])])


def column_max(a: np.ndarray) -> np.ndarray:
    return np.array([a[:, k].max() for k in range(a.shape[1])])


def outside_box(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(N,) bool: rows of ``points`` (N, 3) outside the box [low, high]."""
    out = np.zeros(len(points), dtype=bool)
    for k in range(points.shape[1]):
        column = points[:, k]
        out |= column < low[k]
        out |= column > high[k]
    return out


def blockwise(count: int, work: Callable[[slice], None], rows: int = BLOCK_ROWS) -> None:
    """Call ``work(block)`` for consecutive row slices covering ``range(count)``.

    A chain of numpy operations on a few thousand rows keeps its temporaries in cache instead
    of streaming each one through memory.
    """
    for first in range(0, count, rows):
        work(slice(first, min(first + rows, count)))
