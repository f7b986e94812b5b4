"""Emitters: nozzles, waterfall lips and rain areas (particle generation after Reeves 1983).

Emission is per unit time: each emitter owes rate x (time active in the step) drops, carrying
the fraction to the next step. A drop is launched at a uniformly random moment inside the step
and flies only from there, so that its first flight is moved, searched and swept against the
solids like every other motion (nothing is placed where it could not have flown).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from sim import events
from sim.spec import AreaSpec, DropSizeSpec, EmitterSpec, LipSpec, NozzleSpec

if TYPE_CHECKING:
    from sim.model import Model
    from sim.paths import Paths
    from sim.state import State

EMITTED = events.count("emitted", "water drops launched by the emitters")
OVERFLOW_EMISSION = events.count(
    "overflow_emission", "drops the emitters owed that the water capacity refused", "overflow"
)


class Emitter(Protocol):
    """Samples launch positions and velocities; ``rate`` drops/s inside [start, stop)."""

    @property
    def rate(self) -> float: ...

    @property
    def start(self) -> float: ...

    @property
    def stop(self) -> float: ...

    @property
    def drops(self) -> DropSizeSpec: ...

    def sample(self, n: int, *, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) positions m and (n, 3) velocities m/s at the moment of launch."""
        ...


def orthonormal_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ``w`` along ``direction`` and two unit vectors ``u``, ``v`` perpendicular to it."""
    w = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(w, helper)
    u /= np.linalg.norm(u)
    return w, u, np.cross(w, u)


def sample_radius(drops: DropSizeSpec, n: int, *, rng: np.random.Generator) -> np.ndarray:
    """(n,) m log-normal radii clipped to the spec's range."""
    low = drops.min_radius or drops.radius / 4
    high = drops.max_radius if np.isfinite(drops.max_radius) else drops.radius * 4
    return np.clip(drops.radius * np.exp(drops.spread * rng.standard_normal(n)), low, high)


