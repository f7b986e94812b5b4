"""Absorption: water meeting an absorbing solid (a pool, a drain) leaves the simulation.

This module is absorption's one owner: which contacts absorb, what happens to the drop at the
contact, and how its mass leaves the water's ledger. A drop taken stops where it met the
surface; it may still shed the spray of its impact (:mod:`sim.shedding`) before it leaves with
the step's removal, its remaining mass counted as absorbed.
"""

from __future__ import annotations

import numpy as np

from sim import events
from sim.paths import Paths

REMOVED_ABSORBED = events.count("removed_absorbed", "water drops taken by absorbing solids", "removed")


def absorbing(materials, solid: np.ndarray) -> np.ndarray:
    """(K,) bool: whether contacts with solids ``solid`` (K,) are absorbed (the solid's
    material has ``absorb = true``)."""
    return materials.absorb[solid]


def absorb(paths: Paths, rows: np.ndarray, contact: np.ndarray, time: np.ndarray) -> None:
    """Drops ``rows`` are taken at ``contact`` (K, 3) m at step fractions ``time`` (K,): they
    stay there for the rest of the step and leave with its removal."""
    paths.absorbed[rows] = True
    paths.stop(rows, contact, time)


def leaving(paths: Paths, count: int) -> np.ndarray:
    """(count,) bool: the drops taken this step, to be removed."""
    return paths.absorbed[:count]
