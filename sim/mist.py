"""Mist: the motion of the light puffs, their swelling and their holding at solids.

Mist "is very light, falls slower, is very susceptible to the water body and to wind, may rise
as well as fall, expands and contracts, and is less predictable" (Howes & Forrest). A puff is a
droplet of tens of microns in drag-dominated motion (it relaxes to the air in ~1 ms), so it
goes where the air goes: the full wind (mist is not shielded), the air dragged along by the
water around it, turbulent air, gravity and a buoyant updraft. The turbulent air is an
Ornstein-Uhlenbeck velocity u per puff, du = -u dt / T + sigma sqrt(2 / T) dW with correlation
time T = ``turbulence_time``: its spread sigma does not depend on the step, and a puff riding it
random-walks by sqrt(2 sigma^2 T t) = ``turbulence`` sqrt(t) per axis for t >> T.
"""

from __future__ import annotations

import math

import numpy as np

from sim import drag, vec, wind
from sim.jit import F2, I1, float64, kernel, void
from sim.model import Model
from sim.motion import integrate
from sim.solids import CONTACT_GAP, first_hits
from sim.spec import MistSpec
from sim.state import Mist, Particles
from sim.streams import Keyed, purpose


def turbulence_speed(spec: MistSpec) -> float:
    """m/s per axis: the stationary spread sigma of the turbulent air, turbulence / sqrt(2 T)."""
    return spec.turbulence / np.sqrt(2.0 * spec.turbulence_time)


def advance_turbulence(spec: MistSpec, turbulence: np.ndarray, dt: float, noise: np.ndarray) -> None:
    """The exact Ornstein-Uhlenbeck update of the turbulent air velocities (N, 3), in place:
    u <- u e^(-dt/T) + sigma sqrt(1 - e^(-2 dt/T)) xi, xi the standard normal ``noise`` (N, 3)."""
    decay = np.exp(-dt / spec.turbulence_time)
    turbulence *= decay
    turbulence += (turbulence_speed(spec) * np.sqrt(-np.expm1(-2.0 * dt / spec.turbulence_time))) * noise


#: Puffs from which the mist moves on a second thread beside the water's contacts, if the run
#: has one: with fewer, its short numpy calls would only trade the GIL with the contacts'
#: (:func:`sim.stepping.step`). It changes no result.
BESIDE_PUFFS = 8_000

#: What the mist's motion draws, keyed by puff and step (see :func:`sim.streams.purpose`).
TURBULENCE = 0


def move(
    model: Model,
    puffs: Mist,
    water_position: np.ndarray,
    water_velocity: np.ndarray,
    time: float,
    dt: float,
    step: int,
    *,
    rng: Keyed,
) -> None:
    """Move the live mist over step ``step``, in place; puffs reaching a solid stay at its surface.

    The air a puff feels: every wind at full strength, plus ``entrainment`` times the mean
    velocity of the water in its grid cell ``entrainment_radius`` wide (fast water drags air
    along; the water at ``water_position`` with ``water_velocity``, (N, 3) each, as the motion
    left it), plus its turbulent air velocity (its random kicks drawn for each puff). Body
    force: gravity plus ``buoyancy`` up.
    """
    spec = model.mist
    n = puffs.count
    if n == 0:
        return
    position, velocity = puffs.live("position"), puffs.live("velocity")
    air = wind.air_velocity(model.winds, position, time, shielded=False)
    if spec.entrainment > 0 and len(water_position):
        air = air + spec.entrainment * cell_mean(position, water_position, water_velocity, spec.entrainment_radius)
    if spec.turbulence > 0:
        turbulence = puffs.live("turbulence")
        advance_turbulence(spec, turbulence, dt, rng.normal(step, puffs.live("id"), purpose(TURBULENCE), 3))
        air = air + turbulence
    rate = drag.drag_rate(puffs.live("radius"), puffs.live("mass"), velocity - air, model.physics)
    acceleration = model.gravity + np.array([0.0, 0.0, spec.buoyancy])
    new_position, new_velocity = integrate(position, velocity, air, rate, acceleration, dt)
    puffs.displacement[:n] = new_position - position
    puffs.position[:n] = new_position
    puffs.velocity[:n] = new_velocity
    puffs.age[:n] += dt
    hold_at_solids(model, puffs)


def hold_at_solids(model: Model, puffs: Particles) -> None:
    """Stop mist whose last move touched a solid at the contact, keeping only the part of its
    velocity along the surface (mist drifts over rocks and pools rather than into them)."""
    n = puffs.count
    if n == 0 or model.solids.count == 0:
        return
    end = puffs.position[:n]
    start = end - puffs.displacement[:n]
    hits = first_hits(model.solids, start, end - start, puffs.radius[:n])
    rows = hits.rows
    if len(rows) == 0:
        return
    normal = hits.normal
    resting = hits.contact + CONTACT_GAP * normal
    velocity = puffs.velocity[rows]
    puffs.velocity[rows] = velocity - np.minimum(vec.dot(velocity, normal), 0.0)[:, None] * normal
    puffs.position[rows] = resting
    puffs.displacement[rows] = resting - start[rows]


def swell(model: Model, puffs: Mist) -> None:
    """Puff radii r0 (1 + swell sin(pi age / lifetime)), r0 from each puff's mass (in place)."""
    life = np.clip(puffs.live("age") / puffs.live("lifetime"), 0.0, 1.0)
    puffs.radius[: puffs.count] = model.water_radius(puffs.live("mass")) * (
        1.0 + model.mist.swell * np.sin(np.pi * life)
    )