@dataclass(frozen=True)
class Nozzle:
    rate: float
    start: float
    stop: float
    drops: DropSizeSpec
    position: np.ndarray
    basis: tuple[np.ndarray, np.ndarray, np.ndarray]
    speed: float
    speed_jitter: float
    cos_spread: float
    nozzle_radius: float

    def sample(self, n: int, *, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        w, u, v = self.basis
        # Uniform on the spherical cap of half-angle spread about w.
        cos_theta = 1.0 - rng.random(n) * (1.0 - self.cos_spread)
        sin_theta = np.sqrt(np.maximum(0.0, 1.0 - cos_theta**2))
        phi = rng.random(n) * 2 * np.pi
        directions = (
            cos_theta[:, None] * w + (sin_theta * np.cos(phi))[:, None] * u + (sin_theta * np.sin(phi))[:, None] * v
        )
        speed = self.speed * (1.0 + self.speed_jitter * rng.standard_normal(n))
        rho = self.nozzle_radius * np.sqrt(rng.random(n))
        psi = rng.random(n) * 2 * np.pi
        positions = self.position + (rho * np.cos(psi))[:, None] * u + (rho * np.sin(psi))[:, None] * v
        return positions, directions * np.maximum(speed, 0.0)[:, None]


@dataclass(frozen=True)
class Lip:
    rate: float
    start: float
    stop: float
    drops: DropSizeSpec
    segment_start: np.ndarray  # (S, 3)
    segment_vector: np.ndarray  # (S, 3)
    segment_cdf: np.ndarray  # (S,) cumulative length fraction
    outward: np.ndarray  # (S, 3) unit horizontal normal, right of the walking direction
    speed: float
    velocity: np.ndarray
    jitter: float
    thickness: float

    def sample(self, n: int, *, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        segment = np.minimum(np.searchsorted(self.segment_cdf, rng.random(n), side="right"), len(self.segment_cdf) - 1)
        along = rng.random(n)[:, None]
        positions = self.segment_start[segment] + along * self.segment_vector[segment]
        positions[:, 2] += self.thickness * (rng.random(n) - 0.5)
        velocities = self.speed * self.outward[segment] + self.velocity + self.jitter * rng.standard_normal((n, 3))
        return positions, velocities


@dataclass(frozen=True)
class Area:
    rate: float
    start: float
    stop: float
    drops: DropSizeSpec
    center: np.ndarray
    size: np.ndarray
    velocity: np.ndarray
    jitter: float

    def sample(self, n: int, *, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        offsets = (rng.random((n, 2)) - 0.5) * self.size
        positions = np.repeat(self.center[None, :], n, axis=0)
        positions[:, :2] += offsets
        return positions, self.velocity + self.jitter * rng.standard_normal((n, 3))


def compile_emitter(spec: EmitterSpec) -> Emitter:
    """Turn an emitter spec into its sampler with precomputed arrays."""
    if isinstance(spec, NozzleSpec):
        return Nozzle(
            rate=spec.rate,
            start=spec.start,
            stop=spec.stop,
            drops=spec.drops,
            position=np.array(spec.position),
            basis=orthonormal_basis(np.array(spec.direction)),
            speed=spec.speed,
            speed_jitter=spec.speed_jitter,
            cos_spread=float(np.cos(np.radians(spec.spread_deg))),
            nozzle_radius=spec.nozzle_radius,
        )
    if isinstance(spec, LipSpec):
        points = np.array(spec.points)
        vectors = np.diff(points, axis=0)
        lengths = np.linalg.norm(vectors, axis=1)
        outward = np.cross(vectors, [0.0, 0.0, 1.0])
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        return Lip(
            rate=spec.rate,
            start=spec.start,
            stop=spec.stop,
            drops=spec.drops,
            segment_start=points[:-1],
            segment_vector=vectors,
            segment_cdf=np.cumsum(lengths) / lengths.sum(),
            outward=outward,
            speed=spec.speed,
            velocity=np.array(spec.velocity),
            jitter=spec.jitter,
            thickness=spec.thickness,
        )
    if isinstance(spec, AreaSpec):
        return Area(
            rate=spec.rate,
            start=spec.start,
            stop=spec.stop,
            drops=spec.drops,
            center=np.array(spec.center),
            size=np.array(spec.size),
            velocity=np.array(spec.velocity),
            jitter=spec.jitter,
        )
    raise TypeError(f"unknown emitter {spec!r}")


def emission_counts(emitters, carry: np.ndarray, t0: float, dt: float) -> tuple[np.ndarray, np.ndarray, list]:
    """Drops owed by each emitter over [t0, t0 + dt).

    Returns:
        counts (E,) int, the new carry (E,) and per emitter the active window (start, end) in s.
    """
    counts = np.zeros(len(emitters), dtype=np.int64)
    new_carry = carry.copy()
    windows = []
    for k, emitter in enumerate(emitters):
        begin, end = max(t0, emitter.start), min(t0 + dt, emitter.stop)
        windows.append((begin, end))
        if end <= begin:
            continue
        owed = carry[k] + emitter.rate * (end - begin)
        counts[k] = int(np.floor(owed))
        new_carry[k] = owed - counts[k]
    return counts, new_carry, windows


def launch(model: Model, state: State, paths: Paths, dt: float, *, rng) -> dict[str, int]:
    """Append the drops the emitters owe over the step starting at ``state.time`` (in place).

    Each new drop's flight starts at its launch position, velocity and moment (a fraction of
    the step, in ``paths``); the motion then carries it to the end of the step. Drops beyond
    the water capacity are counted, not made. Returns the step's counts.
    """
    water = state.water
    t0 = state.time
    counts, state.emitter_carry, windows = emission_counts(model.emitters, state.emitter_carry, t0, dt)
    emitted = refused = 0
    for emitter, count, (begin, end) in zip(model.emitters, counts, windows):
        room = water.capacity - water.count
        if count > room:
            refused += count - room
            count = room
        if count <= 0:
            continue
        position, velocity = emitter.sample(count, rng=rng)
        radius = sample_radius(emitter.drops, count, rng=rng)
        moment = begin + (end - begin) * rng.random(count)
        rows = state.add_water(position, velocity, radius, model.water_mass(radius))
        paths.emitted(rows, position, velocity, np.clip((moment - t0) / dt, 0.0, 1.0))
        emitted += count
    return {EMITTED: emitted, OVERFLOW_EMISSION: refused}
