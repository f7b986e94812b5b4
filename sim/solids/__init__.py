"""Solids: compiled geometry (:mod:`sim.solids.compiled`), the swept particle-solid tests
(:mod:`sim.solids.sweep`) and the near-surface test (:mod:`sim.solids.near`); the response to
an impact is :mod:`sim.impacts`."""

from sim.solids.compiled import CentroidTree, Solids, TriangleGroup, centroid_trees, compile_solids
from sim.solids.near import near_surface
from sim.solids.sweep import CONTACT_GAP, Hits, first_hits

__all__ = [
    "CONTACT_GAP",
    "CentroidTree",
    "Hits",
    "Solids",
    "TriangleGroup",
    "centroid_trees",
    "compile_solids",
    "first_hits",
    "near_surface",
]
