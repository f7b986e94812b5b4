"""Frozen scene specifications: every mechanism's parameters, SI units (m, s, kg, m/s; angles
whose name ends in ``_deg`` are in degrees), Z up. Validation is :mod:`sim.spec.fields`
(types, bounds) and :mod:`sim.spec.checks` (what spans fields). A field annotated
``... | Curve`` may change over the run (:mod:`sim.spec.curve`)."""

from __future__ import annotations

import enum
import math
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from sim.spec.curve import Curve
from sim.spec.fields import RENAMED, Vec2, Vec3, named, param, parse


class Criterion(enum.StrEnum):
    """How a touching pair of drops decides between bouncing and coalescing."""

    SPEED = "speed"  # Howes & Forrest: relative speed above collision.bounce_speed bounces
    WEBER = "weber"  # Ashgriz & Poo (1990): We = rho_w U^2 D_small / sigma above weber_critical bounces
    OROURKE = "orourke"  # O'Rourke (1981): coalesce with probability min(1, 2.4 f(gamma) / We), We on r_small


class RestitutionLaw(enum.StrEnum):
    """Normal restitution of a solid as a function of the incidence angle."""

    SMOOTH = "smooth"  # head_on + (grazing - head_on) cos^2(theta)
    BAI_GOSMAN = "bai-gosman"  # Bai & Gosman (1995): 0.993 - 1.76 theta + 1.56 theta^2 - 0.49 theta^3
    CONSTANT = "constant"  # restitution_value at every angle


class ShieldLaw(enum.StrEnum):
    """How the water around a drop damps the wind it feels (n other drops in its cell)."""

    RATIONAL = "rational"  # 1 / (1 + n / shield_count)
    EXPONENTIAL = "exponential"  # exp(-n / shield_count)
    NONE = "none"  # the full wind


class WindKind(enum.StrEnum):
    UNIFORM = "uniform"  # everywhere
    REGION = "region"  # inside a box, fading at its faces
    GUST = "gust"  # everywhere, its speed modulated by seeded smooth noise


# ---------------------------------------------------------------------------------------------
# Physics, collisions, materials
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PhysicsSpec:
    """Constants of the water and the air: defaults for 20 C and 1013 hPa (Gunn & Kinzer's
    conditions), Z up."""

    gravity: Vec3 = (0.0, 0.0, -9.81)
    air_density: float = param(1.204, gt=0, le=100, doc="kg/m^3")
    air_viscosity: float = param(1.81e-5, ge=1e-7, le=1, doc="Pa s")
    water_density: float = param(998.0, ge=1, le=1e5, doc="kg/m^3")
    surface_tension: float = param(0.0728, ge=1e-4, le=1e4, doc="N/m")
    drag: bool = True


@dataclass(frozen=True)
class CollisionSpec:
    """Particle-particle contact: bounce when fast, coalesce when slow.

    ``criterion`` (:class:`Criterion`), with U the relative speed and sigma the surface tension:

    * ``speed`` (Howes & Forrest): U above ``bounce_speed`` bounces.
    * ``weber`` (Ashgriz & Poo 1990): the Weber number on the smaller drop's *diameter*,
      We = rho_w U^2 D_small / sigma, above ``weber_critical`` bounces (head-on water drops
      separate above ~19).
    * ``orourke`` (O'Rourke 1981): coalesce with probability E = min(1, 2.4 f(gamma) / We),
      f(gamma) = gamma^3 - 2.4 gamma^2 + 2.7 gamma, gamma = r_large / r_small, on the collisional
      Weber number on the smaller drop's *radius*, We = rho_w U^2 r_small / sigma.
    """

    enabled: bool = True
    criterion: Criterion = Criterion.SPEED
    bounce_speed: float = param(1.0, ge=0, doc="m/s")
    weber_critical: float = param(19.0, gt=0)
    restitution: float = param(0.5, ge=0, le=1)