def fixed_point_scale(values: np.ndarray) -> float:
    """A power of two by which every one of ``values`` (N, K), rounded to an integer, can be
    summed over all N in int64 without overflow: sums of such integers are exact, so a mean
    does not depend on the order its terms are added in (the water's rows are in any order),
    and each term is rounded by at most 1 / (2 scale)."""
    largest = float(np.max(np.abs(values))) if values.size else 0.0
    if not largest > 0:
        return 1.0
    _, exponent = math.frexp(len(values) * largest)  # N max|v| < 2^exponent
    return math.ldexp(1.0, min(62 - exponent, 1000))


def cell_mean(query: np.ndarray, points: np.ndarray, values: np.ndarray, size: float) -> np.ndarray:
    """Mean of ``values`` (N, 3) over the ``points`` (N, 3) sharing each query point's cell of a
    grid ``size`` (m) wide (cell boundaries at multiples of ``size``); zero where a query's cell
    holds no point. (Q, 3). The sums are exact (:func:`fixed_point_scale`), so the means do
    not depend on the order of the points.

    Points are looked up in a table over the cells of the queries' bounding box (O(N); only
    the points inside it when they are few); a box of more than a few million cells falls
    back to a sorted search.
    """
    if len(points) == 0 or len(query) == 0:
        return np.zeros((len(query), values.shape[1]))
    scale = fixed_point_scale(values)
    origin = np.floor(vec.column_min(query) / size)
    shape = (np.floor(vec.column_max(query) / size) - origin + 1).astype(np.int64)
    if values.shape[1] == 3 and float(np.prod(shape.astype(float))) <= max(8 * len(points), 1 << 22):
        mean = np.empty((len(query), 3))
        cell_means(query, points, values, size, scale, origin.astype(np.int64), shape, mean)
        return mean
    low, high = origin * size, (origin + shape) * size
    inside = ~vec.outside_box(points, low, high)
    if np.count_nonzero(inside) < len(points) // 4:  # else gathering them costs more than it saves
        near = np.flatnonzero(inside)
        points, values = points[near], values[near]

    def cells(p: np.ndarray) -> np.ndarray:
        """(len(p),) linear cell numbers inside the box; -1 for points on its faces that
        rounding puts in a cell beyond it."""
        linear = np.zeros(len(p), dtype=np.int64)
        inside = np.ones(len(p), dtype=bool)
        for k in range(3):
            c = np.floor(p[:, k] / size).astype(np.int64) - int(origin[k])
            inside &= (c >= 0) & (c < shape[k])
            linear *= shape[k]
            linear += c
        return np.where(inside, linear, -1)

    query_cells, point_cells = cells(query), cells(points)
    occupied, query_slot = np.unique(query_cells, return_inverse=True)
    total = int(shape[0]) * int(shape[1]) * int(shape[2])
    spare = len(occupied)  # the slot of points in no query's cell, dropped below
    if total <= max(8 * len(points), 1 << 22):
        table = np.full(total + 1, spare, dtype=np.int64)  # the last entry serves -1
        table[occupied] = np.arange(len(occupied))
        slot = table[point_cells]
    else:
        slot = np.minimum(np.searchsorted(occupied, point_cells), spare - 1)
        slot[occupied[slot] != point_cells] = spare
    counts = np.bincount(slot, minlength=spare + 1)[:spare]
    sums = np.zeros((spare + 1, values.shape[1]), dtype=np.int64)
    np.add.at(sums, slot, np.floor(values * scale + 0.5).astype(np.int64))
    query_slot = query_slot.ravel()
    return (sums[query_slot] / scale) / np.maximum(counts[query_slot], 1)[:, None]


@kernel(void(F2, F2, F2, float64, float64, I1, I1, F2))
def cell_means(query, points, values, size, scale, origin, shape, out) -> None:
    """``out[q]`` = the mean of ``values`` (N, 3) over the ``points`` (N, 3) in query q's cell of
    a grid ``size`` m wide, zero if none: cells numbered over the box of ``shape`` (3,) cells
    from cell ``origin`` (3,), which holds every query; points beyond it are skipped. The sums
    are of the values times ``scale`` rounded to integers (:func:`fixed_point_scale`): exact,
    in any order."""
    table = np.full(shape[0] * shape[1] * shape[2], -1, dtype=np.int64)
    slot = np.empty(len(query), dtype=np.int64)
    slots = 0
    for q in range(len(query)):
        linear = 0
        for k in range(3):
            linear = linear * shape[k] + (math.floor(query[q, k] / size) - origin[k])
        if table[linear] < 0:
            table[linear] = slots
            slots += 1
        slot[q] = table[linear]
    counts = np.zeros(slots)
    sums = np.zeros((slots, 3), dtype=np.int64)
    for i in range(len(points)):
        linear = 0
        for k in range(3):
            c = math.floor(points[i, k] / size) - origin[k]
            if c < 0 or c >= shape[k]:
                linear = -1
                break
            linear = linear * shape[k] + c
        if linear < 0 or table[linear] < 0:
            continue
        s = table[linear]
        counts[s] += 1.0
        for k in range(3):
            sums[s, k] += np.int64(math.floor(values[i, k] * scale + 0.5))
    for q in range(len(query)):
        s = slot[q]
        for k in range(3):
            out[q, k] = (sums[s, k] / scale) / max(counts[s], 1.0)
