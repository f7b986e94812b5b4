"""Moving solids: a prescribed rigid motion (the water does not push back), and the swept
contact test in the solid's own frame.

A solid with a ``motion`` turns by angle(t) = ``angle_deg``(t) + ``angular_velocity_deg`` t
about ``axis`` through ``pivot`` and is then moved by ``translate``(t): a point the scene places
at x is at pivot + translate(t) + R(angle(t)) (x - pivot) at time t.

Over one step the pose moves linearly between its ends (the angle and the shift each vary
linearly in the step's fraction tau): exact for a constant turn or a linear translation, and
within O(dt^2) of a curve. A drop's straight path over the step is carried into the solid's
frame at both ends of the part being tested and swept as the straight chord between them,
against the solid's geometry compiled where the scene places it (the same tests as a resting
solid: :func:`sim.solids.sweep.first_hits`), so nothing tunnels through a fast paddle or a
rising gate. The chord of a turning frame leaves the true relative path by at most
r dtheta^2 / 8 (r the distance from the axis, dtheta the turn in a step); a scene may turn a
solid at most :data:`MAX_TURN_DEG` in a step. The contact's velocity is the surface's: a rigid
motion's u = translate' + omega x (x - pivot - translate), and the impact is answered
relative to it (:mod:`sim.impacts`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sim import curves
from sim.curves import Track

if TYPE_CHECKING:
    from sim.solids.compiled import Solids
    from sim.spec.scene import MotionSpec

#: The largest turn (degrees) a moving solid may make in one step: the chord of the turning
#: frame then stays within 1.5e-4 of the distance from the axis of the true relative path.
MAX_TURN_DEG = 2.0


def rotation_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) R turning by ``angle`` rad about the unit ``axis``: cos a I + sin a [k]x + (1 - cos a) k k^T."""
    cos, sin = math.cos(angle), math.sin(angle)
    k0, k1, k2 = axis
    cross = np.array([[0.0, -k2, k1], [k2, 0.0, -k0], [-k1, k0, 0.0]])
    return cos * np.eye(3) + sin * cross + (1.0 - cos) * np.outer(axis, axis)


@dataclass(frozen=True)
class Rigid:
    """A moving solid: its geometry ``body`` (:class:`~sim.solids.compiled.Solids` of this one
    solid, where the scene places it), its motion and a bounding sphere of the body (``centre``,
    ``reach``; inf for a plane). A step's poses are :class:`Frames`."""

    solid: int
    body: Solids
    axis: np.ndarray
    pivot: np.ndarray
    angle: float | Track  # degrees: the motion's angle_deg (its curve, or its value)
    spin: float  # rad/s
    translate: np.ndarray | Track
    centre: np.ndarray
    reach: float

    def turned(self, t: float) -> float:
        """rad turned at time ``t`` s."""
        curve = self.angle.at(t) if isinstance(self.angle, Track) else self.angle
        return float(np.radians(curve)) + self.spin * t

    def shifted(self, t: float) -> np.ndarray:
        """(3,) m moved at time ``t`` s."""
        return np.asarray(self.translate.at(t) if isinstance(self.translate, Track) else self.translate, dtype=float)

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), offset (3,)): a point placed at x by the scene is at R x + offset at ``t`` s."""
        rotation = rotation_matrix(self.axis, self.turned(t))
        return rotation, self.pivot + self.shifted(t) - rotation @ self.pivot


def rotate_rows(points: np.ndarray, axes: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(N, 3) ``points`` each turned by its ``angle`` (N,) rad about its unit axis ``axes``
    (N, 3) through the origin (Rodrigues: p cos a + (k x p) sin a + k (k . p)(1 - cos a))."""
    cos, sin = np.cos(angle)[:, None], np.sin(angle)[:, None]
    k0, k1, k2 = axes[:, 0], axes[:, 1], axes[:, 2]
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    cross = np.column_stack([k1 * z - k2 * y, k2 * x - k0 * z, k0 * y - k1 * x])
    along = (k0 * x + k1 * y + k2 * z)[:, None] * axes
    return points * cos + cross * sin + along * (1.0 - cos)


