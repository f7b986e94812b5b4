"""Values that change over the run: a scene's curves (:class:`sim.spec.curve.Curve`) compiled
into piecewise polynomials that evaluate and integrate exactly.

Between keys a ``step`` curve holds the earlier key's value, a ``linear`` one is a straight
line and a ``smooth`` one is the monotone cubic of Fritsch & Carlson (1980) (PCHIP: on each
interval it stays between its two keys' values, so a smooth curve never overshoots, and the
bounds checked at the keys hold everywhere). Before the first key and after the last a curve
holds its end values, or repeats its keys' span. A :class:`Track` evaluates at one time or at
many (an emitter's drops at their launch moments), and integrates exactly (an emitter's rate
over a step gives its drop count).
"""

from __future__ import annotations

import bisect
import functools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.spec.curve import Curve, Ends, Interpolation

if TYPE_CHECKING:  # scipy.interpolate is imported where a curve is compiled: most runs have none
    from scipy.interpolate import PPoly


@dataclass(frozen=True)
class Pieces:
    """A piecewise polynomial: breakpoints ``x`` (K,) and coefficients ``c`` (degree + 1, K - 1,
    D), highest power first, in powers of (t - x[i]) on [x[i], x[i + 1]] (scipy's PPoly layout,
    evaluated here by Horner's rule without its per-call overhead: an emitter asks a few times a
    step). Exact at every breakpoint but the last (t - x[i] = 0 leaves the constant term)."""

    x: np.ndarray
    c: np.ndarray

    @functools.cached_property
    def breaks(self) -> list[float]:
        """``x`` as floats, for a bisection at one time."""
        return [float(v) for v in self.x]

    @classmethod
    def of(cls, poly: PPoly) -> Pieces:
        return cls(np.asarray(poly.x, dtype=float), np.asarray(poly.c, dtype=float))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(N, D) at ``t`` (N,), each in [x[0], x[-1]]."""
        i = np.clip(np.searchsorted(self.x, t, side="right") - 1, 0, len(self.x) - 2)
        d = (t - self.x[i])[:, None]
        value = self.c[0, i]
        for k in range(1, len(self.c)):
            value = value * d + self.c[k, i]
        return value

    @functools.cached_property
    def _rows(self) -> list[list[list[float]]]:
        """``c`` as floats by interval, then power, then component, for :meth:`one`."""
        return np.transpose(self.c, (1, 0, 2)).tolist()

    def one(self, t: float) -> np.ndarray:
        """(D,) at one time ``t`` in [x[0], x[-1]]: the same rule in Python floats (the same
        IEEE operations, without numpy's per-call cost on arrays of three)."""
        i = min(max(bisect.bisect_right(self.breaks, t) - 1, 0), len(self.x) - 2)
        d = t - self.breaks[i]
        powers = self._rows[i]
        value = powers[0]
        for power in powers[1:]:
            value = [v * d + c for v, c in zip(value, power)]
        return np.array(value)


@dataclass(frozen=True)
class Track:
    """A compiled curve of D components: ``poly`` a piecewise polynomial over the keys' span
    [``first``, ``last``] (its antiderivative ``cumulative`` from ``first``), the end values,
    and whether the span repeats."""

    poly: Pieces | None  # None: a single key (a constant)
    cumulative: Pieces | None
    first: float
    last: float
    start_value: np.ndarray  # (D,)
    end_value: np.ndarray  # (D,)
    repeat: bool
    scalar: bool
    _recent: dict = field(default_factory=dict, compare=False, repr=False)
    _recent_integrals: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def period(self) -> float:
        return self.last - self.first

    def _wrap(self, t: np.ndarray) -> np.ndarray:
        return self.first + np.mod(t - self.first, self.period)

    def values(self, t: np.ndarray) -> np.ndarray:
        """(N, D) values at times ``t`` (N,) s (exact at the keys)."""
        t = np.asarray(t, dtype=float)
        if self.poly is None:
            return np.broadcast_to(self.start_value, (len(t), len(self.start_value))).copy()
        if self.repeat:
            return np.asarray(self.poly(self._wrap(t)))
        inside = np.asarray(self.poly(np.clip(t, self.first, self.last)))
        inside = np.where((t <= self.first)[:, None], self.start_value, inside)
        return np.where((t >= self.last)[:, None], self.end_value, inside)

    def at(self, t: float) -> Any:
        """The value at time ``t`` s: a float for a scalar curve, else a (D,) array (as
        :meth:`values`, for one time; the last two asked are kept, :func:`_remembered`)."""
        value = _remembered(self._recent, t, self._at)
        return value if self.scalar else value.copy()

    def _at(self, t: float) -> Any:
        if self.poly is None or (not self.repeat and t <= self.first):
            value = self.start_value
        elif not self.repeat and t >= self.last:
            value = self.end_value
        else:
            value = self.poly.one(self.first + (t - self.first) % self.period if self.repeat else t)
        return float(value[0]) if self.scalar else value.copy()

    def _from_first(self, t: float) -> np.ndarray:
        """(D,) integral from ``first`` to one time ``t`` (negative before ``first``; the last
        two asked are kept, :func:`_remembered`)."""
        return _remembered(self._recent_integrals, t, self._integrate_to)

    def _integrate_to(self, t: float) -> np.ndarray:
        if self.poly is None:
            return (t - self.first) * self.start_value
        assert self.cumulative is not None
        if self.repeat:
            cycles = math.floor((t - self.first) / self.period)
            wrapped = self.first + (t - self.first) % self.period
            return cycles * self._cycle + self.cumulative.one(wrapped)
        inside = self.cumulative.one(min(max(t, self.first), self.last))
        return inside + min(t - self.first, 0.0) * self.start_value + max(t - self.last, 0.0) * self.end_value

    @functools.cached_property
    def _cycle(self) -> np.ndarray:
        """(D,) the integral over one repeat of the keys' span."""
        assert self.cumulative is not None
        return self.cumulative.one(self.last)

    def integral(self, a: float, b: float) -> Any:
        """The integral over [a, b] s (float for a scalar curve)."""
        value = self._from_first(b) - self._from_first(a)
        return float(value[0]) if self.scalar else value

    def largest_slope(self, samples: int = 64) -> float:
        """The largest |dv/dt| over the keys' span (sampled densely in each interval for a
        smooth curve; exact for a linear one; a step curve's jumps are not slopes)."""
        if self.poly is None:
            return 0.0
        from scipy.interpolate import PPoly

        derivative = Pieces.of(PPoly(self.poly.c, self.poly.x).derivative())
        x = self.poly.x
        t = (x[:-1, None] + (x[1:] - x[:-1])[:, None] * np.linspace(0.0, 1.0, samples)[None, :]).ravel()
        return float(np.max(np.abs(derivative(t)), initial=0.0))


def _remembered(cache: dict, t: float, compute) -> Any:
    """``compute(t)``, kept in ``cache`` with the other time asked last (the least recently
    asked goes): a step's end is the next step's start, so a curve asked at both ends of
    every step, in either order, computes each time once."""
    if t in cache:
        cache[t] = cache.pop(t)  # now the most recent
    else:
        if len(cache) >= 2:
            cache.pop(next(iter(cache)))
        cache[t] = compute(t)
    return cache[t]


def compile_track(curve: Curve) -> Track:
    """The :class:`Track` of a curve spec."""
    from scipy.interpolate import PchipInterpolator, PPoly

    times = np.array(curve.times, dtype=float)
    values = np.array(curve.values, dtype=float)
    scalar = values.ndim == 1
    values = values.reshape(len(times), -1)
    repeat = curve.ends is Ends.REPEAT
    if len(times) == 1:
        return Track(None, None, times[0], times[0], values[0], values[0], False, scalar)
    if curve.interpolation is Interpolation.SMOOTH:
        poly: PPoly = PchipInterpolator(times, values, axis=0, extrapolate=False)
        poly = PPoly(poly.c, poly.x, extrapolate=False)
    elif curve.interpolation is Interpolation.LINEAR:
        slope = np.diff(values, axis=0) / np.diff(times)[:, None]
        poly = PPoly(np.stack([slope, values[:-1]]), times, extrapolate=False)
    else:
        poly = PPoly(values[:-1][None], times, extrapolate=False)
    # A polynomial evaluated at the last breakpoint uses the last interval: hold makes the last
    # key exact (see Track.values); ``extrapolate`` lets the antiderivative reach it.
    poly = PPoly(poly.c, poly.x, extrapolate=True)
    cumulative = poly.antiderivative()
    return Track(Pieces.of(poly), Pieces.of(cumulative), times[0], times[-1], values[0], values[-1], repeat, scalar)


def track(value: Any) -> Track | None:
    """The track of a field's value if it is a curve, else None."""
    return compile_track(value) if isinstance(value, Curve) else None


def value_at(value: Any, t: float) -> Any:
    """A field's value at time ``t`` s: a plain value as it is, a curve evaluated."""
    if isinstance(value, Curve):
        return compile_track(value).at(t)
    return value


def integral_of(value: Any, a: float, b: float) -> float:
    """A scalar field's integral over [a, b] s (a plain value times the span)."""
    if b <= a:
        return 0.0
    if isinstance(value, Curve):
        return float(compile_track(value).integral(a, b))
    return float(value) * (b - a)


def largest(value: Any) -> float:
    """The largest value a scalar field takes (a curve's largest key: it never exceeds it)."""
    return float(max(value.values)) if isinstance(value, Curve) else float(value)


def scene_curves(spec: Any, path: str = "") -> list[tuple[str, Curve]]:
    """Every curve of a spec tree, with its dotted scene path (``emitters.0.rate``,
    ``solids.2.motion.angle_deg``), in the order the scene gives them."""
    import dataclasses

    found: list[tuple[str, Curve]] = []
    if isinstance(spec, Curve):
        return [(path, spec)]
    if dataclasses.is_dataclass(spec) and not isinstance(spec, type):
        for member in dataclasses.fields(spec):
            found += scene_curves(getattr(spec, member.name), f"{path}.{member.name}" if path else member.name)
    elif isinstance(spec, tuple) and spec and not isinstance(spec[0], (int, float)) and not _numbers(spec[0]):
        for i, item in enumerate(spec):
            if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str):  # named tables
                found += scene_curves(item[1], f"{path}.{item[0]}")
            else:
                found += scene_curves(item, f"{path}.{i}")
    return found


def _numbers(item: Any) -> bool:
    """A tuple of numbers (a vector: a mesh's vertices and a grid's rows hold no curves)."""
    return isinstance(item, tuple) and bool(item) and isinstance(item[0], (int, float))
