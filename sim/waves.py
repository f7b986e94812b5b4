"""The pool's surface: linear capillary-gravity waves on a grid, integrated exactly per mode.

A pool's surface elevation eta(x, y, t) over its rectangle of nx x ny square cells (the region's
bounding rectangle, reaching past it on its +x or +y side by the few cells that make nx and ny
sizes the FFT is fast at) is a sum of
the rectangle's standing modes cos(kx x) cos(ky y), kx = pi p / Lx, ky = pi q / Ly: the
cell-centred cosine transform (DCT-II, orthonormal), whose modes have zero slope at the four
walls, so waves reflect there. Each mode is a damped oscillator (Lamb, *Hydrodynamics*,
sections 228, 267 and 348-349): it rings at the capillary-gravity frequency

    omega^2 = (g k + sigma k^3 / rho) tanh(k h),    k = |(kx, ky)|,

over water of depth h, and its amplitude decays at the viscous rate gamma = 2 nu k^2. The
state of a mode is its height a and its rate da/dt; over any time t it advances exactly,

    a(t) = e^(-gamma t) [a cos(omega t) + (da/dt + gamma a) sin(omega t) / omega],

so the surface does not depend on the time step. A pool's polygon region is the mask of the
cells whose centres it holds: water enters, foam lives and the surface is drawn there; its
waves live on the bounding rectangle and reflect at its walls (a polygon's own walls would
need a mode basis of its own shape).

Drops entering the pool give it their mass and momentum where they land: the volume rises as
a bump of the surface (its mean drains away: the pool's outflow holds the level), and the
vertical momentum is a pressure impulse I, which sets the rate of each mode to -k tanh(kh)
I_k / rho (the potential jumps by -I / rho at the surface). Each entry acts at its moment in
the step (to an eighth of a step: its impulse is shared between the two nearest of
:data:`MOMENTS` sub-step moments, whose first moment is the entry's own), and a step's
entries never give the waves more energy than they bring (:func:`take`).

The wave energy per unit area of a mode is rho / (2 k tanh kh) ((da/dt)^2 + (omega^2 +
gamma^2) a^2): the oscillator's, which viscosity only lowers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import fft

from sim import curves, events
from sim.jit import F1, float64, helper, int64, kernel, void

#: Cells along the longest side of a pool whose ``cell`` is 0.
DEFAULT_CELLS = 128
#: Cells in a pool's grid at most (2048 x 2048: about 30 arrays of 8 B each, 1 GB).
MAX_CELLS = 2048 * 2048
#: Sub-step moments between which each entry's impulse is shared (linear weights).
MOMENTS = 5

POOL_ENTRIES = events.count("pool_entries", "water drops entering a pool", "splashdown")
POOL_ENERGY_CAPPED = events.count(
    "pool_energy_capped", "steps whose entries would have given the waves more energy than they brought", "splashdown"
)


events.level(
    "wave_energy", "wave energy of the pools' surfaces", "energy", "J", lambda s: sum(p.energy for p in s.pools)
)
events.level("pool_mass", "mass of water the pools have taken", "mass", "kg", lambda s: sum(p.mass for p in s.pools))


@dataclass(frozen=True)
class Basin:
    """A pool's static part: its grid and the modes' constants.

    Attributes:
        solid: the pool's solid index; name: its name.
        level: m, z of the still surface at t = 0; depth: m. ``level_track``: the level's
            curve if it follows one (:meth:`rise` is how far it has moved).
        origin: (2,) m, the grid's (x, y) lower corner; cell: m; shape: (ny, nx).
        inside: (ny, nx) bool, cells whose centre lies in the region.
        polygon: (V, 2) m, the region's outline (a rectangle's four corners for a rectangle).
        omega, gamma: (ny, nx) rad/s and 1/s of each mode (p along x, q along y: [q, p]).
        stiffness: (ny, nx) k tanh(kh), 1/m (the mode's answer to a pressure impulse).
        weight: (ny, nx) rho / (2 k tanh kh), the energy weight (0 for the mean).
        density: kg/m^3 of the water; viscosity: m^2/s, kinematic.
    """

    solid: int
    name: str
    level: float
    depth: float
    origin: np.ndarray
    cell: float
    shape: tuple[int, int]
    inside: np.ndarray
    polygon: np.ndarray
    omega: np.ndarray
    gamma: np.ndarray
    stiffness: np.ndarray
    weight: np.ndarray
    density: float
    viscosity: float
    level_track: Any = None
    _propagators: dict = field(default_factory=dict, compare=False, repr=False)

    def rise(self, time: float) -> float:
        """m the still level has moved by ``time`` s (0 for a level that stays)."""
        return 0.0 if self.level_track is None else float(self.level_track.at(time)) - self.level

    @property
    def cell_area(self) -> float:
        return self.cell * self.cell

    @property
    def size(self) -> np.ndarray:
        """(2,) m, the grid's extent along x and y."""
        return self.cell * np.array([self.shape[1], self.shape[0]], dtype=float)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(nx,), (ny,) m: the x and y of the cell centres."""
        ny, nx = self.shape
        return self.origin[0] + self.cell * (np.arange(nx) + 0.5), self.origin[1] + self.cell * (np.arange(ny) + 0.5)

    def propagator(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The exact advance of every mode over ``t`` s: (hh, hr, rh, rr), (ny, nx) each, with
        a(t) = hh a + hr da/dt and da/dt(t) = rh a + rr da/dt (the mean mode is a free mass:
        a(t) = a + t da/dt)."""
        cached = self._propagators.get(t)
        if cached is not None:
            return cached
        w, g = self.omega, self.gamma
        damp = np.exp(-g * t)
        cos = np.cos(w * t)
        free = w == 0
        # sin(w t) / w, continuous at w = 0 (the mean mode).
        sinc = np.where(free, t, np.sin(w * t) / np.where(free, 1.0, w))
        hh = damp * (cos + g * sinc)
        hr = damp * sinc
        rh = -damp * (w * w + g * g) * sinc
        rr = damp * (cos - g * sinc)
        result = (hh, hr, rh, rr)
        if len(self._propagators) < 16:
            self._propagators[t] = result
        return result


@dataclass
class Surface:
    """A pool's moving part.

    Attributes:
        height, rate: (ny, nx) modal coefficients of eta (m) and d eta / dt (m/s).
        mass: kg of water the pool has taken; momentum: (3,) kg m/s it has taken;
        energy_in: J of kinetic energy the water it took brought; energy: J of wave energy
        at the end of the last step (:func:`energy`).
    """

    height: np.ndarray
    rate: np.ndarray
    mass: float = 0.0
    momentum: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    energy_in: float = 0.0
    energy: float = 0.0

    def copy(self) -> Surface:
        return Surface(
            self.height.copy(), self.rate.copy(), self.mass, self.momentum.copy(), self.energy_in, self.energy
        )


def grid_shape(size: tuple[float, float], cell: float) -> tuple[int, int]:
    """(ny, nx) cells of at most ``cell`` m (0: the longest side / :data:`DEFAULT_CELLS`)
    covering a region of ``size`` (x, y) m: at least 2 each, and counts the FFT is fast at
    (products of small primes, ``scipy.fft.next_fast_len``)."""
    if cell <= 0:
        cell = max(size) / DEFAULT_CELLS
    count = [fft.next_fast_len(max(2, math.ceil(side / cell - 1e-9)), real=True) for side in size]
    return count[1], count[0]


def grid_cell(size: tuple[float, float], shape: tuple[int, int]) -> float:
    """m: the square cell of a grid of ``shape`` (ny, nx) that covers ``size`` (x, y) exactly
    along one axis and reaches a little past it along the other."""
    return max(size[0] / shape[1], size[1] / shape[0])


def region(spec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(low, high) (2,) m corners of a pool spec's bounding rectangle, and its outline (V, 2)."""
    if spec.vertices:
        outline = np.array(spec.vertices, dtype=float)
    else:
        (x0, y0), (x1, y1) = spec.min, spec.max
        outline = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)
    return outline.min(axis=0), outline.max(axis=0), outline


def points_in_polygon(x: np.ndarray, y: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Bool array (shape of ``x``): whether (x, y) lies inside the simple ``polygon`` (V, 2)
    (even-odd crossings; a point exactly on an edge may go either way)."""
    inside = np.zeros(np.shape(x), dtype=bool)
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    for (xa, ya), (xb, yb) in zip(a, b):
        crosses = (ya > y) != (yb > y)
        at = xa + (y - ya) * (xb - xa) / np.where(yb != ya, yb - ya, 1.0)
        inside ^= crosses & (x < at)
    return inside


def compile_basin(spec, solid: int, name: str, physics) -> Basin:
    """The :class:`Basin` of pool ``spec`` (a :class:`sim.spec.PoolSpec`), solid index ``solid``."""
    low, high, outline = region(spec)
    size = high - low
    ny, nx = grid_shape((float(size[0]), float(size[1])), spec.cell)
    cell = grid_cell((float(size[0]), float(size[1])), (ny, nx))
    origin = low.copy()
    xs = origin[0] + cell * (np.arange(nx) + 0.5)
    ys = origin[1] + cell * (np.arange(ny) + 0.5)
    gx, gy = np.meshgrid(xs, ys)
    inside = points_in_polygon(gx, gy, outline) if spec.vertices else (gx <= high[0]) & (gy <= high[1])
    kx = np.pi * np.arange(nx) / (nx * cell)
    ky = np.pi * np.arange(ny) / (ny * cell)
    k = np.hypot(kx[None, :], ky[:, None])
    g = float(np.linalg.norm(physics.gravity))
    rho, sigma = physics.water_density, physics.surface_tension
    stiffness = k * np.tanh(k * spec.depth)
    omega = np.sqrt((g + sigma * k * k / rho) * stiffness)
    gamma = 2.0 * spec.viscosity * k * k
    weight = np.where(k > 0, rho / (2.0 * np.where(stiffness > 0, stiffness, 1.0)), 0.0)
    return Basin(
        solid=solid,
        name=name,
        level=float(curves.value_at(spec.level, 0.0)),
        level_track=curves.track(spec.level),
        depth=float(spec.depth),
        origin=origin,
        cell=float(cell),
        shape=(ny, nx),
        inside=inside,
        polygon=outline,
        omega=omega,
        gamma=gamma,
        stiffness=stiffness,
        weight=weight,
        density=float(rho),
        viscosity=float(spec.viscosity),
    )


def still(basin: Basin) -> Surface:
    """A pool at rest."""
    return Surface(np.zeros(basin.shape), np.zeros(basin.shape))


def propagate(basin: Basin, surface: Surface, t: float) -> None:
    """Advance every mode exactly over ``t`` s, in place."""
    hh, hr, rh, rr = basin.propagator(t)
    height, rate = surface.height, surface.rate
    surface.height, surface.rate = hh * height + hr * rate, rh * height + rr * rate


def energy(basin: Basin, surface: Surface) -> float:
    """J of wave energy in the pool (the orthonormal transform keeps sums of squares)."""
    stiff = basin.omega**2 + basin.gamma**2
    return basin.cell_area * float(np.sum(basin.weight * (surface.rate**2 + stiff * surface.height**2)))


def heights(basin: Basin, surface: Surface) -> np.ndarray:
    """(ny, nx) m: the surface elevation eta at the cell centres (above ``basin.level``)."""
    return fft.idctn(surface.height, type=2, norm="ortho")


def rises(basin: Basin, surface: Surface) -> np.ndarray:
    """(ny, nx) m/s: d eta / dt at the cell centres."""
    return fft.idctn(surface.rate, type=2, norm="ortho")


def surface_flow(basin: Basin, surface: Surface) -> tuple[np.ndarray, np.ndarray]:
    """(ny, nx) each, m/s: the horizontal water velocity at the surface, the gradient of the
    velocity potential phi (phi_k = (d eta_k / dt) / (k tanh kh)), by central differences
    (one-sided at the walls, where the flow along the wall's normal is zero)."""
    stiffness = basin.stiffness
    potential = fft.idctn(np.where(stiffness > 0, surface.rate / np.where(stiffness > 0, stiffness, 1.0), 0.0),
                          type=2, norm="ortho")  # fmt: skip
    flow_y, flow_x = np.gradient(potential, basin.cell)
    return flow_x, flow_y


def locate(basin: Basin, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The bilinear stencil of points (x, y) over the cell centres: lower cell (col, row),
    clamped to the grid, and the weights (fx, fy) in [0, 1] towards the next cell."""
    ny, nx = basin.shape
    u = (x - basin.origin[0]) / basin.cell - 0.5
    v = (y - basin.origin[1]) / basin.cell - 0.5
    col = np.clip(np.floor(u), 0, nx - 2).astype(np.intp)
    row = np.clip(np.floor(v), 0, ny - 2).astype(np.intp)
    return col, row, np.clip(u - col, 0.0, 1.0), np.clip(v - row, 0.0, 1.0)


def sample(basin: Basin, grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``grid`` (ny, nx) interpolated bilinearly at points (x, y) (clamped to the grid): the
    stencil of :func:`locate`, in one compiled pass (:func:`bilinear`)."""
    ny, nx = basin.shape
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    out = np.empty(x.shape)
    bilinear(np.ascontiguousarray(grid, dtype=float).ravel(), ny, nx, float(basin.origin[0]), float(basin.origin[1]),
             basin.cell, x.ravel(), y.ravel(), out.ravel())  # fmt: skip
    return out


@helper
def bilinear_at(grid, ny, nx, ox, oy, cell, x, y):
    """The row-major ``grid`` (ny * nx) at (x, y), bilinear between the cell centres of a grid
    from (``ox``, ``oy``) in cells of ``cell`` m, clamped to it (the stencil of :func:`locate`)."""
    u = (x - ox) / cell - 0.5
    v = (y - oy) / cell - 0.5
    col = int(min(max(np.floor(u), 0), nx - 2))
    row = int(min(max(np.floor(v), 0), ny - 2))
    fx = min(max(u - col, 0.0), 1.0)
    fy = min(max(v - row, 0.0), 1.0)
    g00, g01 = grid[row * nx + col], grid[row * nx + col + 1]
    g10, g11 = grid[(row + 1) * nx + col], grid[(row + 1) * nx + col + 1]
    return (g00 * (1 - fx) + g01 * fx) * (1 - fy) + (g10 * (1 - fx) + g11 * fx) * fy


@kernel(void(F1, int64, int64, float64, float64, float64, F1, F1, F1))
def bilinear(grid, ny, nx, ox, oy, cell, x, y, out) -> None:
    """``out[k]``: :func:`bilinear_at` of (x[k], y[k])."""
    for k in range(len(x)):
        out[k] = bilinear_at(grid, ny, nx, ox, oy, cell, x[k], y[k])


def slope(basin: Basin, grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The gradient (d/dx, d/dy) of the bilinear interpolation of ``grid`` at (x, y)."""
    col, row, fx, fy = locate(basin, x, y)
    g00, g01 = grid[row, col], grid[row, col + 1]
    g10, g11 = grid[row + 1, col], grid[row + 1, col + 1]
    ddx = ((g01 - g00) * (1 - fy) + (g11 - g10) * fy) / basin.cell
    ddy = ((g10 - g00) * (1 - fx) + (g11 - g01) * fx) / basin.cell
    return ddx, ddy


def covers(basin: Basin, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bool: whether points (x, y) lie over the pool's water (in a cell of its region)."""
    ny, nx = basin.shape
    col = np.floor((x - basin.origin[0]) / basin.cell)
    row = np.floor((y - basin.origin[1]) / basin.cell)
    on = (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
    out = np.zeros(np.shape(x), dtype=bool)
    out[on] = basin.inside[row[on].astype(np.intp), col[on].astype(np.intp)]
    return out


def _modes(grid: np.ndarray) -> np.ndarray:
    """The orthonormal DCT-II coefficients of ``grid`` (ny, nx): its amplitudes of the modes."""
    return fft.dctn(grid, type=2, norm="ortho")


def _splat(basin: Basin, x: np.ndarray, y: np.ndarray, amount: np.ndarray) -> np.ndarray:
    """(ny, nx): ``amount`` (K,) shared bilinearly between the four cells around each point
    (the totals are kept), summed in the order given."""
    ny, nx = basin.shape
    col, row, fx, fy = locate(basin, x, y)
    index = np.concatenate([row * nx + col, row * nx + col + 1, (row + 1) * nx + col, (row + 1) * nx + col + 1])
    share = np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]) * np.tile(amount, 4)
    return np.bincount(index, weights=share, minlength=ny * nx).reshape(ny, nx)


def take(
    basin: Basin,
    surface: Surface,
    position: np.ndarray,
    velocity: np.ndarray,
    mass: np.ndarray,
    moment: np.ndarray,
    dt: float,
    brought: float,
) -> bool:
    """Give the pool the water of K entries, in place, after the step's :func:`propagate`:
    ``position`` (K, 3) m where they enter, ``velocity`` (K, 3) m/s and ``mass`` (K,) kg that
    the pool takes, at step fractions ``moment`` (K,); ``brought`` J is the kinetic energy they
    bring. Each entry's volume raises the surface around it and its vertical momentum is a
    pressure impulse on it, both acting from its moment to the step's end. If the waves would
    gain more energy than ``brought``, the step's increments are scaled down until they gain
    exactly that (returned True). The entries must come in an order that does not depend on
    the rows (by particle id)."""
    surface.mass += float(mass.sum())
    surface.momentum += (mass[:, None] * velocity).sum(axis=0)
    surface.energy_in += brought
    if len(mass) == 0:
        return False
    x, y = position[:, 0], position[:, 1]
    rho = basin.density
    bump = mass / (rho * basin.cell_area)  # m of surface rise, per cell of the splat
    push = mass * velocity[:, 2] / (rho * basin.cell_area)  # m^2/s: -I / rho per cell (I > 0 pushes down)
    # The moment as a position among the sub-step moments: shared between the two nearest.
    place = np.clip(moment, 0.0, 1.0) * (MOMENTS - 1)
    lower = np.minimum(np.floor(place).astype(np.intp), MOMENTS - 2)
    upper_share = place - lower
    nodes = np.unique(np.concatenate([lower, lower + 1]))
    grids = np.empty((len(nodes), 2, *basin.shape))
    for n, node in enumerate(nodes):
        share = np.where(lower == node, 1.0 - upper_share, 0.0) + np.where(lower + 1 == node, upper_share, 0.0)
        grids[n, 0] = _splat(basin, x, y, bump * share)
        grids[n, 1] = _splat(basin, x, y, push * share)
    modes = fft.dctn(grids, type=2, norm="ortho", axes=(-2, -1))  # every node's bump and push at once
    d_height = np.zeros(basin.shape)
    d_rate = np.zeros(basin.shape)
    for n, node in enumerate(nodes):
        bump_k, push_k = modes[n, 0], basin.stiffness * modes[n, 1]
        hh, hr, rh, rr = basin.propagator((1.0 - node / (MOMENTS - 1)) * dt)
        d_height += hh * bump_k + hr * push_k
        d_rate += rh * bump_k + rr * push_k
    d_height[0, 0] = d_rate[0, 0] = 0.0  # the mean drains: the outflow holds the level
    stiff = basin.omega**2 + basin.gamma**2
    w = basin.weight * basin.cell_area
    cross = float(np.sum(w * (surface.rate * d_rate + stiff * surface.height * d_height)))
    square = float(np.sum(w * (d_rate**2 + stiff * d_height**2)))
    scale, capped = 1.0, False
    if 2.0 * cross + square > brought and square > 0:  # E(s) - E(0) = 2 s cross + s^2 square <= brought
        scale = max(0.0, (-cross + math.sqrt(max(cross * cross + square * brought, 0.0))) / square)
        scale, capped = min(scale, 1.0), True
    surface.height = surface.height + scale * d_height
    surface.rate = surface.rate + scale * d_rate
    return capped
