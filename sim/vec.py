"""Small fast helpers for (N, 3) row-vector arrays.

numpy reduces an (N, 3) array along axis 0, or takes row norms with ``linalg.norm``, several
times slower than column-wise or ``einsum`` forms; these are the hot-path spellings.
"""

from __future__ import annotations

import numpy as np


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) row-wise dot products of (N, 3) arrays."""
    return np.einsum("ij,ij->i", a, b)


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
