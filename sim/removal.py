"""Removal: water merged into blobs, absorbed or leaving the bounds; mist at the end of its
life or leaving the bounds."""

from __future__ import annotations

import numpy as np

from sim import absorption, events, vec
from sim.model import Model
from sim.paths import Paths
from sim.state import Removal, State

REMOVED_BOUNDS = events.count("removed_bounds", "water drops and mist puffs leaving the scene bounds", "removed")
REMOVED_EXPIRED = events.count("removed_expired", "mist puffs at the end of their lives", "removed")


def remove(model: Model, state: State, paths: Paths) -> tuple[dict[str, int], np.ndarray]:
    """Remove what is gone, in place; the step's counts and the kg removed (len(Removal),),
    by cause.

    A merged drop's mass is already its blob's, so only absorbed and out-of-bounds water,
    expired and out-of-bounds mist enter the removed-mass ledger.
    """
    masses = np.zeros(len(Removal))
    water = state.water
    total = water.count
    merged, absorbed = paths.merged[:total], absorption.leaving(paths, total)
    outside = vec.outside_box(water.position[:total], model.bounds_min, model.bounds_max) & ~merged & ~absorbed
    counts = {absorption.REMOVED_ABSORBED: int(np.count_nonzero(absorbed))}
    bounds = int(np.count_nonzero(outside))
    masses[Removal.ABSORBED] += water.mass[:total][absorbed].sum()
    masses[Removal.BOUNDS] += water.mass[:total][outside].sum()
    water.remove(merged | absorbed | outside)
    puffs = state.mist
    m = puffs.count
    expired = puffs.age[:m] >= puffs.lifetime[:m]
    gone = vec.outside_box(puffs.position[:m], model.bounds_min, model.bounds_max) & ~expired
    counts[REMOVED_EXPIRED] = int(np.count_nonzero(expired))
    counts[REMOVED_BOUNDS] = bounds + int(np.count_nonzero(gone))
    masses[Removal.EXPIRED] += puffs.mass[:m][expired].sum()
    masses[Removal.BOUNDS] += puffs.mass[:m][gone].sum()
    puffs.remove(expired | gone)
    state.removed_mass += masses
    return counts, masses
