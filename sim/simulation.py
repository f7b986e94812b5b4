"""The driver of a run: the state, the search cache carried beside it, and how steps are run.

:func:`sim.step` is physics only. What makes a run of many steps fast, without changing what
it computes, is here: the rows re-sorted along a space-filling curve every few steps (so
neighbours sit near each other in memory), the state advanced in place when nobody keeps the
old one, the threads and policy of the pair search, and the kernels compiled before the first
step. Results are identical for any sort interval, thread count, search policy and donation.
"""

from __future__ import annotations

import numpy as np

from sim import jit, vec
from sim.model import Model
from sim.search import DEFAULT, Neighbors, SearchPolicy
from sim.state import Particles, State
from sim.stepping import StepResult, step
from sim.streams import Streams

#: Steps between spatial re-sorts of the water rows (keeps neighbour searches cache-friendly).
SORT_INTERVAL = 16
#: Bits per axis of the Morton code used to sort particles spatially.
MORTON_BITS = 10


class Simulation:
    """Steps ``model`` from ``state`` with the random ``streams`` of a run (a generator is
    split into new streams every step, see :meth:`Streams.of`).

    ``threads`` and ``policy`` shape the pair search's work; ``sort_interval`` the steps
    between re-sorts of the water rows (0: never); ``donate`` advances the state in place (a
    caller that keeps no earlier state, such as a run's loop) rather than a copy of it.
    ``compile`` loads or compiles every kernel now rather than at its first call.
    """

    def __init__(
        self,
        model: Model,
        state: State,
        streams: Streams | np.random.Generator,
        *,
        threads: int = 1,
        policy: SearchPolicy = DEFAULT,
        sort_interval: int = SORT_INTERVAL,
        donate: bool = True,
        compile: bool = True,
    ) -> None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.model, self.state, self.streams = model, state, streams
        self.neighbors = Neighbors(policy, threads)
        self.sort_interval, self.donate = sort_interval, donate
        if compile:
            jit.compile_all()

    @classmethod
    def of(cls, spec, seed: int | None = None, **options) -> Simulation:
        """A simulation of the scene ``spec`` (a :class:`sim.SceneSpec`) from its empty start,
        with the streams of ``seed`` (default: the scene's)."""
        from sim.model import build

        streams = Streams.from_seed(spec.seed if seed is None else seed)
        model, state = build(spec, rng=streams)
        return cls(model, state, streams, **options)

    def step(self, dt: float | None = None) -> StepResult:
        """Advance one step of ``dt`` s (default: the scene's)."""
        state = self.state
        sort = self.sort_interval > 0 and state.step_index % self.sort_interval == 0
        order = morton_order(state.water.live("position")) if sort else None
        if not self.donate:
            state = state.copy(water=state.water.copy(order))
        elif order is not None:
            state.water.reorder(order)
        result = step(
            self.model, state, self.model.spec.dt if dt is None else dt, rng=self.streams, neighbors=self.neighbors
        )
        self.state, self.neighbors = result.state, result.neighbors
        return result

    def run(self, steps: int) -> list[StepResult]:
        """``steps`` steps' results (their states are the one advancing state unless the
        simulation copies)."""
        return [self.step() for _ in range(steps)]


def _spread_bits(values: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 10 bits (for a 3D Morton code)."""
    x = values.astype(np.uint64) & np.uint64(0x3FF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x030000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x0300F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x030C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x09249249)
    return x


def morton_order(points: np.ndarray) -> np.ndarray:
    """(N,) permutation sorting ``points`` (N, 3) along a Z-order curve over their bounding box."""
    if len(points) < 2:
        return np.arange(len(points))
    low = vec.column_min(points)
    extent = np.maximum(vec.column_max(points) - low, 1e-12)
    scaled = ((points - low) / extent * ((1 << MORTON_BITS) - 1)).astype(np.int64)
    code = (
        _spread_bits(scaled[:, 0])
        | (_spread_bits(scaled[:, 1]) << np.uint64(1))
        | (_spread_bits(scaled[:, 2]) << np.uint64(2))
    )
    return stable_argsort(code)


def stable_argsort(keys: np.ndarray) -> np.ndarray:
    """``np.argsort(keys, kind="stable")`` for integer ``keys`` (N,) with few ties, a quarter
    of the time: numpy's SIMD sort (not stable), then each run of equal keys put back in index
    order."""
    order = np.argsort(keys)
    ranked = keys[order]
    tie = np.flatnonzero(ranked[1:] == ranked[:-1])
    if len(tie):
        tied = np.zeros(len(keys), dtype=bool)
        tied[tie] = tied[tie + 1] = True
        rows = order[tied]  # grouped by key, the groups in key order
        order[tied] = rows[np.lexsort((rows, keys[rows]))]
    return order


__all__ = ["MORTON_BITS", "SORT_INTERVAL", "Particles", "Simulation", "morton_order", "stable_argsort"]
