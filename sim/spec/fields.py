"""The machinery of scene validation: bounded fields and a parser driven by the dataclasses'
annotations.

A scene arrives as a plain mapping (parsed TOML) and leaves as a tree of frozen dataclasses.
Every field is checked at this edge; a problem raises :class:`SpecError` naming the field path
(``emitters.0.speed``) and what is allowed.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Callable
from dataclasses import field
from typing import Any, Literal, Union

Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]


class SpecError(ValueError):
    """A scene field is missing, unknown, mistyped or out of range.

    Attributes:
        path: dotted field path, e.g. ``"solids.2.vertices"``.
        message: what is wrong and what is allowed.
    """

    def __init__(self, path: str, message: str):
        self.path = path
        self.message = message
        super().__init__(f"{path}: {message}" if path else message)


#: No finite number in a scene is larger than this in magnitude (m, s, m/s, ...): squares and
#: products of a few of them stay far from overflow, so norms, areas and masses are exact.
MAGNITUDE = 1e9
#: Derived sizes a scene may ask for: gust noise knots (duration / gust_period), polygon
#: vertices (ear clipping is quadratic: 256 take ~0.3 s; meshes hold more) and crest points.
MAX_GUST_KNOTS = 1_000_000
MAX_POLYGON_VERTICES = 256
MAX_LIP_POINTS = 100_000


def param(default: Any = dataclasses.MISSING, *, ge=None, gt=None, le=None, lt=None, doc="", infinite=False):
    """A dataclass field with numeric bounds checked by :func:`parse`. Every number must be
    finite and within +-:data:`MAGNITUDE`, except that ``infinite`` fields may be +-inf
    (an emitter that never stops, a wind region open on a side)."""
    bounds = {"ge": ge, "gt": gt, "le": le, "lt": lt}
    metadata = {"bounds": {k: v for k, v in bounds.items() if v is not None}, "doc": doc, "infinite": infinite}
    if isinstance(default, (list, dict)):
        raise TypeError("use a tuple default")
    return field(default=default, metadata=metadata)


#: Keys of earlier versions, and what took their place: (spec class, key) -> message.
RENAMED: dict[tuple[type, str], str] = {}
#: Cross-field checks of a spec class, run once its fields are parsed: check(spec, path).
CHECKS: dict[type, Callable[[Any, str], None]] = {}


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if tp in (Vec3, Vec2):
        return f"a list of {len(typing.get_args(tp))} numbers"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(member.value) for member in tp)
    if dataclasses.is_dataclass(tp):
        return "a table"
    return "a list"


def _parse_number(value: Any, tp: type, path: str) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SpecError(path, f"expected {_describe(tp)}, got {value!r}")
    if tp is int:
        if isinstance(value, float):
            if not value.is_integer():
                raise SpecError(path, f"expected an integer, got {value!r}")
            value = int(value)
        return value
    value = float(value)
    if math.isnan(value):
        raise SpecError(path, "expected a number, got nan")
    return value


_BOUND_TESTS = {
    "ge": (">=", lambda v, b: v >= b),
    "gt": (">", lambda v, b: v > b),
    "le": ("<=", lambda v, b: v <= b),
    "lt": ("<", lambda v, b: v < b),
}


def _check_bounds(value: float, bounds: dict, path: str) -> None:
    if all(_BOUND_TESTS[key][1](value, limit) for key, limit in bounds.items()):
        return
    allowed = " and ".join(f"{_BOUND_TESTS[k][0]} {v}" for k, v in bounds.items())
    raise SpecError(path, f"must be {allowed}, got {value!r}")


def _check_magnitude(value: Any, infinite: bool, path: str) -> None:
    """Every number in ``value`` (a number or nested tuples of them) is finite (+-inf if
    ``infinite``) and within +-:data:`MAGNITUDE`."""
    if isinstance(value, tuple):
        for i, item in enumerate(value):
            _check_magnitude(item, infinite, f"{path}.{i}")
    elif isinstance(value, (int, float)) and not isinstance(value, bool) and not abs(value) <= MAGNITUDE:
        if math.isinf(value) and infinite:
            return
        if math.isinf(value):
            raise SpecError(path, f"must be finite, got {value!r}")
        raise SpecError(path, f"must lie within +-{MAGNITUDE:g}, got {value!r}")


def parse(tp: Any, value: Any, path: str) -> Any:
    """Convert ``value`` to type ``tp`` (a spec dataclass, tuple, Literal or scalar)."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        return _parse_kinded(tp, value, path)
    if dataclasses.is_dataclass(tp):
        return _parse_dataclass(typing.cast(type, tp), value, path)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise SpecError(path, f"expected {_describe(tp)}, got {value!r}")
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if not isinstance(value, str) or value not in {member.value for member in tp}:
            raise SpecError(path, f"expected {_describe(tp)}, got {value!r}")
        return tp(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise SpecError(path, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise SpecError(path, f"expected a string, got {value!r}")
        return value
    if tp in (int, float):
        return _parse_number(value, tp, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise SpecError(path, f"expected {_describe(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(parse(args[0], item, f"{path}.{i}") for i, item in enumerate(value))
        if len(value) != len(args):
            raise SpecError(path, f"expected {_describe(tp)}, got {len(value)} items")
        return tuple(parse(a, item, f"{path}.{i}") for i, (a, item) in enumerate(zip(args, value)))
    raise TypeError(f"unsupported spec type {tp!r}")


def _parse_kinded(tp: Any, value: Any, path: str) -> Any:
    options = {typing.get_args(typing.get_type_hints(c)["kind"])[0]: c for c in typing.get_args(tp)}
    if not isinstance(value, dict):
        raise SpecError(path, f"expected a table with a 'kind', got {value!r}")
    kind = value.get("kind")
    if not isinstance(kind, str) or kind not in options:
        allowed = ", ".join(repr(k) for k in options)
        raise SpecError(f"{path}.kind" if path else "kind", f"expected one of {allowed}, got {kind!r}")
    return _parse_dataclass(options[kind], value, path)


def _parse_dataclass(cls: type, value: Any, path: str) -> Any:
    if not isinstance(value, dict):
        raise SpecError(path, f"expected a table, got {value!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - set(fields))
    if unknown:
        where = f"{path}.{unknown[0]}" if path else unknown[0]
        renamed = RENAMED.get((cls, unknown[0]))
        if renamed:
            raise SpecError(where, renamed)
        raise SpecError(where, f"unknown key; allowed keys: {', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if name not in value:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise SpecError(sub, f"missing; expected {_describe(hints[name])}")
            continue
        if "named" in f.metadata:
            kwargs[name] = _parse_named(f.metadata["named"], value[name], sub)
            continue
        parsed = parse(hints[name], value[name], sub)
        bounds = f.metadata.get("bounds", {})
        if not {"le", "lt"} & set(bounds):  # a field with its own upper bound (the seed) keeps it
            _check_magnitude(parsed, f.metadata.get("infinite", False), sub)
        if isinstance(parsed, (int, float)) and not isinstance(parsed, bool):
            _check_bounds(parsed, bounds, sub)
        kwargs[name] = parsed
    spec = cls(**kwargs)
    check = CHECKS.get(cls)
    if check is not None:
        check(spec, path)
    return spec


def named(cls: type, doc: str = ""):
    """A field holding a table of named ``cls`` tables (``[materials.rock]``), parsed into a
    tuple of (name, spec) pairs."""
    return field(default=(), metadata={"named": cls, "doc": doc})


def _parse_named(cls: type, value: Any, path: str) -> tuple:
    if not isinstance(value, dict):
        raise SpecError(path, f"expected a table of named tables, got {value!r}")
    return tuple((name, _parse_dataclass(cls, v, f"{path}.{name}")) for name, v in value.items())
