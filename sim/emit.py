"""Emitters: nozzles, waterfall lips and rain areas (particle generation after Reeves 1983).

Emission is per unit time: each emitter owes rate x (time active in the step) drops, carrying
the fraction to the next step. A drop is launched at a uniformly random moment inside the step
and flies only from there, so that its first flight is moved, searched and swept against the
solids like every other motion (nothing is placed where it could not have flown).

An emitter's values may follow curves (:mod:`sim.curves`): a rate curve owes its exact
integral over the step, launched at moments distributed as the rate inside it (a rate that
rises during a step launches more of its drops late), and every other curved value (speed,
direction, position, spread, drop size, ...) is taken at each drop's own launch moment. Inside
a step both follow the straight line between the curve's values at the step's ends (within
O(dt^2) of the curve, exact for a linear one): two values a step per curve, however many drops.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from sim import curves, events
from sim.curves import Track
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
    """Samples launch positions and velocities; ``rate`` drops/s inside [start, stop) (a
    plain rate, or the :class:`~sim.curves.Track` of a curve); ``tracks``: its curved values
    by field name (empty: a steady emitter)."""

    @property
    def rate(self) -> float | Track: ...

    @property
    def tracks(self) -> dict[str, Track]: ...

    @property
    def start(self) -> float: ...

    @property
    def stop(self) -> float: ...

    @property
    def drops(self) -> DropSizeSpec: ...

    def sample(
        self, n: int, *, rng: np.random.Generator, launch: Launch | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) positions m and (n, 3) velocities m/s at the moment of launch (curved values
        taken at the drops' ``launch`` moments)."""
        ...


@dataclass(frozen=True)
class Launch:
    """Drops launched at ``times`` (n,) s by K emitters: drop i by emitter ``owner[i]``, inside
    its step window [``begin[k]``, ``end[k]``] (K,). A curve's value at each drop's moment is
    on the straight line between its values at its emitter's window's ends."""

    times: np.ndarray
    begin: np.ndarray
    end: np.ndarray
    owner: np.ndarray

    @classmethod
    def of(cls, times: np.ndarray, begin: float, end: float) -> Launch:
        """The drops of one emitter, launched at ``times`` inside [begin, end]."""
        return cls(times, np.array([begin]), np.array([end]), np.zeros(len(times), dtype=np.intp))

    @functools.cached_property
    def share(self) -> np.ndarray:
        """(n,) each drop's moment as a fraction of its window."""
        begin, end = self.begin[self.owner], self.end[self.owner]
        return (self.times - begin) / (end - begin)

    def along(self, emitters, name: str, plain) -> np.ndarray:
        """Each drop's value of field ``name`` of its emitter (``emitters[owner]``): its curve
        at the drop's moment, or ``plain(emitter)``; (n,) or (n, D)."""
        first = np.array([_at(e, name, plain, t) for e, t in zip(emitters, self.begin)], dtype=float)
        last = np.array([_at(e, name, plain, t) for e, t in zip(emitters, self.end)], dtype=float)
        share = self.share if first.ndim == 1 else self.share[:, None]
        return first[self.owner] + share * (last - first)[self.owner]


def _at(emitter, name: str, plain, t: float):
    track = emitter.tracks.get(name)
    return plain(emitter) if track is None else track.at(t)


def _now(emitter, name: str, launch: Launch | None):
    """An emitter's value ``name``: its plain value, or its curve at the ``launch`` moments
    ((n,) or (n, 3))."""
    if launch is None or name not in emitter.tracks:
        return getattr(emitter, name)
    return launch.along((emitter,), name, lambda e: getattr(e, name))


def orthonormal_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ``w`` along ``direction`` (3,) or (n, 3) and two unit vectors ``u``, ``v``
    perpendicular to it."""
    if direction.ndim == 2:  # per drop: the same construction, written out (np.cross pays per call)
        w = direction / np.sqrt(np.einsum("ij,ij->i", direction, direction))[:, None]
        w0, w1, w2 = w[:, 0], w[:, 1], w[:, 2]
        first = np.abs(w0) < 0.9  # helper (1, 0, 0) there, else (0, 1, 0)
        u = np.column_stack([np.where(first, 0.0, -w2), np.where(first, w2, 0.0), np.where(first, -w1, w0)])
        u /= np.sqrt(np.einsum("ij,ij->i", u, u))[:, None]
        v = np.column_stack([w1 * u[:, 2] - w2 * u[:, 1], w2 * u[:, 0] - w0 * u[:, 2], w0 * u[:, 1] - w1 * u[:, 0]])
        return w, u, v
    w = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(w, helper)
    u /= np.linalg.norm(u)
    return w, u, np.cross(w, u)


def sample_radius(drops: DropSizeSpec, n: int, *, rng: np.random.Generator) -> np.ndarray:
    """(n,) m log-normal radii clipped to the spec's range (a steady median)."""
    radius = float(drops.radius)  # type: ignore[arg-type]  # a curved median is launched_radius's
    low = drops.min_radius or radius / 4
    high = drops.max_radius if np.isfinite(drops.max_radius) else radius * 4
    return np.clip(radius * np.exp(drops.spread * rng.standard_normal(n)), low, high)


