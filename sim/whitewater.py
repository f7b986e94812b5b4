"""White water under and on the pools: bubbles the entries trap, rising into foam.

Spray is the water and mist in the air; the pools add the two other kinds of secondary
particles of whitewater solvers, each a particle set with its own capacity:

* **bubbles** are born under the surface where drops enter. A small drop near its terminal
  speed, in the regular-entrainment band of Oguz & Prosperetti (1990),
  41.3 Fr^0.179 < We < 48.3 Fr^0.247 (We = rho V^2 D / sigma, Fr = V^2 / (g D), on the
  diameter D and the normal speed V; drops of 0.9-1.1 mm at terminal speed, the rain of
  Pumphrey & Crum), traps one bubble of about 0.23 mm, which rings near 14.3 kHz (the peak of
  the sound of rain on water, Pumphrey, Crum & Bjorno 1989; Prosperetti, Crum & Pumphrey 1989).
  A splashing entry traps a fraction of its volume as air, in bubbles whose radii follow the
  a^-10/3 spectrum that Deane & Stokes (2002) measured above the Hinze scale in breaking
  waves. Bubbles rise at the terminal speed of a clean bubble in water, the law of
  Jamialahmadi, Branch & Mueller-Steinhagen (1994) (:func:`rise_speed`), and drift with a part
  of the surface flow.
* **foam** is a bubble that reached the surface: it rides the surface flow of the waves,
  spreads by a random walk, and bursts after an exponentially distributed life whose
  half-life is the scene's.
"""

from __future__ import annotations

import math

import numpy as np

from sim import events, waves
from sim.events import BubbleEvents
from sim.splash import Entries
from sim.state import ParticleState, State
from sim.streams import Keyed, purpose

BUBBLES_BORN = events.count("bubbles_born", "air bubbles trapped under pools by entering drops", "splashdown")
BUBBLES_REGULAR = events.count(
    "bubbles_regular", "entries in the regular-entrainment band (one bubble each)", "splashdown"
)
FOAM_BORN = events.count("foam_born", "bubbles that reached a pool's surface and became foam", "splashdown")
FOAM_DECAYED = events.count("foam_decayed", "foam patches that burst at the end of their lives", "splashdown")
OVERFLOW_BUBBLES = events.count("overflow_bubbles", "bubbles the bubble capacity refused", "overflow")
OVERFLOW_FOAM = events.count("overflow_foam", "foam patches the foam capacity refused", "overflow")

#: Oguz & Prosperetti (1990): the regular-entrainment band, We between these laws of Fr.
REGULAR_LOW = (41.3, 0.179)
REGULAR_HIGH = (48.3, 0.247)
#: Deane & Stokes (2002): bubble radii ~ a^SPECTRUM above the Hinze scale.
SPECTRUM = -10.0 / 3.0
#: Air density (kg/m^3) for the bubbles' mass, and dynamic viscosities (Pa s) of water and air.
AIR_DENSITY = 1.2
WATER_VISCOSITY, AIR_VISCOSITY = 1.0e-3, 1.8e-5
#: Keyed draws (see :func:`sim.streams.purpose`).
REGULAR, COUNT, RADIUS, WALK, LIFE = 0, 1, 2, 3, 4
#: Bubbles of one entry are keyed by (entering drop id) * RANKS + their rank.
RANKS = 16384


def rise_speed(radius: np.ndarray, physics, viscosity: float = WATER_VISCOSITY) -> np.ndarray:
    """m/s: the terminal rise speed of clean air bubbles of ``radius`` (m) in water,
    Jamialahmadi, Branch & Mueller-Steinhagen (1994): V = Vs Vw / sqrt(Vs^2 + Vw^2), with d
    the diameter, the Hadamard-Rybczynski speed of a small bubble
    Vs = (rho_l - rho_g) g d^2 / (18 mu_l) (3 mu_l + 3 mu_g) / (2 mu_l + 3 mu_g), and
    Mendelson's wave analogy for large ones, Vw = sqrt(2 sigma / (d (rho_l + rho_g)) + g d / 2).
    About 0.19 m/s at 0.25 mm, 0.35 m/s at 0.5 mm, 0.29 m/s at 1 mm."""
    g = float(np.linalg.norm(physics.gravity))
    rho, sigma = physics.water_density, physics.surface_tension
    d = 2.0 * np.asarray(radius, dtype=float)
    mu, mu_g = viscosity, AIR_VISCOSITY
    small = (rho - AIR_DENSITY) * g * d * d / (18.0 * mu) * (3.0 * mu + 3.0 * mu_g) / (2.0 * mu + 3.0 * mu_g)
    large = np.sqrt(2.0 * sigma / (d * (rho + AIR_DENSITY)) + g * d / 2.0)
    return small * large / np.sqrt(small * small + large * large)