@dataclass(frozen=True)
class Frames:
    """The step's poses of the moving solids as arrays over them (M,), so that many (point,
    solid) pairs move between the world and the solids' frames in one pass; and the balls that
    hold each solid over the whole step (its body's ball at mid-step, grown by half the path of
    its centre: its shift plus its arc; inf for a plane)."""

    axis: np.ndarray  # (M, 3)
    pivot: np.ndarray  # (M, 3)
    angle0: np.ndarray  # (M,) rad at the step's start
    angle1: np.ndarray
    shift0: np.ndarray  # (M, 3) m
    shift1: np.ndarray
    dt: float
    centre: np.ndarray  # (M, 3) m, the swept balls
    radius: np.ndarray  # (M,) m
    bounded: np.ndarray  # indices of the movers whose ball is finite

    @classmethod
    def at(cls, movers: tuple[Rigid, ...], t0: float, dt: float) -> Frames:
        """The poses over the step [t0, t0 + dt]."""
        column = lambda get: np.array([get(m) for m in movers], dtype=float)  # noqa: E731
        axis, pivot = column(lambda m: m.axis).reshape(-1, 3), column(lambda m: m.pivot).reshape(-1, 3)
        angle0, angle1 = column(lambda m: m.turned(t0)), column(lambda m: m.turned(t0 + dt))
        shift0 = column(lambda m: m.shifted(t0)).reshape(-1, 3)
        shift1 = column(lambda m: m.shifted(t0 + dt)).reshape(-1, 3)
        centre, reach = column(lambda m: m.centre).reshape(-1, 3), column(lambda m: m.reach)
        arm = np.where(np.isfinite(reach)[:, None], centre - pivot, 0.0)
        middle = pivot + 0.5 * (shift0 + shift1) + rotate_rows(arm, axis, 0.5 * (angle0 + angle1))
        along = np.einsum("ij,ij->i", arm, axis)
        radial = np.sqrt(np.maximum(np.einsum("ij,ij->i", arm, arm) - along * along, 0.0))
        travel = np.sqrt(np.einsum("ij,ij->i", shift1 - shift0, shift1 - shift0))
        radius = reach + 0.5 * (travel + radial * np.abs(angle1 - angle0)) + 1e-9 * (1.0 + reach)
        bounded = np.flatnonzero(np.isfinite(radius))
        return cls(axis, pivot, angle0, angle1, shift0, shift1, dt, middle, radius, bounded)

    def _pose(self, which: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a0, a1 = self.angle0[which], self.angle1[which]
        s0, s1 = self.shift0[which], self.shift1[which]
        return a0 + tau * (a1 - a0), s0 + tau[:, None] * (s1 - s0)

    def to_body(self, points: np.ndarray, which: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) world ``points`` of solids ``which`` (N,) (indices into the movers) at step
        fractions ``tau`` (N,), where the scene placed them ."""
        angle, shift = self._pose(which, tau)
        pivot = self.pivot[which]
        return pivot + rotate_rows(points - pivot - shift, self.axis[which], -angle)

    def to_world(self, points: np.ndarray, which: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) body ``points`` of solids ``which`` where they are at ``tau``."""
        angle, shift = self._pose(which, tau)
        pivot = self.pivot[which]
        return rotate_rows(points - pivot, self.axis[which], angle) + pivot + shift

    def turn(self, directions: np.ndarray, which: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) body ``directions`` of solids ``which`` as they point at ``tau``."""
        angle, _ = self._pose(which, tau)
        return rotate_rows(directions, self.axis[which], angle)

    def velocity(self, points: np.ndarray, which: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) m/s of the material of solids ``which`` at world ``points`` at ``tau``: the
        shift's rate plus omega x the arm from the (moved) axis."""
        _, shift = self._pose(which, tau)
        axis = self.axis[which]
        arm = points - self.pivot[which] - shift
        spin = ((self.angle1 - self.angle0)[which] / self.dt)[:, None]
        k0, k1, k2 = axis[:, 0], axis[:, 1], axis[:, 2]
        x, y, z = arm[:, 0], arm[:, 1], arm[:, 2]
        cross = np.column_stack([k1 * z - k2 * y, k2 * x - k0 * z, k0 * y - k1 * x])
        return (self.shift1 - self.shift0)[which] / self.dt + spin * cross

    def carried(self, points: np.ndarray, relative: np.ndarray, which: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) m: where world ``points`` of solids ``which`` at ``tau``, moving at ``relative``
        (N, 3) m/s in their frames, are at the step's end (straight in the frames)."""
        body = self.to_body(points, which, tau)
        angle, _ = self._pose(which, tau)
        drift = rotate_rows(relative, self.axis[which], -angle) * ((1.0 - tau) * self.dt)[:, None]
        return self.to_world(body + drift, which, np.ones(len(tau)))


def compile_rigid(spec: MotionSpec, solid: int, body: Solids, centre: np.ndarray, reach: float) -> Rigid:
    """The :class:`Rigid` of solid ``solid`` with geometry ``body`` and bounding sphere."""
    axis = np.array(spec.axis, dtype=float)
    angle = curves.track(spec.angle_deg)
    translate = curves.track(spec.translate)
    return Rigid(
        solid=solid,
        body=body,
        axis=axis / np.linalg.norm(axis),
        pivot=np.array(spec.pivot, dtype=float),
        angle=angle if angle is not None else float(spec.angle_deg),  # type: ignore[arg-type]
        spin=float(np.radians(spec.angular_velocity_deg)),
        translate=translate if translate is not None else np.array(spec.translate, dtype=float),
        centre=centre,
        reach=reach,
    )


def largest_turn_rate(spec: MotionSpec) -> float:
    """deg/s: the fastest a motion turns (its constant spin plus its angle curve's steepest slope)."""
    slope = curves.track(spec.angle_deg)
    return abs(spec.angular_velocity_deg) + (slope.largest_slope() if slope is not None else 0.0)