@dataclass(frozen=True)
class MaterialSpec:
    """How a solid answers an impact.

    ``restitution`` (:class:`RestitutionLaw`): the normal restitution e(theta), theta the
    incidence angle from the surface; ``smooth`` is e = restitution_head_on + (restitution_grazing
    - restitution_head_on) cos^2 theta, ``bai-gosman`` the polynomial 0.993 - 1.76 theta +
    1.56 theta^2 - 0.49 theta^3, ``constant`` is ``restitution_value``. ``roughness`` is the
    standard deviation of the random perturbation added to the unit normal.

    ``friction`` is a Coulomb coefficient: the tangential impulse of a contact is at most
    ``friction`` times its normal impulse. At an impact the normal impulse per unit mass is
    (1 + e) v_n; a drop sliding down a slope loses tangential speed at friction g cos(slope).

    A contact approaching slower than ``slide_speed`` along the normal is sliding (water
    running over the surface): its normal velocity is removed, friction acts, and it is not an
    impact. Impacts faster than ``split_speed`` split drops larger than ``split_min_radius``.
    """

    restitution: RestitutionLaw = RestitutionLaw.SMOOTH
    restitution_grazing: float = param(1.0, ge=0, le=1)
    restitution_head_on: float = param(0.05, ge=0, le=1)
    restitution_value: float = param(0.5, ge=0, le=1)
    roughness: float = param(0.1, ge=0, le=2)
    friction: float = param(0.05, ge=0, le=2, doc="Coulomb coefficient: tangential / normal impulse")
    split_speed: float = param(math.inf, gt=0, doc="m/s impact speed above which a drop splits", infinite=True)
    split_min_radius: float = param(2.5e-4, ge=0, doc="m; smaller drops never split")
    split_spread: float = param(0.3, ge=0, le=1, doc="child separation speed / rebound speed")
    absorb: bool = False
    slide_speed: float = param(0.25, ge=0, doc="m/s; slower normal approach is sliding, not an impact")


# ---------------------------------------------------------------------------------------------
# Emitters
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DropSizeSpec:
    """Log-normal drop radius: median ``radius``, log standard deviation ``spread``, clipped
    to [``min_radius``, ``max_radius``] (both default to a quarter and four times the median)."""

    radius: float | Curve = param(1.5e-3, ge=1e-6, le=0.05, doc="m")
    spread: float = param(0.2, ge=0, le=2)
    min_radius: float = param(0.0, ge=0, le=0.05, doc="m")
    max_radius: float = param(math.inf, gt=0, doc="m", infinite=True)


@dataclass(frozen=True)
class NozzleSpec:
    """A jet: drops leave a disc of ``nozzle_radius`` in a cone about ``direction``."""

    kind: Literal["nozzle"]
    position: Vec3 | Curve
    direction: Vec3 | Curve = (0.0, 0.0, 1.0)
    speed: float | Curve = param(5.0, ge=0, doc="m/s")
    speed_jitter: float = param(0.02, ge=0, le=1, doc="relative")
    spread_deg: float | Curve = param(2.0, ge=0, le=90, doc="cone half-angle")
    nozzle_radius: float = param(0.01, ge=0, doc="m")
    rate: float | Curve = param(1000.0, ge=0, le=1e9, doc="drops/s")
    drops: DropSizeSpec = DropSizeSpec()
    start: float = param(0.0, ge=0, doc="s")
    stop: float = param(math.inf, gt=0, doc="s", infinite=True)


@dataclass(frozen=True)
class LipSpec:
    """A waterfall crest: drops leave a polyline, moving ``speed`` horizontally to the right of
    the line (walking from the first point to the last, seen from above) plus ``velocity``; the
    whole crest is moved by ``offset`` (a curve: a gate that rises, a crest that sways)."""

    kind: Literal["lip"]
    points: tuple[Vec3, ...]
    offset: Vec3 | Curve = (0.0, 0.0, 0.0)
    speed: float | Curve = param(1.5, ge=0, doc="m/s")
    velocity: Vec3 | Curve = (0.0, 0.0, 0.0)
    jitter: float = param(0.05, ge=0, doc="m/s standard deviation")
    thickness: float = param(0.02, ge=0, doc="m, sheet thickness")
    rate: float | Curve = param(5000.0, ge=0, le=1e9, doc="drops/s")
    drops: DropSizeSpec = DropSizeSpec()
    start: float = param(0.0, ge=0, doc="s")
    stop: float = param(math.inf, gt=0, doc="s", infinite=True)


@dataclass(frozen=True)
class AreaSpec:
    """Rain or spray: drops appear uniformly over a horizontal rectangle."""

    kind: Literal["area"]
    center: Vec3 | Curve
    size: Vec2
    velocity: Vec3 | Curve = (0.0, 0.0, 0.0)
    jitter: float = param(0.1, ge=0, doc="m/s standard deviation")
    rate: float | Curve = param(1000.0, ge=0, le=1e9, doc="drops/s")
    drops: DropSizeSpec = DropSizeSpec()
    start: float = param(0.0, ge=0, doc="s")
    stop: float = param(math.inf, gt=0, doc="s", infinite=True)