def launched_radius(emitters, launch: Launch, *, rng: np.random.Generator) -> np.ndarray:
    """(n,) m radii of drops of curved ``emitters``: :func:`sample_radius`'s law with each
    drop's own emitter's spread and range, about its median at the drop's moment (a curved
    median's default range a quarter to four times it)."""
    median = launch.along(emitters, "drops.radius", lambda e: e.drops.radius)
    spec = lambda get: np.array([get(e.drops) for e in emitters], dtype=float)[launch.owner]  # noqa: E731
    low = spec(lambda d: d.min_radius)
    high = spec(lambda d: d.max_radius)
    low, high = np.where(low > 0, low, median / 4), np.where(np.isfinite(high), high, median * 4)
    return np.clip(median * np.exp(spec(lambda d: d.spread) * rng.standard_normal(len(median))), low, high)


@dataclass(frozen=True)
class Nozzle:
    rate: float | Track
    start: float
    stop: float
    drops: DropSizeSpec
    position: np.ndarray
    basis: tuple[np.ndarray, np.ndarray, np.ndarray]
    speed: float
    speed_jitter: float
    cos_spread: float
    nozzle_radius: float
    tracks: dict[str, Track]

    def sample(self, n: int, *, rng: np.random.Generator, launch: Launch | None = None):
        if launch is not None:
            return sample_nozzles((self,), launch, rng=rng)
        steady = (self.cos_spread, self.speed, self.speed_jitter, self.nozzle_radius, self.position)
        return nozzle_draws(n, rng, self.basis, *steady)


def sample_nozzles(nozzles, launch: Launch, *, rng: np.random.Generator):
    """The drops of curved ``nozzles`` (:attr:`Launch.owner` indexes them) in one pass: each
    drop's direction, spread, speed and position at its moment, then :func:`nozzle_draws`."""
    per = lambda get: np.array([get(e) for e in nozzles], dtype=float)[launch.owner]  # noqa: E731
    basis = orthonormal_basis(launch.along(nozzles, "direction", lambda e: e.basis[0]))
    spread = launch.along(nozzles, "spread_deg", lambda e: 0.0)
    curved_spread = per(lambda e: "spread_deg" in e.tracks) > 0
    cos_spread = np.where(curved_spread, np.cos(np.radians(spread)), per(lambda e: e.cos_spread))
    speed = launch.along(nozzles, "speed", lambda e: e.speed)
    position = launch.along(nozzles, "position", lambda e: e.position)
    jitter, disc = per(lambda e: e.speed_jitter), per(lambda e: e.nozzle_radius)
    return nozzle_draws(len(launch.times), rng, basis, cos_spread, speed, jitter, disc, position)


def nozzle_draws(n: int, rng: np.random.Generator, basis, cos_spread, speed, speed_jitter, nozzle_radius, position):
    """(n, 3) positions and velocities of nozzle drops: directions uniform on the spherical cap
    of half-angle spread about ``basis``'s w (cos_spread), speeds jittered, launched from a disc
    of ``nozzle_radius`` about ``position``. Each value is one nozzle's (a float, (3,)) or the
    drops' own ((n,), (n, 3)): one nozzle, or the drops of many in one pass."""
    w, u, v = basis
    cos_theta = 1.0 - rng.random(n) * (1.0 - cos_spread)
    sin_theta = np.sqrt(np.maximum(0.0, 1.0 - cos_theta**2))
    phi = rng.random(n) * 2 * np.pi
    directions = (
        cos_theta[:, None] * w + (sin_theta * np.cos(phi))[:, None] * u + (sin_theta * np.sin(phi))[:, None] * v
    )
    speed = speed * (1.0 + speed_jitter * rng.standard_normal(n))
    rho = nozzle_radius * np.sqrt(rng.random(n))
    psi = rng.random(n) * 2 * np.pi
    positions = position + (rho * np.cos(psi))[:, None] * u + (rho * np.sin(psi))[:, None] * v
    return positions, directions * np.maximum(speed, 0.0)[:, None]


