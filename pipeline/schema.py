"""A JSON Schema (draft 2020-12) of the scene file format, generated from the spec dataclasses.

Types, bounds (``param(ge=..., gt=...)``), defaults, enum choices and descriptions (the field
docs and the class docstrings) all come from :mod:`sim.spec` and :mod:`pipeline.scenes`, so the
schema cannot drift from what the loader accepts; ``falls schema`` prints it, the committed
``scenes/scene.schema.json`` is checked against it by the tests, and editors that read JSON
Schema for TOML (taplo, Even Better TOML) use it for completion and checking.
"""

from __future__ import annotations

import dataclasses
import enum
import inspect
import json
import math
import types
import typing
from typing import Any, Literal, Union

from pipeline.scenes import AudioSpec, RecordingSpec
from sim import spec
from sim.spec.curve import MAX_KEYS
from sim.spec.fields import animated

ID = "https://falls.example/scene.schema.json"
_BOUNDS = {"ge": "minimum", "gt": "exclusiveMinimum", "le": "maximum", "lt": "exclusiveMaximum"}


def scene_schema() -> dict:
    """The schema of a scene file: :class:`sim.SceneSpec` plus the ``recording`` and ``audio`` tables."""
    definitions: dict[str, dict] = {}
    root = _object(spec.SceneSpec, definitions)
    root["properties"]["recording"] = _reference(RecordingSpec, definitions)
    root["properties"]["audio"] = _reference(AudioSpec, definitions)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": ID,
        "title": "falls scene",
        **root,
        "$defs": dict(sorted(definitions.items())),
    }


def schema_text() -> str:
    """The schema as the committed file holds it (sorted, indented, a final newline)."""
    return json.dumps(scene_schema(), indent=2) + "\n"


def _doc(cls: type) -> str:
    return " ".join((inspect.getdoc(cls) or "").split())


def _reference(cls: type, definitions: dict) -> dict:
    if cls.__name__ not in definitions:
        definitions[cls.__name__] = {}  # placeholder against recursion
        definitions[cls.__name__] = _object(cls, definitions)
    return {"$ref": f"#/$defs/{cls.__name__}"}


def _object(cls: type, definitions: dict) -> dict:
    hints = typing.get_type_hints(cls)
    properties, required = {}, []
    for field in dataclasses.fields(cls):
        plain = animated(hints[field.name])
        node = _bounded(_type(plain if plain is not None else hints[field.name], definitions), field)
        if plain is not None:  # a plain value or a curve of them (the loader bounds each key's value alike)
            node = {"anyOf": [node, _curve(plain, definitions)]}
        if field.metadata.get("doc"):
            node["description"] = field.metadata["doc"]
        default = _default(field)
        if default is not dataclasses.MISSING:
            node["default"] = default
        if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            required.append(field.name)
        properties[field.name] = node
    out: dict[str, Any] = {"type": "object", "description": _doc(cls), "properties": properties}
    if required:
        out["required"] = required
    out["additionalProperties"] = False
    return out


def _bounded(node: dict, field: dataclasses.Field, infinite: bool | None = None) -> dict:
    """``node`` with the field's bounds; every number finite and within +-MAGNITUDE unless the
    field (or ``infinite``) says otherwise."""
    bounds = field.metadata.get("bounds", {})
    for key, limit in bounds.items():
        node[_BOUNDS[key]] = limit
    if infinite is None:
        infinite = field.metadata.get("infinite", False)
    if node.get("type") in ("number", "integer") and not infinite:
        if not {"le", "lt"} & set(bounds):
            node["maximum"] = spec.MAGNITUDE
        if not {"ge", "gt"} & set(bounds):
            node["minimum"] = -spec.MAGNITUDE
    return node


def _curve(plain: Any, definitions: dict) -> dict:
    """A reference to the curve of ``plain`` values (:class:`sim.spec.Curve`): its table, or
    the bare list of keys; one definition per kind of value."""
    name = "CurveOfNumbers" if plain is float else f"CurveOfVectors{len(typing.get_args(plain))}"
    if name not in definitions:
        value = _type(plain, definitions)
        finite = {"minimum": -spec.MAGNITUDE, "maximum": spec.MAGNITUDE}
        if value.get("type") == "number":
            value.update(finite)
        else:
            value["prefixItems"] = [{"type": "number", **finite} for _ in value["prefixItems"]]
        key = {"type": "array", "prefixItems": [{"type": "number", **finite}, value], "minItems": 2, "maxItems": 2}
        keys = {
            "type": "array",
            "items": key,
            "minItems": 1,
            "maxItems": MAX_KEYS,
            "description": "[t s, value] keys, t increasing; each value within the field's own bounds",
        }
        table = {
            "type": "object",
            "description": _doc(spec.Curve),
            "properties": {
                "keys": keys,
                "interpolation": {"type": "string", "enum": [m.value for m in spec.Interpolation], "default": "linear"},
                "ends": {"type": "string", "enum": [m.value for m in spec.Ends], "default": "hold"},
            },
            "required": ["keys"],
            "additionalProperties": False,
        }
        definitions[name] = {"anyOf": [table, keys]}
    return {"$ref": f"#/$defs/{name}"}


def _default(field: dataclasses.Field) -> Any:
    """A JSON value of the field's default, or MISSING (no default, or one JSON cannot hold)."""
    value = field.default
    if value is dataclasses.MISSING or dataclasses.is_dataclass(value):
        return dataclasses.MISSING
    value = _plain(value)
    return dataclasses.MISSING if value is dataclasses.MISSING else value


def _plain(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, float):
        return value if math.isfinite(value) else dataclasses.MISSING
    if isinstance(value, tuple):
        items = [_plain(v) for v in value]
        return dataclasses.MISSING if any(v is dataclasses.MISSING for v in items) else items
    return value


def _type(tp: Any, definitions: dict) -> dict:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):  # emitters and solids: one table per kind
        return {"oneOf": [_reference(option, definitions) for option in typing.get_args(tp)]}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):  # a spec class (an annotation is never an instance)
        return _reference(tp, definitions)
    if origin is Literal:
        choices = list(typing.get_args(tp))
        return {"const": choices[0]} if len(choices) == 1 else {"enum": choices}
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return {"type": "string", "enum": [member.value for member in tp]}
    if tp is bool:
        return {"type": "boolean"}
    if tp is str:
        return {"type": "string"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            if args[0] == tuple[str, spec.MaterialSpec]:  # materials: a table of named tables
                return {"type": "object", "additionalProperties": _reference(spec.MaterialSpec, definitions)}
            return {"type": "array", "items": _type(args[0], definitions)}
        return {
            "type": "array",
            "prefixItems": [_type(a, definitions) for a in args],
            "minItems": len(args),
            "maxItems": len(args),
        }
    raise TypeError(f"no schema for {tp!r}")
