"""The search's tuning, in one frozen object: how it cuts, shares and keeps its work.

Nothing here changes which pairs a search finds, only how much work it takes to find them:
every candidate set is a superset of the pairs within reach, and the physics tests each
candidate exactly. A test runs the bundled scenes under several policies and compares
every event (``tests/test_layout.py``).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SearchPolicy:
    """How the water's pair search works.

    Attributes:
        lists: keep a neighbour list between steps (Verlet 1967); False searches afresh every
            step.
        list_points: fewer drops than this search afresh every step on a list with no skin:
            their search is cheap, and keeping a list costs more than it saves.
        parallel_points: below this many points a search is one task (a thread costs ~50 us).
        slabs: slabs a large search on several threads is cut into (at least; one more than
            the threads): enough that the threads share them evenly as they take the next
            one free (two threads left with three slabs wait on the one that takes two).
        shared_reach_quantile: points whose reach lies above this quantile of all reaches
            search their own neighbourhoods; the rest share one query radius. ``few_points``
            or fewer all share the widest pair's reach (the two longest reaches' sum).
        skin: skin of a new list, as a multiple of the reach shared by nearly all drops, and
            ``skin_range`` the range it adapts within.
        stray_share: a list serves while at most this share of the drops stray from it.
        list_pairs_per_point: listed pairs per drop above which the next list's skin halves
            (dense water); ``long_service``: steps of service from which it grows by half.
        probe_interval: steps searched afresh (no skin) after which a skin is tried again.
        lead: steps ahead of the water that a successor list is built for, in the background,
            by a search on several threads (0: no successors).
        ball_neighbours: neighbours a ball search of many centres asks of the
            nearest-neighbour query first; ``ball_probe``: centres that first try it (crowded:
            all ask for lists), and the most a search asks for lists at once without it.
        drift_samples, drift_slabs, drift_slope: samples per height slab of a drift, the most
            slabs, and the steepest slope |dc/dz| kept.
        id_table_span: largest span of particle ids, per listed drop, that a list indexes with
            a table (beyond it, with a binary search).
    """

    lists: bool = True
    list_points: int = 20_000
    parallel_points: int = 40_000
    slabs: int = 6
    shared_reach_quantile: float = 0.999
    few_points: int = 256
    skin: float = 1.0
    skin_range: tuple[float, float] = (0.125, 2.0)
    stray_share: float = 0.05
    list_pairs_per_point: float = 4.0
    long_service: int = 4
    probe_interval: int = 32
    lead: int = 4
    ball_neighbours: int = 8
    ball_probe: int = 64
    drift_samples: int = 128
    drift_slabs: int = 64
    drift_slope: float = 0.5
    id_table_span: int = 16

    def in_slabs(self, count: int, threads: int) -> bool:
        """Whether a search over ``count`` points is cut into slab tasks for ``threads`` threads."""
        return count >= self.parallel_points and threads > 1


#: The policy a search uses unless told otherwise.
DEFAULT = SearchPolicy()
