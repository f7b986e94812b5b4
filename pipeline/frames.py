"""Recorded frames: which steps the particle streams record, and which particles they show.

The simulation steps at ``dt``; a viewer needs far fewer pictures than that. Water is
recorded at ``recording.fps`` frames per second of simulated time and mist, which drifts at
wind speed and usually outnumbers the water, at ``recording.mist_fps`` (events, statistics
and sound stay per step); optionally only a subset of the particles: every ``stride``-th particle id, a
random ``fraction`` of the ids, or those inside a region. The subset follows particle ids, so
a particle that is shown stays shown for its whole life, and choosing it never touches the
simulation's random numbers.

Water is drawn as arrows, as Howes & Forrest draw it: from where a drop was to where it is,
over the step (``arrows = "step"``, the paper's picture) or since the previous frame
(``arrows = "frame"``, streaks that join up at a low frame rate).

A scene with pools also records, on each water frame, the foam and the bubbles (the same subset
rule, by id) and each pool's surface (:class:`PoolGrid`: the heights at the cell centres and the
foam per cell, every live foam patch counted), computed once per frame for every sink
(:meth:`Drawing.surfaces`).
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass, field

import numpy as np

import sim
from pipeline.scenes import ArrowSpan, RecordingSpec

#: Bytes per recorded particle, by file and class: what the sinks write for each (see
#: pipeline.sinks.rerun and pipeline.sinks.mcap), before compression.
BYTES_PER_PARTICLE = {
    "rrd": {"water": 28, "mist": 16, "foam": 16, "bubbles": 16},
    "mcap": {"water": 33, "mist": 16, "foam": 16, "bubbles": 16},
}


def frame_steps(step_count: int, dt: float, fps: float) -> np.ndarray:
    """(step_count,) bool: step k (ending at (k + 1) dt) is a frame when it is the first step to
    reach a new frame time n / fps; the first and the last step are always frames. At
    fps >= 1 / dt every step is one."""
    if step_count == 0:
        return np.zeros(0, dtype=bool)
    slot = np.floor((np.arange(1, step_count + 1) * dt) * fps * (1 + 1e-12)).astype(np.int64)
    frames = np.ones(step_count, dtype=bool)
    frames[1:] = slot[1:] > slot[:-1]
    frames[-1] = True
    return frames


def unit_hash(ids: np.ndarray) -> np.ndarray:
    """A fixed pseudo-random number in [0, 1) per particle id (SplitMix64's finaliser, Steele,
    Lea & Flood 2014): the same id always gets the same number."""
    with np.errstate(over="ignore"):
        z = ids.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * 2.0**-53


def subset(particles: sim.Particles, spec: RecordingSpec) -> np.ndarray:
    """Rows of the live particles the recording shows (all of them unless the spec narrows it)."""
    n = particles.count
    keep = np.ones(n, dtype=bool)
    ids = particles.id[:n]
    if spec.stride > 1:
        keep &= ids % spec.stride == 0
    if spec.fraction < 1.0:
        keep &= unit_hash(ids) < spec.fraction
    low, high = np.asarray(spec.region_min), np.asarray(spec.region_max)
    if np.isfinite(low).any() or np.isfinite(high).any():
        position = particles.position[:n]
        keep &= np.all((position >= low) & (position <= high), axis=1)
    return np.flatnonzero(keep)


@dataclass(frozen=True)
class Drawn:
    """The shown particles of one class in one frame, as row-major float32 arrays the sinks
    hand to their writers without another copy.

    Attributes:
        position: (n, 3) m at the end of the step.
        arrow: (n, 3) m, the drawn vector ending at ``position`` (water only; mist: (0, 3)).
        velocity: (n, 3) m/s.
        radius: (n,) m.
        state: (n,) uint8 :class:`sim.ParticleState`.
        id: (n,) int64 particle ids (unique over the run).
    """

    position: np.ndarray
    arrow: np.ndarray
    velocity: np.ndarray
    radius: np.ndarray
    state: np.ndarray
    id: np.ndarray

    def __len__(self) -> int:
        return len(self.position)


@dataclass(frozen=True)
class PoolGrid:
    """One pool's surface in one frame, on its grid of ``shape`` (ny, nx) cells of ``cell`` m
    from ``origin`` (2,) m (see :class:`sim.waves.Basin`).

    Attributes:
        name: the pool's solid name; level: m, z of its still surface.
        heights: (ny, nx) float32 m, the elevation above ``level`` at the cell centres.
        foam: (ny, nx) float32, live foam patches per cell (a 2D histogram of their x, y).
        inside: (ny, nx) bool, the cells of the pool's region.
        cells: (n,) int64 row-major indices of the inside cells: the surface's vertices.
        vertices: (n, 3) float32 m, the inside cells' centres at z = level + heights.
        triangles: (T, 3) uint32 into ``vertices``, counter-clockwise seen from above: two per
            square of four neighbouring inside centres, one where only three are inside.
    """

    name: str
    level: float
    origin: np.ndarray
    cell: float
    heights: np.ndarray
    foam: np.ndarray
    inside: np.ndarray
    cells: np.ndarray
    vertices: np.ndarray
    triangles: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        ny, nx = self.heights.shape
        return ny, nx

    @property
    def vertex_foam(self) -> np.ndarray:
        """(n,) float32 foam patches per cell at each vertex."""
        return self.foam.ravel()[self.cells]


@functools.lru_cache(maxsize=16)
def _triangulation(shape: tuple[int, int], inside: bytes) -> tuple[np.ndarray, np.ndarray]:
    mask = np.frombuffer(inside, dtype=bool).reshape(shape)
    return surface_triangles(mask)


def surface_triangles(inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cells (n,) int64, triangles (T, 3) uint32) of the surface over the ``inside`` (ny, nx)
    cells: its vertices are the inside cells' centres (row-major), and each square of four
    neighbouring centres gives two triangles if all four are inside, one if three are."""
    ny, nx = inside.shape
    cells = np.flatnonzero(inside.ravel())
    vertex = np.full(ny * nx, -1, dtype=np.int64)
    vertex[cells] = np.arange(len(cells))
    grid = vertex.reshape(ny, nx)
    # The corners of each square, counter-clockwise from above: a (j, i), b (j, i+1), c (j+1, i+1), d (j+1, i).
    a, b, c, d = (grid[:-1, :-1].ravel(), grid[:-1, 1:].ravel(), grid[1:, 1:].ravel(), grid[1:, :-1].ravel())
    has = [corner >= 0 for corner in (a, b, c, d)]
    full = has[0] & has[1] & has[2] & has[3]
    count = sum(h.astype(np.int8) for h in has)
    parts = [np.column_stack([a, b, c])[full], np.column_stack([a, c, d])[full]]
    for missing, kept in ((0, (b, c, d)), (1, (a, c, d)), (2, (a, b, d)), (3, (a, b, c))):
        chosen = (count == 3) & ~has[missing]
        parts.append(np.column_stack(kept)[chosen])
    return cells, np.concatenate(parts).astype(np.uint32)


