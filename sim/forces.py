"""Gravity, size-dependent air drag, winds with density shielding, and the drag integrator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import neighbors
from sim.spec import PhysicsSpec, WindSpec

_SHIELD_LAWS = {"none": 0, "rational": 1, "exponential": 2}


@dataclass(frozen=True)
class Wind:
    """A compiled wind (see :class:`sim.spec.WindSpec`); ``gust_knots`` (K,) in [-1, 1]."""

    direction: np.ndarray
    speed: float
    region_min: np.ndarray
    region_max: np.ndarray
    falloff: float
    regional: bool
    gust: float
    gust_period: float
    gust_knots: np.ndarray
    shield_law: int
    shield_width: float
    shield_depth: float
    shield_count: float


def compile_wind(spec: WindSpec, duration: float, *, rng: np.random.Generator) -> Wind:
    knots = rng.uniform(-1.0, 1.0, int(np.ceil(duration / spec.gust_period)) + 2)
    return Wind(
        direction=np.array(spec.direction) / np.linalg.norm(spec.direction),
        speed=spec.speed,
        region_min=np.array(spec.region_min),
        region_max=np.array(spec.region_max),
        falloff=spec.falloff,
        regional=spec.kind == "region",
        gust=spec.gust if spec.kind == "gust" else 0.0,
        gust_period=spec.gust_period,
        gust_knots=knots,
        shield_law=_SHIELD_LAWS[spec.shield_law],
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
    """(N, 3) m/s air velocity of one wind at ``positions`` (N, 3) and ``time`` s."""
    base = wind.direction * (wind.speed * gust_factor(wind, time))
    if not wind.regional:
        return np.broadcast_to(base, positions.shape)
    if wind.falloff > 0:
        inside = np.minimum(positions - wind.region_min, wind.region_max - positions) / wind.falloff
        weight = np.prod(np.clip(inside, 0.0, 1.0), axis=1)
    else:
        weight = np.all((positions >= wind.region_min) & (positions <= wind.region_max), axis=1).astype(float)
    return weight[:, None] * base


def shield_factor(wind: Wind, positions: np.ndarray) -> np.ndarray:
    """(N,) in (0, 1]: how much of the wind each water drop feels given the water around it."""
    if wind.shield_law == 0 or len(positions) == 0:
        return np.ones(len(positions))
    count = neighbors.count_in_wind_cells(positions, wind.direction, wind.shield_width, wind.shield_depth)
    if wind.shield_law == 1:
        return 1.0 / (1.0 + count / wind.shield_count)
    return np.exp(-count / wind.shield_count)


def air_velocity(winds: tuple[Wind, ...], positions: np.ndarray, time: float, *, shielded: bool) -> np.ndarray:
    """(N, 3) m/s sum of the winds at ``positions``, damped by water density if ``shielded``."""
    total = np.zeros_like(positions)
    for wind in winds:
        if wind.regional:
            velocity = wind_velocity(wind, positions, time)
            total += velocity * shield_factor(wind, positions)[:, None] if shielded else velocity
        else:  # uniform: one vector scaled per particle ((3, N) transposed: column-major, like total)
            base = wind.direction * (wind.speed * gust_factor(wind, time))
            total += np.outer(base, shield_factor(wind, positions)).T if shielded else base
    return total


def drag_rate(radius: np.ndarray, mass: np.ndarray, relative_velocity: np.ndarray, physics: PhysicsSpec) -> np.ndarray:
    """(N,) 1/s: lambda such that the drag acceleration is -lambda (v - u).

    F = 0.5 rho_air Cd pi r^2 |v_rel| v_rel, with Schiller-Naumann
    Cd = 24/Re (1 + 0.15 Re^0.687) for Re < 1000 and Cd = 0.44 above, Re = rho_air |v_rel| 2r / mu.
    """
    speed = np.sqrt(np.einsum("ij,ij->i", relative_velocity, relative_velocity))
    diameter = 2.0 * radius
    reynolds = physics.air_density * speed * diameter / physics.air_viscosity
    stokes = 3.0 * np.pi * physics.air_viscosity * diameter * (1.0 + 0.15 * reynolds**0.687)
    newton = 0.5 * physics.air_density * np.pi * radius**2 * 0.44 * speed
    return np.where(reynolds < 1000.0, stokes, newton) / mass


def integrate(
    position: np.ndarray,
    velocity: np.ndarray,
    air: np.ndarray,
    rate: np.ndarray,
    acceleration: np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact step of dv/dt = acceleration - rate (v - air) with rate frozen over ``dt``.

    Stable for any drag rate (mist relaxes in ~1 ms); with rate 0 it is the exact parabola
    x + v dt + a dt^2 / 2. Shapes: position, velocity, air (N, 3); rate (N,); acceleration (3,)
    or (N, 3). Returns the new position (N, 3) and velocity (N, 3).
    """
    z = rate * dt
    decay_minus_one = np.expm1(-z)
    small = z < 1e-3  # series below, to avoid cancellation
    safe = np.where(small, 1.0, z)
    phi1 = np.where(small, 1.0 - z * (0.5 - z / 6.0), -decay_minus_one / safe)
    phi1 *= dt
    phi2 = np.where(small, 0.5 - z * (1.0 / 6.0 - z / 24.0), (z + decay_minus_one) / (safe * safe))
    phi2 *= dt * dt
    forcing = air * rate[:, None]
    forcing += acceleration
    new_velocity = velocity * (1.0 + decay_minus_one)[:, None]
    new_velocity += forcing * phi1[:, None]
    new_position = velocity * phi1[:, None]
    new_position += position
    new_position += forcing * phi2[:, None]
    return new_position, new_velocity