EmitterSpec = NozzleSpec | LipSpec | AreaSpec


# ---------------------------------------------------------------------------------------------
# Solids
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotionSpec:
    """A solid's prescribed rigid motion (the water does not push it): it turns by
    ``angle_deg`` (a curve, or a fixed angle) plus ``angular_velocity_deg`` x t about ``axis``
    through ``pivot``, and is moved by ``translate`` (m, a curve or a fixed offset): a point the
    scene places at x is at pivot + translate(t) + R(angle(t)) (x - pivot). Water meets it in
    its moving frame and rebounds relative to its surface's velocity (:mod:`sim.solids.motion`)."""

    translate: Vec3 | Curve = (0.0, 0.0, 0.0)
    axis: Vec3 = (0.0, 0.0, 1.0)
    pivot: Vec3 = (0.0, 0.0, 0.0)
    angle_deg: float | Curve = 0.0
    angular_velocity_deg: float = param(0.0, doc="deg/s, a constant turn (wheels, turntables)")

    @property
    def moves(self) -> bool:
        return self != MotionSpec()


@dataclass(frozen=True)
class SphereSpec:
    kind: Literal["sphere"]
    center: Vec3
    radius: float = param(ge=1e-6, doc="m")
    material: str = "default"
    name: str = ""
    motion: MotionSpec = MotionSpec()


@dataclass(frozen=True)
class PlaneSpec:
    """An infinite one-sided plane; particles stay on the side ``normal`` points to."""

    kind: Literal["plane"]
    point: Vec3 = (0.0, 0.0, 0.0)
    normal: Vec3 = (0.0, 0.0, 1.0)
    material: str = "default"
    name: str = ""
    motion: MotionSpec = MotionSpec()


@dataclass(frozen=True)
class RectangleSpec:
    """A bounded two-sided rectangle spanning ``center`` +- ``u``/2 +- ``v``/2."""

    kind: Literal["rectangle"]
    center: Vec3
    u: Vec3
    v: Vec3
    material: str = "default"
    name: str = ""
    motion: MotionSpec = MotionSpec()


@dataclass(frozen=True)
class PolygonSpec:
    """A planar simple polygon (convex or not), two-sided; triangulated by ear clipping."""

    kind: Literal["polygon"]
    vertices: tuple[Vec3, ...]
    material: str = "default"
    name: str = ""
    motion: MotionSpec = MotionSpec()


@dataclass(frozen=True)
class MeshSpec:
    """A two-sided triangle mesh: ``vertices`` (V, 3) m and ``triangles`` (T, 3) indices, or a
    mesh ``file`` (OBJ, STL, PLY, glTF/GLB, OFF; relative to the scene file) that the scene
    loader reads into them. The vertices are placed as translate + R (scale * v), R turning by
    ``rotate_deg`` about x, then y, then z (a glTF file, Y up, needs ``rotate_deg = [90, 0, 0]``)."""

    kind: Literal["mesh"]
    vertices: tuple[Vec3, ...] = ()
    triangles: tuple[tuple[int, int, int], ...] = ()
    file: str = field(default="", metadata={"doc": "mesh file read by the scene loader, relative to the scene file"})
    scale: Vec3 = (1.0, 1.0, 1.0)
    rotate_deg: Vec3 = (0.0, 0.0, 0.0)
    translate: Vec3 = (0.0, 0.0, 0.0)
    material: str = "default"
    name: str = ""
    motion: MotionSpec = MotionSpec()


@dataclass(frozen=True)
class HeightfieldSpec:
    """Terrain z = origin.z + vertical_scale heights[row][col] at (origin.x + col cell.x,
    origin.y + row cell.y); the heights may come from a grid ``file`` (a greyscale PNG, top row
    at the far +y edge, or a ``.npy`` array), a DEM, that the scene loader reads."""

    kind: Literal["heightfield"]
    origin: Vec3
    cell: Vec2
    heights: tuple[tuple[float, ...], ...] = ()
    file: str = field(default="", metadata={"doc": "height grid read by the scene loader, relative to the scene file"})
    vertical_scale: float = param(
        1.0, gt=0, le=1e6, doc="m per unit of the heights (of a 16-bit PNG: m per grey level)"
    )
    material: str = "default"
    name: str = ""
    motion: MotionSpec = MotionSpec()


