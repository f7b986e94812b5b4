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

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sim import curves, vec
from sim.curves import Track

if TYPE_CHECKING:
    from sim.solids.compiled import Solids
    from sim.spec.scene import MotionSpec

#: The largest turn (degrees) a moving solid may make in one step: the chord of the turning
#: frame then stays within 1.5e-4 of the distance from the axis of the true relative path.
MAX_TURN_DEG = 2.0


def rotate(points: np.ndarray, axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """(N, 3) ``points`` turned by ``angle`` (N,) or scalar rad about the unit ``axis`` (3,)
    through the origin (Rodrigues: p cos a + (k x p) sin a + k (k . p)(1 - cos a))."""
    cos, sin = np.cos(angle), np.sin(angle)
    if np.ndim(angle):
        cos, sin = cos[:, None], sin[:, None]
    along = (points @ axis)[:, None] * axis
    return points * cos + across(axis, points) * sin + along * (1.0 - cos)


def across(axis: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) axis x points, for a (3,) ``axis`` (np.cross pays a transpose per call)."""
    k0, k1, k2 = axis
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return np.column_stack([k1 * z - k2 * y, k2 * x - k0 * z, k0 * y - k1 * x])


def rotation_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) R with R p = :func:`rotate` (p, axis, angle): cos a I + sin a [k]x + (1 - cos a) k k^T."""
    cos, sin = math.cos(angle), math.sin(angle)
    k0, k1, k2 = axis
    cross = np.array([[0.0, -k2, k1], [k2, 0.0, -k0], [-k1, k0, 0.0]])
    return cos * np.eye(3) + sin * cross + (1.0 - cos) * np.outer(axis, axis)


@dataclass(frozen=True)
class Rigid:
    """A moving solid: its geometry ``body`` (:class:`~sim.solids.compiled.Solids` of this one
    solid, where the scene places it), its motion, a bounding sphere of the body (``centre``,
    ``reach``; inf for a plane) and the ends of the current step's pose (see :meth:`at_step`)."""

    solid: int
    body: Solids
    axis: np.ndarray
    pivot: np.ndarray
    angle: float | Track  # degrees: the motion's angle_deg (its curve, or its value)
    spin: float  # rad/s
    translate: np.ndarray | Track
    centre: np.ndarray
    reach: float
    dt: float = 1.0
    angle_ends: tuple[float, float] = (0.0, 0.0)
    shift_ends: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.zeros(3))
    ball: tuple[np.ndarray, float] = (np.zeros(3), float("inf"))  # the step's swept ball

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

    def at_step(self, t0: float, dt: float) -> Rigid:
        """This solid with the step [t0, t0 + dt]'s pose ends."""
        posed = dataclasses.replace(
            self,
            dt=dt,
            angle_ends=(self.turned(t0), self.turned(t0 + dt)),
            shift_ends=(self.shifted(t0), self.shifted(t0 + dt)),
        )
        return dataclasses.replace(posed, ball=posed.swept_ball())

    def _angle(self, tau: np.ndarray) -> np.ndarray:
        a0, a1 = self.angle_ends
        return a0 + tau * (a1 - a0)

    def _shift(self, tau: np.ndarray) -> np.ndarray:
        s0, s1 = self.shift_ends
        return s0 + tau[:, None] * (s1 - s0)

    def to_body(self, points: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) world ``points`` at step fractions ``tau`` (N,) where the scene placed them."""
        return self.pivot + rotate(points - self.pivot - self._shift(tau), self.axis, -self._angle(tau))

    def to_world(self, points: np.ndarray, tau: np.ndarray, direction: int | None = None) -> np.ndarray:
        """(N, 3) body ``points`` where they are at step fractions ``tau`` (N,); rows from
        ``direction`` on are directions (normals): turned only."""
        turned = rotate(points - self.pivot, self.axis, self._angle(tau)) + self.pivot + self._shift(tau)
        if direction is not None:
            turned[direction:] = rotate(points[direction:], self.axis, self._angle(tau[direction:]))
        return turned

    def turn(self, directions: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) body ``directions`` (normals) as they point at step fractions ``tau``."""
        return rotate(directions, self.axis, self._angle(tau))

    def carried(self, points: np.ndarray, relative: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) m: where world ``points`` at step fractions ``tau`` moving at ``relative``
        (N, 3) m/s in the solid's frame are at the step's end (straight in the frame)."""
        body = self.to_body(points, tau)
        drift = rotate(relative, self.axis, -self._angle(tau)) * ((1.0 - tau) * self.dt)[:, None]
        return self.to_world(body + drift, np.ones(len(tau)))

    def velocity(self, points: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """(N, 3) m/s of the solid's material at world ``points`` at step fractions ``tau``:
        the shift's rate plus omega x the arm from the (moved) axis."""
        (a0, a1), (s0, s1) = self.angle_ends, self.shift_ends
        arm = points - self.pivot - self._shift(tau)
        spin = (a1 - a0) / self.dt
        return (s1 - s0) / self.dt + spin * across(self.axis, arm)

    def swept_ball(self) -> tuple[np.ndarray, float]:
        """A ball holding the solid over the whole step: centre (3,) m and radius m (the body's
        ball at mid-step, grown by half the path of its centre: its shift plus its arc)."""
        (a0, a1), (s0, s1) = self.angle_ends, self.shift_ends
        arm = self.centre - self.pivot
        middle = self.pivot + 0.5 * (s0 + s1) + rotation_matrix(self.axis, 0.5 * (a0 + a1)) @ arm
        radial = float(np.sqrt(max(arm @ arm - (arm @ self.axis) ** 2, 0.0)))
        travel = float(np.sqrt((s1 - s0) @ (s1 - s0)))
        return middle, self.reach + 0.5 * (travel + radial * abs(a1 - a0)) + 1e-9 * (1.0 + self.reach)

    def hits(self, start, path, radius, rows, tau0, tau1):
        """Contacts of the moves ``start`` + s ``path`` (N, 3), s in [0, 1], of drops of
        ``radius`` (N,) whose moves span step fractions ``tau0`` .. ``tau1`` (N,), among
        ``rows`` (ascending; those that may come near, :func:`sim.solids.sweep.movers_near`):
        rows (K,), fraction s (K,), world normal (K, 3) and contact centre (K, 3)."""
        from sim.solids.sweep import first_hits

        k = len(rows)
        if k == 0:
            return rows, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        t0, t1 = tau0[rows], tau1[rows]
        ends = self.to_body(np.concatenate([start[rows], start[rows] + path[rows]]), np.concatenate([t0, t1]))
        begin, end = ends[:k], ends[k:]
        found = first_hits(self.body, begin, end - begin, radius[rows])
        if len(found.rows) == 0:
            return found.rows, found.fraction, found.normal, found.contact
        tau = t0[found.rows] + found.fraction * (t1[found.rows] - t0[found.rows])
        m = len(tau)
        turned = self.to_world(np.concatenate([found.contact, found.normal]), np.concatenate([tau, tau]), direction=m)
        return rows[found.rows], found.fraction, vec.unit(turned[m:]), turned[:m]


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
