"""Winds and the paper's density shielding: dense water masks the wind, lone drops are blown.

Several winds act at once (uniform, region-limited, gusting); each acts on water through drag.
Per wind, the water drops sharing a drop's cell of a grid aligned with that wind (a patch of
the plane normal to it) damp what the drop feels (Howes & Forrest's neighbour count). The
counts are exact for their cells and O(N): a table over the occupied box, or a hash table
where the water spreads too wide for one. A wind's speed, direction and region may follow
curves (:mod:`sim.curves`), taken at the time the air is sampled.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from sim import curves, vec
from sim.curves import Track
from sim.jit import F1, F2, I1, boolean, float64, kernel, void
from sim.spec import ShieldLaw, WindKind, WindSpec

#: The shield factor of :func:`add_wind` for air no water damps.
NO_SHIELD = np.zeros(0)


@dataclass(frozen=True)
class Wind:
    """A compiled wind (see :class:`sim.spec.WindSpec`); ``gust_knots`` (K,) in [-1, 1]."""

    kind: WindKind
    direction: np.ndarray
    speed: float
    region_min: np.ndarray
    region_max: np.ndarray
    falloff: float
    gust: float
    gust_period: float
    gust_knots: np.ndarray
    shield_law: ShieldLaw
    shield_width: float
    shield_depth: float
    shield_count: float
    tracks: dict[str, Track] = dataclasses.field(default_factory=dict)

    def at(self, time: float) -> Wind:
        """This wind with its curved values (``tracks``) taken at ``time`` s (itself if none)."""
        if not self.tracks:
            return self
        now = {name: track.at(time) for name, track in self.tracks.items()}
        if "direction" in now:
            now["direction"] = now["direction"] / np.linalg.norm(now["direction"])
        return dataclasses.replace(self, **now, tracks={})


def compile_wind(spec: WindSpec, duration: float, *, rng: np.random.Generator) -> Wind:
    """A :class:`Wind` from its spec; ``rng`` draws the gust noise's knots over ``duration`` s."""
    knots = rng.uniform(-1.0, 1.0, int(np.ceil(duration / spec.gust_period)) + 2)
    found = {name: curves.track(getattr(spec, name)) for name in ("direction", "speed", "region_min", "region_max")}
    direction = np.array(curves.value_at(spec.direction, 0.0), dtype=float)
    return Wind(
        kind=spec.kind,
        direction=direction / np.linalg.norm(direction),
        speed=float(curves.value_at(spec.speed, 0.0)),
        region_min=np.array(curves.value_at(spec.region_min, 0.0), dtype=float),
        region_max=np.array(curves.value_at(spec.region_max, 0.0), dtype=float),
        falloff=spec.falloff,
        gust=spec.gust if spec.kind is WindKind.GUST else 0.0,
        gust_period=spec.gust_period,
        gust_knots=knots,
        shield_law=spec.shield_law,
        shield_width=spec.shield_width,
        shield_depth=spec.shield_depth,
        shield_count=spec.shield_count,
        tracks={name: t for name, t in found.items() if t is not None},
    )


def gust_factor(wind: Wind, time: float) -> float:
    """1 + gust * n(t), n smoothstep-interpolated between seeded knots every gust_period."""
    if wind.gust == 0.0:
        return 1.0
    position = min(max(time / wind.gust_period, 0.0), len(wind.gust_knots) - 1.000001)
    j = int(position)
    f = position - j
    f = f * f * (3.0 - 2.0 * f)
    noise = wind.gust_knots[j] + (wind.gust_knots[j + 1] - wind.gust_knots[j]) * f
    return 1.0 + wind.gust * noise


def wind_velocity(wind: Wind, positions: np.ndarray, time: float) -> np.ndarray:
    """(N, 3) m/s air velocity of one wind at ``positions`` (N, 3) and ``time`` s (see
    :func:`add_wind`: the direction times speed times the gust factor, weighted inside a
    region wind's box)."""
    velocity = np.zeros_like(positions)
    _add_wind(velocity, wind, positions, time, NO_SHIELD)
    return velocity


def _add_wind(total: np.ndarray, wind: Wind, positions: np.ndarray, time: float, shield: np.ndarray) -> None:
    wind = wind.at(time)
    base = wind.direction * (wind.speed * gust_factor(wind, time))
    region = wind.kind is WindKind.REGION
    add_wind(total, positions, base, wind.region_min, wind.region_max, wind.falloff, region, shield)


def shield_factor(wind: Wind, positions: np.ndarray, time: float = 0.0) -> np.ndarray:
    """(N,) in (0, 1]: how much of the wind each water drop feels given the water around it
    (cells aligned with the wind as it blows at ``time`` s)."""
    wind = wind.at(time)
    if wind.shield_law is ShieldLaw.NONE or len(positions) == 0:
        return np.ones(len(positions))
    count = count_in_wind_cells(positions, wind.direction, wind.shield_width, wind.shield_depth)
    if wind.shield_law is ShieldLaw.RATIONAL:
        return 1.0 / (1.0 + count / wind.shield_count)
    return np.exp(-count / wind.shield_count)