@dataclass(frozen=True)
class PoolSpec:
    """Still water over a region: its surface at z = ``level`` moves as linear
    capillary-gravity waves over a grid of square cells ``cell`` m wide (0: the region's longest
    side / 128), in water ``depth`` m deep of kinematic ``viscosity`` (a ``level`` that follows a
    curve raises and lowers the whole surface; the waves keep ``depth``). The region is the
    rectangle [``min``, ``max``] (x, y) or the simple polygon ``vertices`` ((x, y) each). Drops
    that reach the surface enter the pool (see :mod:`sim.waves`, :mod:`sim.splash`,
    :mod:`sim.whitewater`)."""

    kind: Literal["pool"]
    level: float | Curve = param(doc="m, height of the still surface (a curve: a pool that fills or drains)")
    min: Vec2 = (0.0, 0.0)
    max: Vec2 = (0.0, 0.0)
    vertices: tuple[Vec2, ...] = ()
    depth: float = param(2.0, gt=0, le=1e4, doc="m, still-water depth")
    cell: float = param(0.0, ge=0, doc="m, wave grid cell; 0: the region's longest side / 128")
    viscosity: float = param(1.0e-6, ge=0, le=1, doc="m^2/s, kinematic (waves decay at 2 viscosity k^2)")
    material: str = "default"
    name: str = ""
    motion: MotionSpec = MotionSpec()


SolidSpec = SphereSpec | PlaneSpec | RectangleSpec | PolygonSpec | MeshSpec | HeightfieldSpec | PoolSpec


# ---------------------------------------------------------------------------------------------
# Winds and mist
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WindSpec:
    """Moving air acting through drag.

    ``kind`` (:class:`WindKind`): ``uniform`` everywhere; ``region`` inside the box [``region_min``,
    ``region_max``], fading over ``falloff`` metres at its faces; ``gust``: uniform, with speed
    multiplied by 1 + ``gust`` * n(t), n a smooth seeded noise in [-1, 1] changing every
    ``gust_period`` seconds.

    Shielding (the paper's density damping): space is cut into cells aligned with the wind,
    ``shield_depth`` deep along it and ``shield_width`` wide across, i.e. patches of the plane
    normal to the wind. With n the other water drops in a drop's cell, the wind it feels is
    multiplied by (``shield_law``, :class:`ShieldLaw`) 1/(1 + n/``shield_count``) (``rational``),
    exp(-n/``shield_count``) (``exponential``) or 1 (``none``): dense water masks the wind,
    lone drops are blown about.
    Mist feels the full wind.
    """

    kind: WindKind = WindKind.UNIFORM
    direction: Vec3 | Curve = (1.0, 0.0, 0.0)
    speed: float | Curve = param(5.0, ge=0, doc="m/s")
    region_min: Vec3 | Curve = param((-math.inf, -math.inf, -math.inf), infinite=True)
    region_max: Vec3 | Curve = param((math.inf, math.inf, math.inf), infinite=True)
    falloff: float = param(0.0, ge=0, doc="m")
    gust: float = param(0.5, ge=0, le=1)
    gust_period: float = param(1.0, gt=0, doc="s")
    shield_law: ShieldLaw = ShieldLaw.RATIONAL
    shield_width: float = param(0.05, ge=1e-4, doc="m, cell size across the wind")
    shield_depth: float = param(0.02, ge=1e-4, doc="m, cell size along the wind")
    shield_count: float = param(4.0, ge=1e-3)