@dataclass(frozen=True)
class Drawing:
    """What one recorded frame shows: ``water`` and ``mist`` (None for a class not recorded at
    this step); in a scene with pools, on water frames, ``foam`` and ``bubbles`` and the pools'
    surfaces (:meth:`surfaces`; None and none elsewhere)."""

    water: Drawn | None
    mist: Drawn | None
    foam: Drawn | None = None
    bubbles: Drawn | None = None
    #: The pools' modal heights (copies) at this step, by pool; and every live foam patch's
    #: (x, y) (n, 2) and pool (n,), for the foam per cell.
    pool_modes: tuple[np.ndarray, ...] = ()
    foam_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    foam_pool: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    #: s, the frame's time (a pool whose level follows a curve is drawn at its level then).
    time: float = 0.0
    _cache: dict = field(default_factory=dict, compare=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, compare=False, repr=False)

    def surfaces(self, basins: tuple) -> tuple[PoolGrid, ...]:
        """Each pool's :class:`PoolGrid` at this frame (``basins``: the model's
        :class:`sim.waves.Basin` s, ``model.solids.pools``); computed once, whichever sink asks
        first (from any thread), and shared. Empty if the frame records no pools."""
        if not self.pool_modes:
            return ()
        with self._lock:
            if "surfaces" not in self._cache:
                self._cache["surfaces"] = tuple(
                    self._grid(k, basin, modes) for k, (basin, modes) in enumerate(zip(basins, self.pool_modes))
                )
            return self._cache["surfaces"]

    def _grid(self, k: int, basin, modes: np.ndarray) -> PoolGrid:
        from scipy import fft

        ny, nx = basin.shape
        heights = fft.idctn(modes, type=2, norm="ortho").astype(np.float32)  # as sim.waves.heights
        mine = self.foam_xy[self.foam_pool == k]
        low = np.asarray(basin.origin, dtype=float)
        high = low + basin.cell * np.array([nx, ny], dtype=float)
        foam, _, _ = np.histogram2d(mine[:, 1], mine[:, 0], bins=(ny, nx), range=((low[1], high[1]), (low[0], high[0])))
        inside = np.asarray(basin.inside, dtype=bool)
        cells, triangles = _triangulation((ny, nx), np.ascontiguousarray(inside).tobytes())
        xs, ys = basin.centres()
        row, column = np.divmod(cells, nx)
        level = basin.level + basin.rise(self.time)
        vertices = np.column_stack([xs[column], ys[row], level + heights.ravel()[cells].astype(np.float64)])
        vertices = vertices.astype(np.float32)
        return PoolGrid(
            name=basin.name,
            level=float(level),
            origin=low,
            cell=float(basin.cell),
            heights=heights,
            foam=foam.astype(np.float32),
            inside=inside,
            cells=cells,
            vertices=vertices,
            triangles=triangles,
        )