def air_velocity(winds: tuple[Wind, ...], positions: np.ndarray, time: float, *, shielded: bool) -> np.ndarray:
    """(N, 3) m/s sum of the winds at ``positions``, damped by water density if ``shielded``
    (one pass over the points per wind, in :func:`add_wind`)."""
    total = np.zeros_like(positions)
    for wind in winds:
        shielding = shielded and wind.shield_law is not ShieldLaw.NONE
        _add_wind(total, wind, positions, time, shield_factor(wind, positions, time) if shielding else NO_SHIELD)
    return total


@kernel(void(F2, F2, F1, F1, F1, float64, boolean, F1))
def add_wind(total, positions, base, low, high, falloff, region, shield) -> None:
    """``total`` (N, 3) += one wind's air velocity at ``positions`` (N, 3): ``base`` (3,) m/s,
    weighted inside a ``region`` box [``low``, ``high``] (by the product over the axes of
    clip(depth inside / ``falloff``, 0, 1), or 1 inside and 0 outside if ``falloff`` is 0), and
    scaled by the ``shield`` factor of each point (an empty array: none). One pass per wind,
    where numpy made a temporary of every factor."""
    shielded = len(shield) > 0
    for i in range(len(positions)):
        weight = 1.0
        if region:
            if falloff > 0:
                for k in range(3):
                    inside = min(positions[i, k] - low[k], high[k] - positions[i, k]) / falloff
                    inside = min(max(inside, 0.0), 1.0)
                    weight = inside if k == 0 else weight * inside
            else:
                for k in range(3):
                    if not (positions[i, k] >= low[k] and positions[i, k] <= high[k]):
                        weight = 0.0
        for k in range(3):
            velocity = weight * base[k] if region else base[k]
            total[i, k] += velocity * shield[i] if shielded else velocity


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
    counts = np.empty(len(points), dtype=np.int64)
    a, b, c = (vec.along(points, axis / size) for axis, size in ((direction, depth), (u, width), (v, width)))
    cell_counts(a, b, c, counts)
    return counts


def cell_counts(a, b, c, out) -> None:
    """``out[i]`` = the other points sharing point i's cell of the unit grid over coordinate
    columns ``a``, ``b``, ``c`` (N,) given in cell units (cells: floor a, floor b, floor c).
    Counted in a table over the occupied box when it has at most 24 N + 2^20 cells (4 bytes
    each), else in an open-addressing hash table: O(N) however far apart the points lie. (The
    hash is its own kernel, compiled only by a scene whose water spreads that wide.)"""
    if len(a) and not _counted_in_a_table(a, b, c, out):
        _counted_in_a_hash(a, b, c, out)


@kernel(boolean(F1, F1, F1, I1))
def _counted_in_a_table(a, b, c, out) -> bool:
    """:func:`cell_counts` in a table over the occupied box; False (nothing written) if the box
    has more than 24 N + 2^20 cells."""
    n = len(a)
    low0 = high0 = math.floor(a[0])
    low1 = high1 = math.floor(b[0])
    low2 = high2 = math.floor(c[0])
    for i in range(n):
        c0, c1, c2 = math.floor(a[i]), math.floor(b[i]), math.floor(c[i])
        low0, high0 = min(low0, c0), max(high0, c0)
        low1, high1 = min(low1, c1), max(high1, c1)
        low2, high2 = min(low2, c2), max(high2, c2)
    limit = 24 * n + (1 << 20)
    s0, s1, s2 = high0 - low0 + 1, high1 - low1 + 1, high2 - low2 + 1
    if not (s0 <= limit and s1 <= limit and s2 <= limit and s0 * s1 <= limit and s0 * s1 * s2 <= limit):
        return False
    table = np.zeros(s0 * s1 * s2, dtype=np.int32)
    for i in range(n):
        out[i] = ((math.floor(a[i]) - low0) * s1 + math.floor(b[i]) - low1) * s2 + math.floor(c[i]) - low2
        table[out[i]] += 1
    for i in range(n):
        out[i] = table[out[i]] - 1
    return True


@kernel(void(F1, F1, F1, I1))
def _counted_in_a_hash(a, b, c, out) -> None:
    """:func:`cell_counts` in an open-addressing hash table of at least 2 N slots, probed
    linearly from the cell's hash (Teschner et al. 2003: the coordinates times three large
    primes, exclusive-or'ed)."""
    n = len(a)
    bits = 1
    while (1 << bits) < 2 * n:
        bits += 1
    mask = (1 << bits) - 1
    keys = np.empty((mask + 1, 3), dtype=np.int64)
    counts = np.zeros(mask + 1, dtype=np.int64)
    for i in range(n):
        c0, c1, c2 = math.floor(a[i]), math.floor(b[i]), math.floor(c[i])
        h = ((c0 * 73856093) ^ (c1 * 19349663) ^ (c2 * 83492791)) & mask
        while counts[h] > 0 and not (keys[h, 0] == c0 and keys[h, 1] == c1 and keys[h, 2] == c2):
            h = (h + 1) & mask
        if counts[h] == 0:
            keys[h, 0], keys[h, 1], keys[h, 2] = c0, c1, c2
        counts[h] += 1
        out[i] = h
    for i in range(n):
        out[i] = counts[out[i]] - 1