def regular(entries: Entries, physics) -> np.ndarray:
    """(K,) bool: entries in the regular-entrainment band of Oguz & Prosperetti (1990)."""
    g = float(np.linalg.norm(physics.gravity))
    diameter = 2.0 * entries.radius
    speed = entries.normal_speed()
    if not g > 0:  # no gravity, no terminal speed: the band (in Fr = U^2 / g D) does not exist
        return np.zeros(len(speed), dtype=bool)
    weber = physics.water_density * speed * speed * diameter / physics.surface_tension
    froude = speed * speed / (g * diameter)
    low = REGULAR_LOW[0] * froude ** REGULAR_LOW[1]
    high = REGULAR_HIGH[0] * froude ** REGULAR_HIGH[1]
    return (weber > low) & (weber < high)


def mean_bubble_volume(low: float, high: float) -> float:
    """m^3: the mean volume (4/3) pi <a^3> of radii distributed as a^SPECTRUM on [low, high]."""
    p = SPECTRUM
    norm = (high ** (p + 1) - low ** (p + 1)) / (p + 1)
    third = (high ** (p + 4) - low ** (p + 4)) / (p + 4)
    return 4.0 / 3.0 * math.pi * third / norm


def spectrum_radii(u: np.ndarray, low: float, high: float) -> np.ndarray:
    """Radii of the a^SPECTRUM distribution on [low, high] at quantiles ``u`` in [0, 1)."""
    q = SPECTRUM + 1
    return (low**q + u * (high**q - low**q)) ** (1.0 / q)


def entrain(
    model, state: State, entries: Entries, splashing: np.ndarray, dt: float, *, rng: Keyed
) -> tuple[BubbleEvents, dict[str, int]]:
    """Trap the entries' bubbles, in place on ``state.bubbles``: one per regular entry, and
    a Poisson count carrying ``entrainment`` of the volume of each ``splashing`` (K,) bool
    entry. The capacity takes the bubbles of the lowest entering ids first."""
    spec = model.bubbles
    counts = {BUBBLES_BORN: 0, BUBBLES_REGULAR: 0, OVERFLOW_BUBBLES: 0}
    if not spec.enabled or len(entries) == 0:
        return BubbleEvents.empty(), counts
    step = state.step_index
    ids = entries.particle_id
    is_regular = regular(entries, model.physics) & ~splashing
    counts[BUBBLES_REGULAR] = int(np.count_nonzero(is_regular))
    number = is_regular.astype(np.int64)
    low, high = spec.min_radius, max(spec.max_radius, spec.min_radius * (1 + 1e-9))
    if spec.entrainment > 0 and splashing.any():
        air = spec.entrainment * (4.0 / 3.0) * np.pi * entries.radius[splashing] ** 3
        mean = air / mean_bubble_volume(low, high)
        number[splashing] = rng.poisson(step, ids[splashing], purpose(COUNT), mean, spec.max_per_entry)
    total = int(number.sum())
    bubbles = state.bubbles
    room = bubbles.capacity - bubbles.count
    if total > room:  # entries are by id: the lowest ids first
        ends = np.cumsum(number)
        number = np.clip(room - (ends - number), 0, number)
    counts[OVERFLOW_BUBBLES] = total - int(number.sum())
    k = int(number.sum())
    counts[BUBBLES_BORN] = k
    if k == 0:
        return BubbleEvents.empty(), counts
    entry = np.repeat(np.arange(len(entries)), number)
    rank = np.arange(k) - np.repeat(np.cumsum(number) - number, number)
    keys = ids[entry] * RANKS + rank
    u = rng.uniform(step, keys, purpose(RADIUS), 1)[:, 0]
    radius = spectrum_radii(u, low, high)
    reg = is_regular[entry]
    if reg.any():
        z = rng.normal(step, keys[reg], purpose(REGULAR), 1)[:, 0]
        radius[reg] = spec.regular_radius * np.exp(spec.regular_spread * z)
    normal = entries.normal[entry]
    surface = entries.position[entry] - entries.radius[entry][:, None] * normal
    depth = spec.birth_depth * 2.0 * entries.radius[entry] + radius
    position = surface.copy()
    position[:, 2] -= depth
    rows = slice(bubbles.count, bubbles.count + k)
    bubbles.position[rows] = position
    bubbles.velocity[rows] = 0.0
    bubbles.velocity[rows, 2] = rise_speed(radius, model.physics)
    bubbles.displacement[rows] = 0.0
    bubbles.radius[rows] = radius
    bubbles.mass[rows] = AIR_DENSITY * (4.0 / 3.0) * np.pi * radius**3
    bubbles.age[rows] = 0.0
    bubbles.state[rows] = ParticleState.BUBBLE
    bubbles.id[rows] = state.take_ids(k)
    bubbles.parent_id[rows] = ids[entry]
    bubbles.pool[rows] = entries.pool[entry]
    bubbles.count += k
    time = state.time + entries.moment[entry] * dt
    return BubbleEvents(bubbles.id[rows].copy(), time, position, radius), counts


