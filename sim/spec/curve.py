"""Curves: a scene value that changes over the run, given by keyframes.

A field that may change over time (its annotation is ``float | Curve`` or ``Vec3 | Curve``)
takes either its plain value or a curve: a table ``{keys = [[t, value], ...], interpolation =
"smooth", ends = "repeat"}`` (or the bare list of keys, interpolated linearly and held at the
ends). Times are in seconds of the run, strictly increasing; each key's value is checked like
the plain value would be. Evaluation and integration are :mod:`sim.curves`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any


class Interpolation(enum.StrEnum):
    """How a curve goes from one key to the next."""

    STEP = "step"  # the earlier key's value until the next key
    LINEAR = "linear"  # a straight line between keys
    SMOOTH = "smooth"  # monotone cubic (PCHIP, Fritsch & Carlson 1980): never overshoots its keys


class Ends(enum.StrEnum):
    """What a curve does before its first key and after its last."""

    HOLD = "hold"  # the first key's value before, the last key's value after
    REPEAT = "repeat"  # the keys' span repeats forever (a cycle: make the last value the first)


#: Keys a curve may have (its evaluation is a search among them; its checks visit each).
MAX_KEYS = 100_000


@dataclass(frozen=True)
class Curve:
    """Keyframes ``keys`` ((t, value) pairs; value a number or a vector), ``interpolation``
    between them and ``ends`` outside them."""

    keys: tuple[tuple[float, Any], ...]
    interpolation: Interpolation = Interpolation.LINEAR
    ends: Ends = Ends.HOLD

    @property
    def times(self) -> tuple[float, ...]:
        return tuple(t for t, _ in self.keys)

    @property
    def values(self) -> tuple[Any, ...]:
        return tuple(v for _, v in self.keys)


def key_values(value: Any) -> tuple[Any, ...]:
    """The values a field takes at its keys: a curve's key values, or the plain value alone.
    Every value a curve takes lies between its keys' values (per component), for every
    interpolation, so checks of a bound need only these."""
    return value.values if isinstance(value, Curve) else (value,)


def is_curve(value: Any) -> bool:
    return isinstance(value, Curve)
