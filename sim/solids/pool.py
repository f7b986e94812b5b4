"""The swept test of particles against a pool's moving surface.

During a step a pool's surface is the one it has at the middle of the step (from the step's
start, eta + dt / 2 d eta / dt), z = level + eta(x, y), eta interpolated bilinearly between
the cell centres (:mod:`sim.waves`); a particle of radius
r touches it when its lowest point reaches it: f(s) = z(s) - r - level - eta(x(s), y(s)) <= 0
at the fraction s of its move. The move is sampled at steps of at most a quarter cell
horizontally (and at least :data:`SAMPLES` points), so a crest, which spans at least two cells
of the grid, is never stepped over; the first sample at or under the surface is refined by
bisection to :data:`BISECTIONS` halvings. A particle that starts under the surface (a crest
rose over it) touches it at once. Outside the pool's region there is no surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import vec, waves
from sim.jit import B1, F1, F2, I1, float64, helper, int64, kernel

#: Fewest samples along a move; at most MAX_SAMPLES.
SAMPLES = 4
MAX_SAMPLES = 256
#: Halvings of the bracket of the first contact (the fraction to 2^-BISECTIONS of a sample).
BISECTIONS = 24


@dataclass(frozen=True)
class Standing:
    """A pool's surface as it stands during a step: ``basin`` and ``eta`` (ny, nx) m at the
    cell centres, with its highest point ``top`` m above the level over the region."""

    basin: waves.Basin
    eta: np.ndarray
    top: float

    @classmethod
    def of(cls, basin: waves.Basin, surface: waves.Surface, dt: float = 0.0, time: float = 0.0) -> Standing:
        """The surface a step of ``dt`` s from ``time`` s meets: as it stands at the middle of
        the step (eta + dt / 2 d eta / dt from the step's start), so that a drop near a moving
        crest or trough is met at the moment it is, to second order in dt; a level that follows
        a curve lifts it by its rise at the step's middle."""
        eta = waves.heights(basin, surface)
        if dt > 0:
            eta = eta + 0.5 * dt * waves.rises(basin, surface)
        if basin.level_track is not None:
            eta = eta + basin.rise(time + 0.5 * dt)
        lowest = 0.0 if basin.level_track is None else -np.inf  # a still level: the top is never below it
        return cls(basin, eta, float(eta[basin.inside].max(initial=lowest)))

    @classmethod
    def still(cls, basin: waves.Basin) -> Standing:
        return cls(basin, np.zeros(basin.shape), 0.0)

    def gap(self, points: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """(K,) m from the particles' lowest points down to the surface (+inf off the region)."""
        x, y = points[:, 0], points[:, 1]
        gap = points[:, 2] - radius - self.basin.level - waves.sample(self.basin, self.eta, x, y)
        return np.where(waves.covers(self.basin, x, y), gap, np.inf)

    def normal(self, points: np.ndarray) -> np.ndarray:
        """(K, 3) unit upward normals of the surface under ``points``."""
        dx, dy = waves.slope(self.basin, self.eta, points[:, 0], points[:, 1])
        return vec.unit(np.stack([-dx, -dy, np.ones_like(dx)], axis=1))


def pool_hits(standing: Standing, start: np.ndarray, path: np.ndarray, radius: np.ndarray):
    """The particles of moves ``start`` + s ``path`` (N, 3) with ``radius`` (N,) that touch the
    surface: (rows ascending, fraction, normal (K, 3), contact (K, 3)); one compiled pass
    (:func:`sweep_surface`)."""
    basin = standing.basin
    n = len(radius)
    rows, fraction, contact = np.empty(n, dtype=np.intp), np.empty(n), np.empty((n, 3))
    ny, nx = basin.shape
    found = sweep_surface(
        start, path, radius, standing.eta.ravel(), basin.inside.ravel(), ny, nx,
        float(basin.origin[0]), float(basin.origin[1]), basin.cell, basin.level, standing.top,
        rows, fraction, contact,
    )  # fmt: skip
    rows, fraction, contact = rows[:found].copy(), fraction[:found].copy(), contact[:found].copy()
    return rows, fraction, standing.normal(contact), contact


@helper
def _gap(x, y, z, r, eta, inside, ny, nx, ox, oy, cell, level):
    """The particle's lowest point above the surface (:meth:`Standing.gap`; +inf off the
    region): the cell test of :func:`sim.waves.covers`, then :func:`sim.waves.bilinear_at`."""
    cx = np.floor((x - ox) / cell)
    cy = np.floor((y - oy) / cell)
    if not (cx >= 0 and cx < nx and cy >= 0 and cy < ny) or not inside[int(cy) * nx + int(cx)]:
        return np.inf
    e = waves.bilinear_at(eta, ny, nx, ox, oy, cell, x, y)
    return z - r - level - e


@kernel(int64(F2, F2, F1, F1, B1, int64, int64, float64, float64, float64, float64, float64, I1, F1, F2))
def sweep_surface(start, path, radius, eta, inside, ny, nx, ox, oy, cell, level, top, rows, fraction, contact) -> int:
    """Each move against the surface ``eta`` (ny * nx, row-major, m above ``level``; the
    region's cells ``inside``) of a grid from (``ox``, ``oy``) in cells of ``cell`` m whose
    highest point is ``top``: moves that stay above level + top or off the grid are skipped;
    the others are sampled at max(SAMPLES, 4 (horizontal length) / cell + 1) points (at most
    MAX_SAMPLES), the first at or under the surface refined by BISECTIONS halvings. Writes
    each touching move's row, fraction and contact; returns how many."""
    found = 0
    x_end, y_end = ox + nx * cell, oy + ny * cell
    for i in range(len(radius)):
        r = radius[i]
        x0, y0, z0 = start[i, 0], start[i, 1], start[i, 2]
        dx, dy, dz = path[i, 0], path[i, 1], path[i, 2]
        if min(z0, z0 + dz) - r > level + top:
            continue
        if max(x0, x0 + dx) < ox or min(x0, x0 + dx) > x_end or max(y0, y0 + dy) < oy or min(y0, y0 + dy) > y_end:
            continue
        reach = (dx * dx + dy * dy) ** 0.5
        count = int(min(MAX_SAMPLES, max(SAMPLES, np.ceil(4.0 * reach / cell) + 1)))
        first = -1
        for k in range(count):
            s = k / (count - 1)
            if _gap(x0 + s * dx, y0 + s * dy, z0 + s * dz, r, eta, inside, ny, nx, ox, oy, cell, level) <= 0:
                first = k
                break
        if first < 0:
            continue
        f = 0.0
        if first > 0:
            lower, upper = (first - 1) / (count - 1), first / (count - 1)
            for _ in range(BISECTIONS):  # keep [lower above, upper under]
                middle = 0.5 * (lower + upper)
                g = _gap(
                    x0 + middle * dx, y0 + middle * dy, z0 + middle * dz, r, eta, inside, ny, nx, ox, oy, cell, level
                )
                if g <= 0:
                    upper = middle
                else:
                    lower = middle
            f = upper
        rows[found] = i
        fraction[found] = f
        contact[found, 0] = x0 + f * dx
        contact[found, 1] = y0 + f * dy
        contact[found, 2] = z0 + f * dz
        found += 1
    return found