@dataclass(frozen=True)
class MistSpec:
    """Mist: a second, light particle class shed by water (the paper's four causes).

    Shedding is by rate, so that it does not depend on the time step:

    * speed: water faster than ``speed_threshold`` sheds ``speed_rate`` puffs per second
      (a Poisson count over the time it spends that fast);
    * impact: a solid impact faster than ``impact_speed`` sheds ``impact_count`` puffs;
    * split: a split sheds ``split_count`` puffs;
    * deceleration: a braking drop sheds ``deceleration_per_speed`` puffs per m/s of speed it
      loses (Poisson): all the speed it loses in contacts with other drops (braking there is
      sudden), and the speed drag takes while that braking is harder than
      ``deceleration_threshold`` (impacts on solids shed impact mist instead).

    A puff's mass is that of a water droplet of ``radius``, taken from its parent (at most
    ``max_parent_fraction`` of it per step). It leaves with ``inherit`` times its parent's
    velocity plus ``ejection_speed`` in a random direction. It is born at age 0 and lives
    ``lifetime`` s (1 +- ``lifetime_jitter``, uniform); its radius swells as
    (1 + ``swell`` sin(pi age / its lifetime)). It feels the full wind, the air dragged by the
    water sharing its grid cell ``entrainment_radius`` wide (``entrainment`` times their mean
    velocity), an upward ``buoyancy``, and turbulent air: an Ornstein-Uhlenbeck velocity of
    correlation time ``turbulence_time`` whose random walk spreads a puff by ``turbulence``
    sqrt(t) metres per axis (over times longer than ``turbulence_time``).
    """

    enabled: bool = True
    radius: float = param(1.0e-5, ge=1e-7, le=1e-3, doc="m (20 um droplets settle at ~1.2 cm/s)")
    max_particles: int = param(0, ge=0, le=50_000_000, doc="capacity; 0 means the scene's max_particles")
    lifetime: float = param(2.0, gt=0, doc="s")
    lifetime_jitter: float = param(0.3, ge=0, lt=1, doc="relative half-width of the uniform lifetime spread")
    swell: float = param(1.5, ge=0)
    buoyancy: float = param(0.5, doc="m/s^2 upward")
    turbulence: float = param(0.1, ge=0, doc="m per sqrt(s): the random walk of a puff")
    turbulence_time: float = param(0.1, gt=0, doc="s, correlation time of the turbulent air")
    entrainment: float = param(0.5, ge=0, le=1)
    entrainment_radius: float = param(0.1, ge=1e-3, doc="m")
    inherit: float = param(0.3, ge=0, le=1, doc="fraction of the parent velocity")
    ejection_speed: float = param(0.5, ge=0, doc="m/s random ejection")
    speed_threshold: float = param(8.0, ge=0, doc="m/s")
    speed_rate: float = param(2.0, ge=0, le=1e7, doc="puffs per second per fast drop")
    impact_speed: float = param(2.0, ge=0, doc="m/s")
    impact_count: int = param(2, ge=0, le=1000, doc="puffs per impact")
    split_count: int = param(2, ge=0, le=1000, doc="puffs per split")
    deceleration_threshold: float = param(60.0, gt=0, doc="m/s^2")
    deceleration_per_speed: float = param(1.0, ge=0, le=1e4, doc="puffs per m/s of speed lost while braking")
    max_parent_fraction: float = param(0.2, gt=0, le=0.5)


@dataclass(frozen=True)
class SplashSpec:
    """Crown splashes of drops entering a pool (Okawa, Shiraishi & Mori 2006): an entry whose
    K = We Oh^-0.4 (on the drop's diameter and normal speed) exceeds ``threshold`` ejects
    secondary drops, in number and total mass given by the correlations of :mod:`sim.splash`,
    at most ``max_ejecta`` per splash. They leave the crown's rim, ``rim_radius`` drop radii
    from the entry point, at ``speed_fraction`` of the entry speed (jittered by
    ``speed_jitter``), ``angle_deg`` above the surface (+- ``angle_jitter_deg``)."""

    enabled: bool = True
    threshold: float = param(2100.0, gt=0, doc="K = We Oh^-0.4 at the onset of splashing")
    max_ejecta: int = param(8, ge=1, le=10_000, doc="secondary drops per splash at most (they carry the mass of all)")
    min_radius: float = param(5.0e-5, gt=0, le=0.01, doc="m, smallest secondary drop")
    rim_radius: float = param(2.0, ge=0, le=100, doc="drop radii from the entry point")
    speed_fraction: float = param(0.3, gt=0, le=1, doc="ejection speed / entry speed")
    speed_jitter: float = param(0.3, ge=0, lt=1, doc="relative half-width of the uniform spread")
    angle_deg: float = param(60.0, ge=5, le=90, doc="mean ejection angle above the surface")
    angle_jitter_deg: float = param(15.0, ge=0, le=45, doc="half-width of the uniform spread")


