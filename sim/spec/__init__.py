"""Frozen scene specifications and their validation (see :mod:`sim.spec.scene`)."""

from sim.spec import checks as _checks  # noqa: F401 (registers the cross-field checks)
from sim.spec.checks import SCENE_NAME
from sim.spec.fields import (
    CHECKS,
    MAGNITUDE,
    MAX_GUST_KNOTS,
    MAX_LIP_POINTS,
    MAX_POLYGON_VERTICES,
    RENAMED,
    SpecError,
    Vec2,
    Vec3,
    named,
    param,
    parse,
)
from sim.spec.scene import (
    AreaSpec,
    BoundsSpec,
    CollisionSpec,
    Criterion,
    DropSizeSpec,
    EmitterSpec,
    HeightfieldSpec,
    LipSpec,
    MaterialSpec,
    MeshSpec,
    MistSpec,
    NozzleSpec,
    PhysicsSpec,
    PlaneSpec,
    PolygonSpec,
    RectangleSpec,
    RestitutionLaw,
    SceneSpec,
    ShieldLaw,
    SolidSpec,
    SphereSpec,
    WindKind,
    WindSpec,
)

__all__ = [
    "CHECKS", "MAGNITUDE", "MAX_GUST_KNOTS", "MAX_LIP_POINTS", "MAX_POLYGON_VERTICES", "RENAMED", "SCENE_NAME",
    "AreaSpec", "BoundsSpec", "CollisionSpec", "Criterion", "DropSizeSpec", "EmitterSpec", "HeightfieldSpec",
    "LipSpec", "MaterialSpec", "MeshSpec", "MistSpec", "NozzleSpec", "PhysicsSpec", "PlaneSpec", "PolygonSpec",
    "RectangleSpec", "RestitutionLaw", "SceneSpec", "ShieldLaw", "SolidSpec", "SpecError", "SphereSpec", "Vec2",
    "Vec3", "WindKind", "WindSpec", "named", "param", "parse",
]  # fmt: skip
