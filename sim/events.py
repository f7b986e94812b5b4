"""What happened in a step, as arrays, and the statistics derived from them."""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass

import numpy as np

from sim.state import ParticleState, Removal, State


class ImpactOutcome(enum.IntEnum):
    REFLECT = 0
    SPLIT = 1
    ABSORB = 2


class PairOutcome(enum.IntEnum):
    BOUNCE = 0
    COALESCE = 1


class MistCause(enum.IntEnum):
    """Why mist was shed (the paper's four sources)."""

    SPEED = 0  # droplets escaping fast water
    IMPACT = 1  # collision with a solid
    DECELERATION = 2  # strong deceleration
    SPLIT = 3  # a split on impact


class Overflow(enum.IntEnum):
    """Which creation could not fit in the capacity."""

    EMISSION = 0
    SPLIT = 1
    MIST = 2


class _EventArrays:
    """Shared behaviour of the event structures: field-wise concatenation and a length."""

    @classmethod
    def concat(cls, parts):
        """One structure holding the events of ``parts``, in order."""
        parts = [p for p in parts if p is not None]
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls)})

    def __len__(self) -> int:
        return len(getattr(self, dataclasses.fields(self)[0].name))


@dataclass(frozen=True)
class ImpactEvents(_EventArrays):
    """Water-solid impacts, (K,) each unless noted.

    time s; position (K, 3) m contact point; normal (K, 3) unperturbed surface normal;
    speed m/s before impact; angle rad from the surface (0 grazing, pi/2 head-on);
    mass kg; radius m; solid index; outcome :class:`ImpactOutcome`; particle_id.
    """

    particle_id: np.ndarray
    time: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    speed: np.ndarray
    angle: np.ndarray
    mass: np.ndarray
    radius: np.ndarray
    solid: np.ndarray
    outcome: np.ndarray

    @classmethod
    def empty(cls) -> ImpactEvents:
        z, v = np.zeros(0), np.zeros((0, 3))
        i = np.zeros(0, dtype=np.int64)
        return cls(i, z, v, v, z, z, z, z, np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.uint8))


@dataclass(frozen=True)
class PairEvents(_EventArrays):
    """Water-water contacts, (K,) each: ids, time s, position (K, 3) m (contact midpoint),
    relative_speed m/s, outcome :class:`PairOutcome`."""

    id_a: np.ndarray
    id_b: np.ndarray
    time: np.ndarray
    position: np.ndarray
    relative_speed: np.ndarray
    outcome: np.ndarray

    @classmethod
    def empty(cls) -> PairEvents:
        i = np.zeros(0, dtype=np.int64)
        return cls(i, i, np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.uint8))


@dataclass(frozen=True)
class SplitEvents(_EventArrays):
    """Splits on impact, (K,) each: parent_id, child_id (K, 2), time s, position (K, 3) m,
    normal (K, 3) of the surface struck, speed m/s of the impact, parent mass kg."""

    parent_id: np.ndarray
    child_id: np.ndarray
    time: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    speed: np.ndarray
    mass: np.ndarray

    @classmethod
    def empty(cls) -> SplitEvents:
        i, v = np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        return cls(i, np.zeros((0, 2), dtype=np.int64), np.zeros(0), v, v, np.zeros(0), np.zeros(0))


@dataclass(frozen=True)
class MistEvents(_EventArrays):
    """Mist puffs shed, (K,) each: parent_id, position (K, 3) m, cause :class:`MistCause`."""

    parent_id: np.ndarray
    position: np.ndarray
    cause: np.ndarray

    @classmethod
    def empty(cls) -> MistEvents:
        return cls(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0, dtype=np.uint8))


@dataclass(frozen=True)
class StepEvents:
    """All events of one step.

    Attributes:
        time: s at the end of the step.
        removed_count / removed_mass: (len(Removal),) particles and kg removed, by cause.
        merged_count: particles that vanished into a coalesced blob.
        overflow: (len(Overflow),) creations dropped because the capacity was full.
        emitted_count: new water drops.
    """

    time: float
    impacts: ImpactEvents
    pairs: PairEvents
    splits: SplitEvents
    mist: MistEvents
    removed_count: np.ndarray
    removed_mass: np.ndarray
    merged_count: int
    overflow: np.ndarray
    emitted_count: int


#: Statistics that count what happened during a step; they add up over a run.
COUNT_NAMES = (
    "emitted",
    "impacts",
    "impacts_split",
    "impacts_absorbed",
    "bounces",
    "coalescences",
    "merged",
    "splits",
    *(f"mist_{c.name.lower()}" for c in MistCause),
    *(f"removed_{c.name.lower()}" for c in Removal),
    *(f"overflow_{c.name.lower()}" for c in Overflow),
)
#: Statistics that describe the state at the end of a step.
LEVEL_NAMES = (
    "water_count",
    "mist_count",
    "water_mass",
    "mist_mass",
    "removed_mass",
    "emitted_mass",
    "kinetic_energy",
    "struck_count",
)
#: Names of the per-step statistics, in a fixed order (see :func:`step_statistics`).
STAT_NAMES = COUNT_NAMES + LEVEL_NAMES


def kinetic_energy(state: State) -> float:
    """J, of water and mist together."""
    total = 0.0
    for group in (state.water, state.mist):
        v = group.live("velocity")
        total += 0.5 * float(np.einsum("i,ij,ij->", group.live("mass"), v, v))
    return total


def step_statistics(state: State, events: StepEvents) -> dict[str, float]:
    """Counts, masses (kg) and energy (J) of a step, keyed by :data:`STAT_NAMES`."""
    impact_outcomes = np.bincount(events.impacts.outcome, minlength=len(ImpactOutcome))
    pair_outcomes = np.bincount(events.pairs.outcome, minlength=len(PairOutcome))
    mist_causes = np.bincount(events.mist.cause, minlength=len(MistCause))
    ledger = state.mass_ledger()
    stats = {
        "water_count": int(state.water.count),
        "mist_count": int(state.mist.count),
        "emitted": int(events.emitted_count),
        "impacts": len(events.impacts),
        "impacts_split": int(impact_outcomes[ImpactOutcome.SPLIT]),
        "impacts_absorbed": int(impact_outcomes[ImpactOutcome.ABSORB]),
        "bounces": int(pair_outcomes[PairOutcome.BOUNCE]),
        "coalescences": int(pair_outcomes[PairOutcome.COALESCE]),
        "merged": int(events.merged_count),
        "splits": len(events.splits),
        **{f"mist_{c.name.lower()}": int(mist_causes[c]) for c in MistCause},
        **{f"removed_{c.name.lower()}": int(events.removed_count[c]) for c in Removal},
        **{f"overflow_{c.name.lower()}": int(events.overflow[c]) for c in Overflow},
        "water_mass": ledger["water"],
        "mist_mass": ledger["mist"],
        "removed_mass": ledger["removed"],
        "emitted_mass": ledger["emitted"],
        "kinetic_energy": kinetic_energy(state),
        "struck_count": int(np.count_nonzero(state.water.live("state") != ParticleState.FRESH)),
    }
    return stats
