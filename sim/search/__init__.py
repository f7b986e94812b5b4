"""The water's pair search: which drops can touch in a step, behind one small face.

    neighbors = Neighbors(policy=SearchPolicy(), threads=2)   # the cache, carried beside the state
    search = neighbors.begin()                                  # one step's search
    search.start(...)                # before the water moves: a list may be built meanwhile
    pairs = search.candidates(...)   # candidate pairs on the actual paths
    search.frame(...), search.near(...), search.among(...)       # later contact rounds
    neighbors = search.kept()        # the cache for the next step

Pairs come from ``scipy.spatial.cKDTree`` (:mod:`sim.search.trees`); a Verlet list of them is
kept between steps (:mod:`sim.search.verlet`) and its life is run by :mod:`sim.search.neighbors`;
the water's common motion at each height narrows every search (:mod:`sim.search.drift`). All
the tuning is one frozen :class:`SearchPolicy`. The physics only asks for candidates, supersets
of the pairs within reach that it tests exactly, so no result depends on the policy, the
threads, or whether a list was reused.
"""

from sim.search.drift import Drift, search_points
from sim.search.neighbors import Neighbors, Phase, Service, StepSearch, Successor, predicted
from sim.search.policy import DEFAULT, SearchPolicy
from sim.search.trees import build_tree, candidate_pairs, distinct_rows, pair_tasks, unique_pairs, within
from sim.search.verlet import ListView, PairList

__all__ = [
    "DEFAULT",
    "Drift",
    "ListView",
    "Neighbors",
    "PairList",
    "Phase",
    "SearchPolicy",
    "Service",
    "StepSearch",
    "Successor",
    "build_tree",
    "candidate_pairs",
    "distinct_rows",
    "pair_tasks",
    "predicted",
    "search_points",
    "unique_pairs",
    "within",
]