@dataclass(frozen=True)
class Lip:
    rate: float | Track
    start: float
    stop: float
    drops: DropSizeSpec
    segment_start: np.ndarray  # (S, 3)
    segment_vector: np.ndarray  # (S, 3)
    segment_cdf: np.ndarray  # (S,) cumulative length fraction
    outward: np.ndarray  # (S, 3) unit horizontal normal, right of the walking direction
    offset: np.ndarray
    speed: float
    velocity: np.ndarray
    jitter: float
    thickness: float
    tracks: dict[str, Track]

    def sample(self, n: int, *, rng: np.random.Generator, launch: Launch | None = None):
        segment = np.minimum(np.searchsorted(self.segment_cdf, rng.random(n), side="right"), len(self.segment_cdf) - 1)
        along = rng.random(n)[:, None]
        positions = self.segment_start[segment] + along * self.segment_vector[segment]
        positions[:, 2] += self.thickness * (rng.random(n) - 0.5)
        if "offset" in self.tracks and launch is not None:
            positions += _now(self, "offset", launch)
        elif np.any(self.offset):
            positions += self.offset
        speed = _now(self, "speed", launch)
        speed = speed[:, None] if np.ndim(speed) else speed
        velocities = speed * self.outward[segment] + _now(self, "velocity", launch)
        return positions, velocities + self.jitter * rng.standard_normal((n, 3))


@dataclass(frozen=True)
class Area:
    rate: float | Track
    start: float
    stop: float
    drops: DropSizeSpec
    center: np.ndarray
    size: np.ndarray
    velocity: np.ndarray
    jitter: float
    tracks: dict[str, Track]

    def sample(self, n: int, *, rng: np.random.Generator, launch: Launch | None = None):
        offsets = (rng.random((n, 2)) - 0.5) * self.size
        positions = np.repeat(self.center[None, :], n, axis=0)
        if "center" in self.tracks and launch is not None:
            positions = _now(self, "center", launch)
        positions[:, :2] += offsets
        return positions, _now(self, "velocity", launch) + self.jitter * rng.standard_normal((n, 3))


#: The fields of each emitter kind that may follow a curve (``drops.radius`` for all).
CURVED = {
    NozzleSpec: ("position", "direction", "speed", "spread_deg", "rate"),
    LipSpec: ("offset", "speed", "velocity", "rate"),
    AreaSpec: ("center", "velocity", "rate"),
}


def _tracks(spec: EmitterSpec) -> dict[str, Track]:
    found = {name: curves.track(getattr(spec, name)) for name in CURVED[type(spec)]}
    found["drops.radius"] = curves.track(spec.drops.radius)
    return {name: t for name, t in found.items() if t is not None}


def _plain(value, t: float = 0.0):
    """A field's value at ``t`` as an array (a curve's at its first key if it is one)."""
    return np.asarray(curves.value_at(value, t), dtype=float)


def compile_emitter(spec: EmitterSpec) -> Emitter:
    """Turn an emitter spec into its sampler with precomputed arrays (a curved value keeps
    its value at time 0 in the plain attribute, for drawing, and its track in ``tracks``)."""
    tracks = _tracks(spec)
    rate: Any = tracks.get("rate", spec.rate)  # a curve's rate is its track
    if isinstance(spec, NozzleSpec):
        return Nozzle(
            rate=rate,
            start=spec.start,
            stop=spec.stop,
            drops=spec.drops,
            position=_plain(spec.position),
            basis=orthonormal_basis(_plain(spec.direction)),
            speed=float(_plain(spec.speed)),
            speed_jitter=spec.speed_jitter,
            cos_spread=float(np.cos(np.radians(_plain(spec.spread_deg)))),
            nozzle_radius=spec.nozzle_radius,
            tracks=tracks,
        )
    if isinstance(spec, LipSpec):
        points = np.array(spec.points)
        vectors = np.diff(points, axis=0)
        lengths = np.linalg.norm(vectors, axis=1)
        outward = np.cross(vectors, [0.0, 0.0, 1.0])
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        return Lip(
            rate=rate,
            start=spec.start,
            stop=spec.stop,
            drops=spec.drops,
            segment_start=points[:-1],
            segment_vector=vectors,
            segment_cdf=np.cumsum(lengths) / lengths.sum(),
            outward=outward,
            offset=_plain(spec.offset),
            speed=float(_plain(spec.speed)),
            velocity=_plain(spec.velocity),
            jitter=spec.jitter,
            thickness=spec.thickness,
            tracks=tracks,
        )
    if isinstance(spec, AreaSpec):
        return Area(
            rate=rate,
            start=spec.start,
            stop=spec.stop,
            drops=spec.drops,
            center=_plain(spec.center),
            size=np.array(spec.size),
            velocity=_plain(spec.velocity),
            jitter=spec.jitter,
            tracks=tracks,
        )
    raise TypeError(f"unknown emitter {spec!r}")


