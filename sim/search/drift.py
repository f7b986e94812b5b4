"""The water's common motion: a displacement c(z) shared by the water at each height z.

Falling water accelerates: in a tall fall the drops near the crest move a few millimetres in a
step and those near the pool several centimetres, while neighbours move nearly alike. One
shift for all would count that spread as every drop's own motion and widen every search by
it; a shift that follows the height takes out the fall's own acceleration, so that a drop's
search reaches only as far as its motion relative to the water around it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import vec
from sim.jit import F1, F2, float64, helper, kernel, void
from sim.search.policy import DEFAULT, SearchPolicy


def column_median(values: np.ndarray) -> np.ndarray:
    """(3,) ``numpy.median(values, axis=0)`` of finite ``values`` (S, 3), bit for bit (the
    middle value, or the mean of the two middle ones, summed from +0.0 as numpy's mean sums,
    so a zero's sign is numpy's too), by one sort: numpy's partition and reductions cost
    several times that on the few hundred sampled drops."""
    ordered = np.sort(values, axis=0)
    half = len(values) // 2
    if len(values) % 2:
        return ordered[half] + 0.0
    return (0.0 + ordered[half - 1] + ordered[half]) / 2.0


@dataclass(frozen=True)
class Drift:
    """A displacement c(z) common to the water at each height z: piecewise linear between
    evenly spaced knots (through the medians of equal-count height slabs of a sample of the
    drops) and constant beyond them. All a search needs of it is ``slope``, a bound with
    |c(z1) - c(z2)| <= slope |z1 - z2|: a drift that fits the water badly costs work, never a
    pair."""

    height: np.ndarray
    value: np.ndarray
    slope: float

    @classmethod
    def constant(cls, value) -> Drift:
        return cls(np.zeros(1), np.asarray(value, dtype=float).reshape(1, 3), 0.0)

    @classmethod
    def of(cls, z: np.ndarray, shift: np.ndarray, policy: SearchPolicy = DEFAULT) -> Drift:
        """The drift of drops at heights ``z`` (S,) m that moved by ``shift`` (S, 3) m."""
        count = len(z)
        if count == 0:
            return cls.constant(np.zeros(3))
        slabs = min(policy.drift_slabs, count // policy.drift_samples)
        if slabs < 2:
            return cls.constant(column_median(shift))
        per = count // slabs
        # Slabs of the sample sorted by height (ties in any order: the drift shapes the
        # search's work, never its pairs); medians from each slab sorted.
        order = np.argsort(z)[: slabs * per]
        middle = [(per - 1) // 2, per // 2]
        height = z[order].reshape(slabs, per)[:, middle].mean(axis=1)
        value = np.sort(shift[order].reshape(slabs, per, 3), axis=1)[:, middle].mean(axis=1)
        if not height[-1] > height[0]:  # water at one height (a flat sheet): one shift
            return cls.constant(column_median(shift))
        # Knots evenly spaced over the slabs' heights, so that a drop finds its own at once.
        even = np.linspace(height[0], height[-1], slabs)
        value = np.column_stack([np.interp(even, height, value[:, k]) for k in range(3)])
        height = even
        slope = float(np.max(vec.norm(np.diff(value, axis=0)) / np.diff(height))) * (1.0 + 1e-9)
        if not slope <= policy.drift_slope:
            return cls.constant(column_median(shift))
        return cls(np.ascontiguousarray(height), np.ascontiguousarray(value), slope)

    def at(self, z: np.ndarray) -> np.ndarray:
        """(N, 3) m: c at heights ``z`` (N,) m (one shift for all, broadcast, if one knot)."""
        if len(self.height) == 1:
            return np.broadcast_to(self.value[0], (len(z), 3))
        out = np.empty((len(z), 3))
        drift_at(z, self.height, self.value, out)
        return out


@helper
def knot(z, height):
    """(j, f): the piecewise-linear drift at height z is value[j - 1] + f (value[j] -
    value[j - 1]); constant beyond the evenly spaced knots ``height`` (K,). (Rounding may put
    z a hair beyond its segment, which it then extends.)"""
    last = len(height) - 1
    if last == 0 or z <= height[0]:
        return 1, 0.0 if last > 0 else 1.0
    if z >= height[last]:
        return last, 1.0
    j = min(int((z - height[0]) / (height[1] - height[0])) + 1, last)  # evenly spaced knots
    return j, (z - height[j - 1]) / (height[j] - height[j - 1])


@helper
def drift_component(j, f, value, k):
    """Component k of the drift at the knot place (j, f) of :func:`knot`."""
    if len(value) == 1:
        return value[0, k]
    return value[j - 1, k] + f * (value[j, k] - value[j - 1, k])


@kernel(void(F1, F1, F2, F2))
def drift_at(z, height, value, out) -> None:
    """``out[i]`` (N, 3) = the drift at heights ``z`` (N,)."""
    for i in range(len(z)):
        j, f = knot(z[i], height)
        for k in range(3):
            out[i, k] = drift_component(j, f, value, k)


@kernel(void(F2, F2, F1, F1, F2, float64, F2, F1))
def _search_points(origin, rate, radius, height, value, widen, midpoint, reach) -> None:
    """Midpoints m = origin + rate / 2 (N, 3) and reaches (r + |rate - c(m_z)| / 2) widen (N,)
    of straight paths, c the drift with knots ``height``, ``value``."""
    for i in range(len(radius)):
        m2 = origin[i, 2] + 0.5 * rate[i, 2]
        midpoint[i, 0] = origin[i, 0] + 0.5 * rate[i, 0]
        midpoint[i, 1] = origin[i, 1] + 0.5 * rate[i, 1]
        midpoint[i, 2] = m2
        j, f = knot(m2, height)
        d0 = rate[i, 0] - drift_component(j, f, value, 0)
        d1 = rate[i, 1] - drift_component(j, f, value, 1)
        d2 = rate[i, 2] - drift_component(j, f, value, 2)
        reach[i] = (radius[i] + 0.5 * (d0 * d0 + d1 * d1 + d2 * d2) ** 0.5) * widen


def search_points(
    origin: np.ndarray, rate: np.ndarray, radius: np.ndarray, policy: SearchPolicy = DEFAULT
) -> tuple[np.ndarray, np.ndarray, Drift]:
    """Midpoints (N, 3) m, reaches (N,) m and the common displacement c(z) (a :class:`Drift`)
    for a search of the straight paths x(t) = origin + t rate, t in [0, 1], such that two
    spheres of ``radius`` can touch on them only if their midpoints are closer than the sum of
    reaches.

    Paths i, j touch only if |m_i - m_j| < r_i + r_j + |d_i - d_j| / 2 (midpoints
    m = origin + rate / 2), and |d_i - d_j| <= |d_i - c_i| + |d_j - c_j| + |c_i - c_j| with
    c_i = c(z of m_i) and |c_i - c_j| <= s |m_i - m_j| (s the drift's slope): so
    reach = (r + |d - c| / 2) / (1 - s / 2), and only motion relative to the water around a
    drop (at its height) widens its search.
    """
    count = len(radius)
    # Row-major, as cKDTree keeps its points: a tree over all of them holds these, not a copy.
    midpoint, reach = np.empty((count, 3)), np.empty(count)
    if count == 0:
        return midpoint, reach, Drift.constant(np.zeros(3))
    sample = rate[::16]
    drift = Drift.of(origin[::16, 2] + 0.5 * sample[:, 2], sample, policy)
    widen = 1.0 / (1.0 - 0.5 * drift.slope)
    _search_points(origin, rate, radius, drift.height, drift.value, widen, midpoint, reach)
    return midpoint, reach, drift