def rise(model, state: State, standing: tuple, flows: tuple, dt: float, *, rng: Keyed) -> dict[str, int]:
    """Move the bubbles up at their rise speed and with ``carry`` of the surface flow, and
    the foam with the flow and its random walk, over ``dt``, in place; bubbles at the surface
    become foam, foam at the end of its life bursts. ``standing``: the pools' surfaces this
    step (:class:`sim.solids.pool.Standing`), ``flows``: their surface flows (u, v)."""
    counts = {FOAM_BORN: 0, FOAM_DECAYED: 0, OVERFLOW_FOAM: 0}
    bubbles, foam = state.bubbles, state.foam
    n = bubbles.count
    surfaced = np.zeros(n, dtype=bool)
    if n:
        carry = model.bubbles.carry
        pool = bubbles.pool[:n]
        speed = rise_speed(bubbles.radius[:n], model.physics)
        velocity = np.zeros((n, 3))
        velocity[:, 2] = speed
        top = np.empty(n)
        for k, stand in enumerate(standing):
            mine = pool == k
            if not mine.any():
                continue
            x, y = bubbles.position[:n][mine, 0], bubbles.position[:n][mine, 1]
            u, v = flows[k]
            velocity[mine, 0] = carry * waves.sample(stand.basin, u, x, y)
            velocity[mine, 1] = carry * waves.sample(stand.basin, v, x, y)
        moved = bubbles.position[:n] + velocity * dt
        for k, stand in enumerate(standing):
            mine = pool == k
            if mine.any():
                top[mine] = stand.basin.level + waves.sample(stand.basin, stand.eta, moved[mine, 0], moved[mine, 1])
        bubbles.displacement[:n] = moved - bubbles.position[:n]
        bubbles.position[:n] = moved
        bubbles.velocity[:n] = velocity
        bubbles.age[:n] += dt
        surfaced = moved[:, 2] + bubbles.radius[:n] >= top
    # Foam: ride the flow, walk, stay over the water, burst.
    m = foam.count
    if m:
        pool = foam.pool[:m]
        # Uniform steps of the walk's variance, spread^2 dt per axis: over the many steps of a
        # patch's life the walk is Gaussian (central limit), at a third of a normal draw's cost.
        uniform = rng.uniform(state.step_index, foam.id[:m], purpose(WALK), 2)
        walk = model.foam.spread * math.sqrt(3.0 * dt) * (2.0 * uniform - 1.0)
        start = foam.position[:m].copy()
        moved = start.copy()
        for k, stand in enumerate(standing):
            mine = np.flatnonzero(pool == k)
            if len(mine) == 0:
                continue
            basin = stand.basin
            u, v = flows[k]
            x, y = start[mine, 0], start[mine, 1]
            nx = x + waves.sample(basin, u, x, y) * dt + walk[mine, 0]
            ny = y + waves.sample(basin, v, x, y) * dt + walk[mine, 1]
            off = ~waves.covers(basin, nx, ny)  # foam stays over the water: a step off is not taken
            nx, ny = np.where(off, x, nx), np.where(off, y, ny)
            moved[mine, 0], moved[mine, 1] = nx, ny
            moved[mine, 2] = basin.level + waves.sample(basin, stand.eta, nx, ny)
        foam.displacement[:m] = moved - start
        foam.velocity[:m] = foam.displacement[:m] / dt
        foam.position[:m] = moved
        foam.age[:m] += dt
        burst = foam.age[:m] >= foam.lifetime[:m]
        counts[FOAM_DECAYED] = int(np.count_nonzero(burst))
        foam.remove(burst)
    # Bubbles at the surface become foam (by id: the capacity takes the lowest first).
    rows = np.flatnonzero(surfaced)
    if len(rows):
        rows = rows[np.argsort(bubbles.id[:n][rows], kind="stable")]
        room = foam.capacity - foam.count if model.foam.enabled else 0
        taken = rows[:room]
        counts[OVERFLOW_FOAM] = len(rows) - len(taken) if model.foam.enabled else 0
        counts[FOAM_BORN] = len(taken)
        k = len(taken)
        if k:
            at = slice(foam.count, foam.count + k)
            position = bubbles.position[taken]
            for p, stand in enumerate(standing):  # onto the surface
                mine = bubbles.pool[taken] == p
                if mine.any():
                    x, y = position[mine, 0], position[mine, 1]
                    position[mine, 2] = stand.basin.level + waves.sample(stand.basin, stand.eta, x, y)
            foam.position[at] = position
            foam.velocity[at] = 0.0
            foam.displacement[at] = 0.0
            foam.radius[at] = bubbles.radius[taken]
            foam.mass[at] = bubbles.mass[taken]
            foam.age[at] = 0.0
            foam.state[at] = ParticleState.FOAM
            foam.id[at] = bubbles.id[taken]  # the bubble's id: foam is the same air
            foam.parent_id[at] = bubbles.parent_id[taken]
            foam.pool[at] = bubbles.pool[taken]
            u = rng.uniform(state.step_index, bubbles.id[taken], purpose(LIFE), 1)[:, 0]
            foam.lifetime[at] = -model.foam.half_life / math.log(2.0) * np.log1p(-u)
            foam.count += k
        bubbles.remove(surfaced)
    return counts


events.level("bubble_count", "bubbles alive under the pools", "particles", "", lambda s: int(s.bubbles.count))
events.level("foam_count", "foam patches alive on the pools", "particles", "", lambda s: int(s.foam.count))