def owed(rate: float | Track, begin: float, end: float) -> float:
    """Drops a rate owes over [begin, end] s: rate x time, or a rate curve's integral."""
    if isinstance(rate, Track):
        return max(rate.integral(begin, end), 0.0)
    return rate * (end - begin)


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
        due = carry[k] + owed(emitter.rate, begin, end)
        counts[k] = int(np.floor(due))
        new_carry[k] = due - counts[k]
    return counts, new_carry, windows


def _rate_at(emitter: Emitter, t: float) -> float:
    rate = emitter.rate
    return max(rate.at(t), 0.0) if isinstance(rate, Track) else 1.0


def _moments(emitters, owner: np.ndarray, begin: np.ndarray, end: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Launch moments for uniform fractions ``u`` (n,) of drops of ``emitters[owner]`` inside
    their windows [begin, end] (K,) s: uniform for a steady rate; for a rate curve,
    distributed as its straight line r0 + (r1 - r0) s between its values at the window's
    ends (the inverse of that cumulative, s = u (r0 + r1) / (r0 + sqrt(r0^2 + u (r1^2 -
    r0^2))), written without the difference r1 - r0 in a denominator; a steady rate is the
    line r0 = r1, s = u)."""
    r0 = np.array([_rate_at(e, t) for e, t in zip(emitters, begin)])[owner]
    r1 = np.array([_rate_at(e, t) for e, t in zip(emitters, end)])[owner]
    still = ~(r0 + r1 > 0)  # a rate curve at zero at both ends: uniform
    r0, r1 = np.where(still, 1.0, r0), np.where(still, 1.0, r1)
    share = u * (r0 + r1) / (r0 + np.sqrt(r0 * r0 + u * (r1 * r1 - r0 * r0)))
    return begin[owner] + (end - begin)[owner] * share


def launch(model: Model, state: State, paths: Paths, dt: float, *, rng) -> dict[str, int]:
    """Append the drops the emitters owe over the step starting at ``state.time`` (in place).

    Each new drop's flight starts at its launch position, velocity and moment (a fraction of
    the step, in ``paths``); the motion then carries it to the end of the step. Drops beyond
    the water capacity are counted, not made. Steady emitters launch in the scene's order;
    then the curved ones: every curved nozzle's drops in one pass (a fountain show's dozens
    of jets cost one set of array operations, not one each), then each curved lip and area.
    Returns the step's counts.
    """
    water = state.water
    t0 = state.time
    counts, state.emitter_carry, windows = emission_counts(model.emitters, state.emitter_carry, t0, dt)
    emitted = refused = 0
    nozzles: list[tuple] = []
    others: list[tuple] = []
    for emitter, count, window in zip(model.emitters, counts, windows):
        room = water.capacity - water.count - emitted
        if count > room:
            refused += count - room
            count = room
        if count <= 0:
            continue
        emitted += count
        if emitter.tracks:
            (nozzles if isinstance(emitter, Nozzle) else others).append((emitter, count, window))
            continue
        position, velocity = emitter.sample(count, rng=rng)
        radius = sample_radius(emitter.drops, count, rng=rng)
        moment = window[0] + (window[1] - window[0]) * rng.random(count)
        rows = state.add_water(position, velocity, radius, model.water_mass(radius))
        paths.emitted(rows, position, velocity, np.clip((moment - t0) / dt, 0.0, 1.0))
    for group in ([nozzles] if nozzles else []) + [[one] for one in others]:
        emitters = tuple(e for e, _, _ in group)
        owner = np.repeat(np.arange(len(group)), [count for _, count, _ in group])
        begin, end = np.array([w[0] for _, _, w in group]), np.array([w[1] for _, _, w in group])
        at = Launch(_moments(emitters, owner, begin, end, rng.random(len(owner))), begin, end, owner)
        if len(group) > 1:
            position, velocity = sample_nozzles(emitters, at, rng=rng)
        else:
            position, velocity = emitters[0].sample(len(owner), rng=rng, launch=at)
        radius = launched_radius(emitters, at, rng=rng)
        rows = state.add_water(position, velocity, radius, model.water_mass(radius))
        paths.emitted(rows, position, velocity, np.clip((at.times - t0) / dt, 0.0, 1.0))
    return {EMITTED: emitted, OVERFLOW_EMISSION: refused}
