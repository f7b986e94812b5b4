"""Removal: water merged into blobs, absorbed by pools or leaving the bounds; mist at the end
of its life or leaving the bounds."""

from __future__ import annotations

import numpy as np

from sim import vec
from sim.contacts import Paths
from sim.model import Model
from sim.state import Removal, State


def remove(model: Model, state: State, paths: Paths) -> tuple[np.ndarray, np.ndarray]:
    """Remove what is gone, in place; the count and kg removed, (len(Removal),) each, by cause.

    A merged drop's mass is already its blob's, so only absorbed and out-of-bounds water,
    expired and out-of-bounds mist enter the removed-mass ledger.
    """
    counts = np.zeros(len(Removal), dtype=np.int64)
    masses = np.zeros(len(Removal))
    water = state.water
    total = water.count
    merged, absorbed = paths.merged[:total], paths.absorbed[:total]
    outside = vec.outside_box(water.position[:total], model.bounds_min, model.bounds_max) & ~merged & ~absorbed
    for cause, mask in ((Removal.ABSORBED, absorbed), (Removal.BOUNDS, outside)):
        counts[cause] += np.count_nonzero(mask)
        masses[cause] += water.mass[:total][mask].sum()
    water.remove(merged | absorbed | outside)
    puffs = state.mist
    m = puffs.count
    expired = puffs.age[:m] >= puffs.lifetime[:m]
    gone = vec.outside_box(puffs.position[:m], model.bounds_min, model.bounds_max) & ~expired
    for cause, mask in ((Removal.EXPIRED, expired), (Removal.BOUNDS, gone)):
        counts[cause] += np.count_nonzero(mask)
        masses[cause] += puffs.mass[:m][mask].sum()
    puffs.remove(expired | gone)
    state.removed_mass += masses
    return counts, masses
