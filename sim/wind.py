"""Winds and the paper's density shielding: dense water masks the wind, lone drops are blown.

Several winds act at once (uniform, region-limited, gusting); each acts on water through drag.
Per wind, the water drops sharing a drop's cell of a grid aligned with that wind (a patch of
the plane normal to it) damp what the drop feels (Howes & Forrest's neighbour count).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import kernels, neighbors
from sim.spec import ShieldLaw, WindKind, WindSpec

#: The shield factor of :func:`sim.kernels.add_wind` for air no water damps.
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


def compile_wind(spec: WindSpec, duration: float, *, rng: np.random.Generator) -> Wind:
    """A :class:`Wind` from its spec; ``rng`` draws the gust noise's knots over ``duration`` s."""
    knots = rng.uniform(-1.0, 1.0, int(np.ceil(duration / spec.gust_period)) + 2)
    return Wind(
        kind=spec.kind,
        direction=np.array(spec.direction) / np.linalg.norm(spec.direction),
        speed=spec.speed,
        region_min=np.array(spec.region_min),
        region_max=np.array(spec.region_max),
        falloff=spec.falloff,
        gust=spec.gust if spec.kind is WindKind.GUST else 0.0,
        gust_period=spec.gust_period,
        gust_knots=knots,
        shield_law=spec.shield_law,
        shield_width=spec.shield_width,
        shield_depth=spec.shield_depth,
        shield_count=spec.shield_count,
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
    :func:`sim.kernels.add_wind`: the direction times speed times the gust factor, weighted
    inside a region wind's box)."""
    velocity = np.zeros_like(positions)
    _add_wind(velocity, wind, positions, time, NO_SHIELD)
    return velocity


def _add_wind(total: np.ndarray, wind: Wind, positions: np.ndarray, time: float, shield: np.ndarray) -> None:
    base = wind.direction * (wind.speed * gust_factor(wind, time))
    region = wind.kind is WindKind.REGION
    kernels.add_wind(total, positions, base, wind.region_min, wind.region_max, wind.falloff, region, shield)


def shield_factor(wind: Wind, positions: np.ndarray) -> np.ndarray:
    """(N,) in (0, 1]: how much of the wind each water drop feels given the water around it."""
    if wind.shield_law is ShieldLaw.NONE or len(positions) == 0:
        return np.ones(len(positions))
    count = neighbors.count_in_wind_cells(positions, wind.direction, wind.shield_width, wind.shield_depth)
    if wind.shield_law is ShieldLaw.RATIONAL:
        return 1.0 / (1.0 + count / wind.shield_count)
    return np.exp(-count / wind.shield_count)


def air_velocity(winds: tuple[Wind, ...], positions: np.ndarray, time: float, *, shielded: bool) -> np.ndarray:
    """(N, 3) m/s sum of the winds at ``positions``, damped by water density if ``shielded``
    (one pass over the points per wind, in :func:`sim.kernels.add_wind`)."""
    total = np.zeros_like(positions)
    for wind in winds:
        shielding = shielded and wind.shield_law is not ShieldLaw.NONE
        _add_wind(total, wind, positions, time, shield_factor(wind, positions) if shielding else NO_SHIELD)
    return total
