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

from sim.spec.curve import MAX_KEYS, Curve, Ends, Interpolation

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
    if animated(tp) is not None:
        return f"{_describe(animated(tp))} or a curve ({{keys = [[t, value], ...]}})"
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
    plain = animated(tp)
    if plain is not None:
        return _parse_animated(plain, value, path)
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


def animated(tp: Any) -> Any:
    """The plain type of a field that may follow a :class:`Curve` (``float | Curve`` gives
    float), else None."""
    if typing.get_origin(tp) in (Union, types.UnionType):
        args = typing.get_args(tp)
        if Curve in args and len(args) == 2:
            return args[0] if args[1] is Curve else args[1]
    return None


def _looks_like_curve(value: Any) -> bool:
    """A table with ``keys``, or a list of [t, value] pairs."""
    if isinstance(value, dict):
        return "keys" in value
    return isinstance(value, list) and len(value) > 0 and all(isinstance(key, list) and len(key) == 2 for key in value)


def _parse_animated(plain: Any, value: Any, path: str) -> Any:
    """A plain value of type ``plain``, or a curve of such values."""
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"keys", "interpolation", "ends"})
        if unknown:
            raise SpecError(f"{path}.{unknown[0]}", "unknown key; a curve has: keys, interpolation, ends")
        if "keys" not in value:
            raise SpecError(f"{path}.keys", "missing; expected a list of [t, value] keys")
        keys = value["keys"]
        interpolation = parse(Interpolation, value.get("interpolation", "linear"), f"{path}.interpolation")
        ends = parse(Ends, value.get("ends", "hold"), f"{path}.ends")
    elif not (isinstance(value, list) and value and (plain is float or isinstance(value[0], list))):
        return parse(plain, value, path)
    else:
        keys, interpolation, ends = value, Interpolation.LINEAR, Ends.HOLD
    where = f"{path}.keys"  # the bare list is the keys too: one name for a key in every message
    if not isinstance(keys, list) or not 1 <= len(keys) <= MAX_KEYS:
        raise SpecError(where, f"expected 1 to {MAX_KEYS} keys [t, value], got {keys!r}"[:200])
    parsed: list[tuple[float, Any]] = []
    for i, key in enumerate(keys):
        if not isinstance(key, list) or len(key) != 2:
            raise SpecError(f"{where}.{i}", f"expected a key [t, value], got {key!r}"[:200])
        t = _parse_number(key[0], float, f"{where}.{i}.0")
        _check_magnitude(t, False, f"{where}.{i}.0")
        if parsed and not t > parsed[-1][0]:
            raise SpecError(f"{where}.{i}.0", f"key times must increase, got {t!r} after {parsed[-1][0]!r}")
        parsed.append((t, parse(plain, key[1], f"{where}.{i}.1")))
    if ends is Ends.REPEAT and len(parsed) < 2:
        raise SpecError(f"{path}.ends", "a repeating curve needs at least 2 keys (its span repeats)")
    return Curve(tuple(parsed), interpolation, ends)


def _check_curve(curve: Curve, bounds: dict, path: str) -> None:
    """Every key's value finite and within the field's bounds (a curve never leaves the
    range of its keys: see :func:`sim.spec.curve.key_values`)."""
    where = lambda i: f"{path}.keys.{i}.1"  # noqa: E731
    for i, value in enumerate(curve.values):
        _check_magnitude(value, False, where(i))
        if isinstance(value, (int, float)):
            _check_bounds(value, bounds, where(i))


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
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if name not in value:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise SpecError(sub, f"missing; expected {_describe(hints[name])}")
            continue
        if "named" in f.metadata:
            kwargs[name] = _parse_named(f.metadata["named"], value[name], sub)
            continue
        if animated(hints[name]) is None and _looks_like_curve(value[name]) and _numeric(hints[name]):
            can = [n for n in fields if animated(hints[n]) is not None]
            allowed = f"here a curve may set: {', '.join(can)}" if can else "nothing here may follow a curve"
            raise SpecError(sub, f"cannot change during a run ({allowed})")
        parsed: Any = parse(hints[name], value[name], sub)
        bounds = f.metadata.get("bounds", {})
        if isinstance(parsed, Curve):
            _check_curve(parsed, bounds, sub)
            kwargs[name] = parsed
            continue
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


def _numeric(tp: Any) -> bool:
    """A number or a fixed-length vector of numbers."""
    if tp in (int, float):
        return True
    args = typing.get_args(tp)
    return typing.get_origin(tp) is tuple and bool(args) and Ellipsis not in args and all(a is float for a in args)


def named(cls: type, doc: str = ""):
    """A field holding a table of named ``cls`` tables (``[materials.rock]``), parsed into a
    tuple of (name, spec) pairs."""
    return field(default=(), metadata={"named": cls, "doc": doc})


def _parse_named(cls: type, value: Any, path: str) -> tuple:
    if not isinstance(value, dict):
        raise SpecError(path, f"expected a table of named tables, got {value!r}")
    return tuple((name, _parse_dataclass(cls, v, f"{path}.{name}")) for name, v in value.items())