@dataclass(frozen=True)
class BubbleSpec:
    """Air bubbles the pool's entries trap (:mod:`sim.whitewater`).

    A drop in the regular-entrainment band of Oguz & Prosperetti (1990) (41 Fr^0.179 < We <
    48.3 Fr^0.247 on its diameter and normal speed: small drops near terminal speed, rain)
    traps one bubble of ``regular_radius`` (+- ``regular_spread``, log-normal). A splashing
    entry traps ``entrainment`` of its volume as air, in bubbles whose radii follow the
    a^-10/3 spectrum of Deane & Stokes (2002) between ``min_radius`` and ``max_radius``.
    Bubbles are born ``birth_depth`` drop diameters below the surface, rise at their terminal
    speed in clean water (Jamialahmadi, Branch & Mueller-Steinhagen 1994), drift with
    ``carry`` times the surface flow, and become foam at the surface."""

    enabled: bool = True
    max_particles: int = param(0, ge=0, le=50_000_000, doc="capacity; 0 means the scene's max_particles / 4")
    regular_radius: float = param(2.3e-4, gt=0, le=0.01, doc="m, bubble of a regular entrainment")
    regular_spread: float = param(0.05, ge=0, le=1, doc="log standard deviation of its radius")
    entrainment: float = param(0.02, ge=0, le=1, doc="air volume trapped / drop volume, splashing entries")
    min_radius: float = param(1.0e-4, gt=0, le=0.01, doc="m")
    max_radius: float = param(3.0e-3, gt=0, le=0.05, doc="m")
    max_per_entry: int = param(32, ge=1, le=10_000, doc="bubbles per entry at most")
    birth_depth: float = param(2.0, ge=0, le=1000, doc="drop diameters below the surface")
    carry: float = param(0.3, ge=0, le=1, doc="fraction of the surface flow a bubble drifts with")


@dataclass(frozen=True)
class FoamSpec:
    """Foam: bubbles that reached a pool's surface ride its flow, spread by a random walk of
    ``spread`` m per sqrt(s) per axis, and burst with a ``half_life`` (each foam patch lives an
    exponentially distributed time)."""

    enabled: bool = True
    max_particles: int = param(0, ge=0, le=50_000_000, doc="capacity; 0 means the scene's max_particles / 4")
    half_life: float = param(2.0, gt=0, le=1e6, doc="s")
    spread: float = param(0.02, ge=0, le=100, doc="m per sqrt(s)")


@dataclass(frozen=True)
class BoundsSpec:
    """Particles leaving the box are removed."""

    min: Vec3 = param((-10.0, -10.0, -1.0), infinite=True)
    max: Vec3 = param((10.0, 10.0, 20.0), infinite=True)


@dataclass(frozen=True)
class SceneSpec:
    """A whole scene: time step, capacity, bounds and every mechanism of the model."""

    name: str
    duration: float = param(gt=0, doc="s")
    dt: float = param(gt=0, le=0.1, doc="s")
    max_particles: int = param(gt=0, le=50_000_000, doc="water capacity; ~90 B per slot")
    description: str = ""
    seed: int = param(0, ge=0, lt=2**64)
    bounds: BoundsSpec = BoundsSpec()
    physics: PhysicsSpec = PhysicsSpec()
    collision: CollisionSpec = CollisionSpec()
    mist: MistSpec = MistSpec()
    splash: SplashSpec = SplashSpec()
    bubbles: BubbleSpec = BubbleSpec()
    foam: FoamSpec = FoamSpec()
    materials: tuple[tuple[str, MaterialSpec], ...] = named(MaterialSpec)
    emitters: tuple[EmitterSpec, ...] = ()
    solids: tuple[SolidSpec, ...] = ()
    winds: tuple[WindSpec, ...] = ()

    @property
    def step_count(self) -> int:
        """Number of steps covering ``duration``."""
        return max(1, math.ceil(self.duration / self.dt - 1e-9))

    @property
    def mist_capacity(self) -> int:
        return self.mist.max_particles or self.max_particles

    @property
    def pools(self) -> tuple[tuple[int, PoolSpec], ...]:
        """(solid index, spec) of each pool."""
        return tuple((i, s) for i, s in enumerate(self.solids) if isinstance(s, PoolSpec))

    @property
    def bubble_capacity(self) -> int:
        """Bubble slots (none without a pool)."""
        return (self.bubbles.max_particles or max(1, self.max_particles // 4)) if self.pools else 0

    @property
    def foam_capacity(self) -> int:
        """Foam slots (none without a pool)."""
        return (self.foam.max_particles or max(1, self.max_particles // 4)) if self.pools else 0

    def material(self, name: str) -> MaterialSpec:
        return dict(self.materials).get(name, MaterialSpec())

    @classmethod
    def from_dict(cls, data: typing.Mapping[str, Any]) -> SceneSpec:
        """Validate a parsed scene mapping into a spec; raises :class:`SpecError`."""
        return parse(cls, data, "")


RENAMED[(MistSpec, "deceleration_count")] = (
    "was replaced by deceleration_per_speed (puffs per m/s of speed lost while braking): "
    "braking mist is now a rate, independent of dt"
)