class Framer:
    """Decides, step by step, whether the particles are recorded and draws the chosen subset.

    ``arrows = "frame"`` keeps the previous frame's positions by particle id, so each arrow runs
    from where the drop was at the previous frame (a drop born since then gets its step's
    displacement).
    """

    def __init__(self, spec: RecordingSpec, step_count: int, dt: float):
        self.spec = spec
        self.water_frames = frame_steps(step_count, dt, spec.fps)
        self.mist_frames = frame_steps(step_count, dt, spec.mist_fps)
        self.previous: tuple[np.ndarray, np.ndarray] | None = None  # (sorted ids, positions)

    def draw(self, index: int, state: sim.State) -> Drawing | None:
        """The drawing of step ``index`` (``state`` is the state at its end), or None if
        neither class is recorded at this step."""
        water, mist = self.water_frames[index], self.mist_frames[index]
        if not (water or mist):
            return None
        drawn_water = self._drawn(state.water, arrows=True) if water else None
        drawn_mist = self._drawn(state.mist, arrows=False) if mist else None
        if not (water and state.pools):
            return Drawing(drawn_water, drawn_mist)
        foam = state.foam
        return Drawing(
            drawn_water,
            drawn_mist,
            foam=self._drawn(foam, arrows=False),
            bubbles=self._drawn(state.bubbles, arrows=False),
            pool_modes=tuple(surface.height.copy() for surface in state.pools),
            foam_xy=np.array(foam.position[: foam.count, :2], dtype=np.float64),
            foam_pool=np.array(foam.pool[: foam.count], dtype=np.int32),
            time=state.time,
        )

    def _drawn(self, particles: sim.Particles, *, arrows: bool) -> Drawn:
        rows = subset(particles, self.spec)
        position = np.ascontiguousarray(particles.position[rows], dtype=np.float32)
        radius = particles.radius[rows].astype(np.float32)
        state = particles.state[rows]
        ids = particles.id[rows]
        velocity = np.ascontiguousarray(particles.velocity[rows], dtype=np.float32)
        arrow = np.zeros((0, 3), dtype=np.float32)  # mist has none
        if arrows:
            arrow = np.ascontiguousarray(particles.displacement[rows], dtype=np.float32)
            if self.spec.arrows is ArrowSpan.FRAME:
                arrow = self._since_previous(ids, particles.position[rows], arrow)
        return Drawn(position, arrow, velocity, radius, state, ids)

    def _since_previous(self, ids: np.ndarray, position: np.ndarray, step_arrow: np.ndarray) -> np.ndarray:
        arrow = step_arrow
        if self.previous is not None and len(self.previous[0]):
            known_ids, known_position = self.previous
            at = np.minimum(np.searchsorted(known_ids, ids), len(known_ids) - 1)
            seen = known_ids[at] == ids
            arrow = step_arrow.copy()
            arrow[seen] = (position[seen] - known_position[at[seen]]).astype(np.float32)
        order = np.argsort(ids, kind="stable")
        self.previous = (ids[order], position[order])
        return arrow


def largest_recording(spec: RecordingSpec, scene: sim.SceneSpec, sinks: tuple[str, ...] = ("rerun", "mcap")) -> int:
    """Bytes the particle streams of a run can reach at most: every frame full to capacity
    (``max_particles`` drops, ``mist.max_particles`` puffs, and the foam and bubble capacities
    of a scene with pools), thinned by the subset's stride and
    fraction (a region cannot be judged in advance). Events, statistics and sound add little."""
    files = [name for name, sink in (("rrd", "rerun"), ("mcap", "mcap")) if sink in sinks]
    thinning = spec.fraction / spec.stride
    water = int(frame_steps(scene.step_count, scene.dt, spec.fps).sum()) * scene.max_particles
    mist = int(frame_steps(scene.step_count, scene.dt, spec.mist_fps).sum()) * scene.mist.max_particles
    if not scene.mist.enabled:
        mist = 0
    # Foam and bubbles (scenes with pools) come with the water frames; the pools' surfaces, a
    # few bytes per cell a frame, are not counted.
    water_frames = int(frame_steps(scene.step_count, scene.dt, spec.fps).sum())
    foam, bubbles = water_frames * scene.foam_capacity, water_frames * scene.bubble_capacity
    per_file = [
        water * BYTES_PER_PARTICLE[f]["water"]
        + mist * BYTES_PER_PARTICLE[f]["mist"]
        + foam * BYTES_PER_PARTICLE[f]["foam"]
        + bubbles * BYTES_PER_PARTICLE[f]["bubbles"]
        for f in files
    ]
    return int(sum(per_file) * thinning)
