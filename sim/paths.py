"""Each water drop's path over one step: where its flight starts, and the straight paths the
contacts then move it on.

A step begins with every drop's flight starting where the drop is (emitted drops start at
their launch point and moment). The motion carries each flight to the end of the step; from
then on a drop moves on a straight path, x(t) = origin + t (end - origin) over the fraction t
of the step, valid from its ``begin``: the chord of its flight at first, and after every
contact a new path from the moment of that contact. ``end`` is the water's position array,
so every drop is where its path ends when the contacts are done.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim import vec
from sim.state import Particles


@dataclass
class Paths:
    """The step's paths of rows [0, count) of the water (capacity C rows).

    Attributes:
        launch_position: (C, 3) m where each drop's flight starts (written when the step
            begins and by emission only).
        launch_velocity: (C, 3) m/s its velocity there.
        launch: (C,) fraction of the step at which the flight starts: 0 for a drop alive at the
            start of the step, its launch moment for a drop emitted during it.
        count: rows in flight; launched: the first row launched during the step.
        origin: (C, 3) m, the straight path extended back to t = 0. end: (C, 3) m, the water's
            positions. begin: (C,) the fraction from which the path holds.
        start: (C, 3) m the drawn vector's origin: the launch position (a blob's drops'
            mass-weighted one; a split child's, its parent's).
        braked: (C,) m/s of speed lost to braking (what sheds deceleration mist): the speed drag
            took in the motion if that braking was harder than the scene's
            ``mist.deceleration_threshold``, plus all the speed lost in contacts with other
            drops (where braking is sudden); summed over the drops a blob merged.
        merged, absorbed, struck: (C,) bool: vanished into a blob, taken by an absorbing
            solid, touched a solid (an impact, not sliding) this step.
        moved: (C,) bool: a contact changed the drop's path this step (it left its flight).
    """

    launch_position: np.ndarray
    launch_velocity: np.ndarray
    launch: np.ndarray
    origin: np.ndarray
    end: np.ndarray
    begin: np.ndarray
    braked: np.ndarray
    merged: np.ndarray
    absorbed: np.ndarray
    struck: np.ndarray
    moved: np.ndarray
    count: int = 0
    launched: int = 0

    @property
    def start(self) -> np.ndarray:
        return self.launch_position

    @classmethod
    def of(cls, water: Particles) -> Paths:
        """Flights starting where the live drops are, from the start of the step."""
        n, capacity = water.count, water.capacity
        paths = cls(
            launch_position=vec.empty_rows(capacity),
            launch_velocity=vec.empty_rows(capacity),
            launch=np.empty(capacity),
            origin=vec.empty_rows(capacity),
            end=water.position,
            begin=np.empty(capacity),
            braked=np.empty(capacity),
            merged=np.zeros(capacity, dtype=bool),
            absorbed=np.zeros(capacity, dtype=bool),
            struck=np.zeros(capacity, dtype=bool),
            moved=np.zeros(capacity, dtype=bool),
            count=n,
            launched=n,
        )
        paths.launch_position[:n] = water.position[:n]
        paths.launch_velocity[:n] = water.velocity[:n]
        paths.launch[:n] = 0.0
        return paths

    def emitted(self, rows: slice, position: np.ndarray, velocity: np.ndarray, moment: np.ndarray) -> None:
        """Flights of new drops ``rows`` launched at ``position``, ``velocity`` (K, 3) at step
        fractions ``moment`` (K,)."""
        self.launch_position[rows] = position
        self.launch_velocity[rows] = velocity
        self.launch[rows] = moment
        self.count = rows.stop

    def duration(self, dt: float) -> np.ndarray:
        """(count,) s of flight inside the step."""
        return (1.0 - self.launch[: self.count]) * dt

    def after_motion(self, water: Particles, braking_threshold: float | None, dt: float) -> None:
        """The chords from each flight's start to the drop's position after the motion; drag
        braking counts where it was harder than ``braking_threshold`` m/s^2 on average (None:
        braking is not counted)."""
        n = self.count
        origin, begin, braked, end = self.origin, self.begin, self.braked, self.end
        origin[:n] = self.launch_position[:n]
        begin[:n] = self.launch[:n]
        late = np.flatnonzero(begin[:n])  # launched during the step: the path extended back to t = 0
        share = (begin[late] / (1.0 - begin[late]))[:, None]
        origin[late] -= share * (end[late] - self.launch_position[late])

        def braking(rows: slice) -> None:
            lost = vec.norm(self.launch_velocity[rows]) - vec.norm(water.velocity[rows])
            braked[rows] = np.where(lost > braking_threshold * (1.0 - begin[rows]) * dt, lost, 0.0)

        if braking_threshold is None:
            braked[:n] = 0.0
        else:
            vec.blockwise(n, braking)

    def at(self, rows: np.ndarray, time: np.ndarray) -> np.ndarray:
        """(K, 3) m: where drops ``rows`` are at step fractions ``time`` (K,)."""
        origin = self.origin[rows]
        return origin + time[:, None] * (self.end[rows] - origin)

    def lines(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Origins, rates (end - origin) and begins of the paths of ``rows``."""
        origin = self.origin[rows]
        return origin, self.end[rows] - origin, self.begin[rows]

    def restart(self, rows: np.ndarray, position: np.ndarray, velocity: np.ndarray, time: np.ndarray, dt: float):
        """Drops ``rows`` continue from ``position`` (K, 3) at fractions ``time`` (K,) with
        ``velocity`` (K, 3) m/s for the rest of the step."""
        self.origin[rows] = position - (time * dt)[:, None] * velocity
        self.end[rows] = position + ((1.0 - time) * dt)[:, None] * velocity
        self.begin[rows] = time

    def restart_to(self, rows: np.ndarray, position: np.ndarray, end: np.ndarray, time: np.ndarray) -> None:
        """Drops ``rows`` continue from ``position`` (K, 3) at fractions ``time`` (K,) on the
        straight path to ``end`` (K, 3) at the step's end."""
        share = np.where(time < 1.0, time / np.where(time < 1.0, 1.0 - time, 1.0), 0.0)[:, None]
        self.origin[rows] = position - share * (end - position)
        self.end[rows] = end
        self.begin[rows] = time

    def stop(self, rows: np.ndarray, position: np.ndarray, time: np.ndarray) -> None:
        """Drops ``rows`` stay at ``position`` (K, 3) from fractions ``time`` (K,) to the step's end."""
        self.origin[rows] = position
        self.end[rows] = position
        self.begin[rows] = time

    def copy_rows(self, source: np.ndarray, target: np.ndarray) -> None:
        """Rows ``target`` (new drops: split children) take the paths of rows ``source``."""
        for array in (self.origin, self.end, self.begin, self.start, self.launch, self.braked, self.struck, self.moved):
            array[target] = array[source]
        self.merged[target] = False
        self.absorbed[target] = False

    def active(self, rows: np.ndarray) -> np.ndarray:
        """(K,) bool: drops that still move and can meet something."""
        return ~self.merged[rows] & ~self.absorbed[rows] & (self.begin[rows] < 1.0)
