"""The water's pair search over a step, and the cache it keeps between steps.

The caller carries a :class:`Neighbors` beside the state, as jax-md's ``neighbor_list``
threads its ``nbrs``: each step starts a :class:`StepSearch` from it (:meth:`Neighbors.begin`)
and ends with the one to carry on (:meth:`StepSearch.kept`). The kept list goes through a
short life, its :class:`Phase`: it serves while few drops stray from it; when it is wearing
out, a *successor* is built in the background on the drops' predicted (drag-free) paths a few
steps ahead, and takes over when its own step comes (or, if the list fails first, as soon as it
is near enough); when too many drops would stray, it retires and the next step builds anew,
beside the water's motion. Which pairs a search finds never depends on any of this.
"""

from __future__ import annotations

import enum
from concurrent.futures import Future
from dataclasses import dataclass, replace

import numpy as np

from sim import parallel, vec
from sim.search.drift import Drift, search_points
from sim.search.policy import DEFAULT, SearchPolicy
from sim.search.trees import candidate_pairs
from sim.search.verlet import ListView, PairList

#: The age at which a list with no predecessor is expected to wear out: never.
NEVER = 1 << 30


class Phase(enum.Enum):
    """What the step that kept a list expects of it."""

    SERVING = "serving"  # the next step reuses it
    WEARING = "wearing"  # it serves, and the next step starts building its successor
    WORN = "worn"  # so many drops would stray that the next step builds anew, and starts a successor
    DROPPED = "dropped"  # the next step builds anew (a list with no skin, or predictions in doubt)

    @property
    def retired(self) -> bool:
        """The list is not to serve again."""
        return self in (Phase.WORN, Phase.DROPPED)

    @property
    def succeeded(self) -> bool:
        """The next step starts building a successor."""
        return self in (Phase.WEARING, Phase.WORN)


@dataclass(frozen=True)
class Service:
    """A kept list and how it has served.

    Attributes:
        listed: the list.
        phase: see :class:`Phase`.
        served: steps it has served (0 on the step that built it or took it over).
        age: steps since the step whose search points it holds (negative before it: a
            successor takes over ahead of its own step).
        end: the last age it is expected to serve at, as the list before it did.
        idle: steps in a row searched with no skin (lists that never served); after
            ``policy.probe_interval`` of them a list with a skin is tried again.
    """

    listed: PairList
    phase: Phase = Phase.SERVING
    served: int = 0
    age: int = 0
    end: int = NEVER
    idle: int = 0

    def next_skin(self, policy: SearchPolicy, early: bool = False) -> float:
        """The skin of the list that replaces this one: thinner if this one held many pairs per
        drop (dense water), down to the thinnest of ``policy.skin_range`` (reuse pays most
        where water is dense); thinner down to none if it served at most one step after its
        own (its drops strayed faster than any skin pays for: tall falls, impacts, splits, new
        drops; every step then searches afresh) until a probe after ``policy.probe_interval``
        steps; thicker if it served ``policy.long_service`` steps or more. Neither a
        successor started ``early``, while this list still serves, nor one that took over
        before its own step is judged by the shortness of service."""
        skin, thinnest, thickest = self.listed.skin, *policy.skin_range
        if skin == 0:
            return policy.skin if self.idle >= policy.probe_interval else 0.0
        if self.served < 2 and self.age >= self.served and not early:
            return 0.0 if skin <= thinnest else max(thinnest, 0.5 * skin)
        if len(self.listed.pairs) > policy.list_pairs_per_point * len(self.listed.points):
            return max(thinnest, 0.5 * skin)
        if self.served >= policy.long_service:
            return min(thickest, 1.5 * skin)
        return skin


@dataclass(frozen=True)
class Successor:
    """A list being built in the background, ``launched`` steps ago, for the step
    ``policy.lead`` steps after its launch; ``idle`` as its :class:`Service` will have it."""

    future: Future
    launched: int = 0
    idle: int = 0


@dataclass(frozen=True)
class Neighbors:
    """The search's cache between steps, and how to search: the ``policy`` and the
    ``threads`` it may use. ``service`` is the kept list (None: the next step searches
    afresh); ``successor`` the list being built in the background; ``doubt`` the steps for
    which no successor is started, after one whose drops had strayed too far by the time it
    took over (water whose paths the predictions miss)."""

    policy: SearchPolicy = DEFAULT
    threads: int = 1
    service: Service | None = None
    successor: Successor | None = None
    doubt: int = 0

    def begin(self, enabled: bool = True) -> StepSearch:
        """The search of the coming step (``enabled``: collisions are on)."""
        return StepSearch(self, enabled)


@dataclass
class _Pending:
    """A list build started before the motion, completed when the candidates are asked for."""

    running: parallel.Running
    points: np.ndarray
    ids: np.ndarray
    half: float
    skin: float
    idle: int
    end: int


class StepSearch:
    """One step's search for pairs of water drops that can touch, on straight paths
    x(t) = origin + t rate over the step's fraction t in [0, 1].

    :meth:`start` (before the water moves) may start building a list on the drops' predicted
    paths, on helper threads beside the motion; :meth:`candidates` returns the candidate pairs
    on the actual paths; later contact rounds ask which drops lie near a path that changed
    (:meth:`frame`, :meth:`near`, :meth:`among`). Results do not depend on the thread count,
    on whether a list was reused, predicted or built in the background, or on its skin.
    """

    def __init__(self, neighbors: Neighbors, enabled: bool = True) -> None:
        self.policy, self.threads, self.enabled = neighbors.policy, neighbors.threads, enabled
        self.service = neighbors.service if enabled and neighbors.policy.lists else None
        self.successor = neighbors.successor if self.service is not None else None
        self.doubt = 0 if self.service is None else max(neighbors.doubt - 1, 0)
        # A successor takes over at its own step, or a step before it once the list is
        # expected to wear out; one two steps younger lets the worn list serve on until its
        # strays are too many (see candidates); a still younger one waits while a list is
        # built beside the motion.
        self.retired = self.service is not None and self.service.phase.retired
        self.view: ListView | None = None
        self.view_failed = self.taken_over = False
        self.drift = Drift.constant(np.zeros(3))
        self._pending: _Pending | None = None
        lead = self.policy.lead
        if self.successor is not None and self.successor.launched >= lead - (1 if self.retired else 0):
            self._take_over()
        elif self.successor is not None and self.successor.launched >= lead - 2:
            self.retired = False

    # --- the list's life ---------------------------------------------------------------

    def _take_over(self) -> PairList:
        """The successor list (waited for) becomes the list; it holds the search points of the
        step ``policy.lead`` steps after the one that launched it."""
        assert self.successor is not None
        end = self._end()
        successor = self.successor
        listed = successor.future.result()
        self.service = Service(listed, age=successor.launched - self.policy.lead, end=end, idle=successor.idle)
        self.successor, self.retired, self.taken_over = None, False, True
        return listed

    def _end(self) -> int:
        """The last age a list taking over now is expected to serve at: the age this list
        served to (the last before now if it is worn out, else at least now)."""
        service = self.service
        if service is None:
            return NEVER
        return service.age - 1 if self.retired or self.view_failed else max(service.age, service.end)

    def _skin(self, count: int, early: bool = False) -> tuple[float, int]:
        """Skin and idle count of a new list over ``count`` drops."""
        if count < self.policy.list_points:
            return 0.0, 0
        if self.service is None:
            return self.policy.skin, 0
        skin = self.service.next_skin(self.policy, early)
        return skin, (self.service.idle + 1 if skin == 0 else 0)

    def _begin_build(self, points: np.ndarray, reach: np.ndarray, ids: np.ndarray) -> None:
        """Start building a new list over ``points`` (N, 3) m with ``reach`` (N,) m of the
        drops ``ids`` (N,), its tree work on helper threads."""
        ids = ids.copy()
        skin, idle = self._skin(len(ids))
        end = self.service.end if self.taken_over and self.service is not None else self._end()
        tasks, half = PairList.tasks(points, reach, self.threads, skin, self.policy)
        self._pending = _Pending(parallel.start(tasks, self.threads), points, ids, half, skin, idle, end)
        self.retired = False  # a successor on its way stays: it succeeds this list

    def _finish_build(self) -> PairList:
        pending, self._pending = self._pending, None
        assert pending is not None
        found = pending.running.results()
        listed = PairList.of(found, pending.points, pending.ids, pending.half, pending.skin, self.policy)
        self.service = Service(listed, end=pending.end, idle=pending.idle)
        return listed

    def _launch(self, start, velocity, launch, radius, ids, gravity, dt) -> Successor:
        """Start building, in the background, a list on the drops' search points
        ``policy.lead`` steps on, as their drag-free paths predict them."""
        # The launch values are written only at the step's start and by emission, before this.
        ids, radius = ids.copy(), radius.copy()
        skin, idle = self._skin(len(ids), early=True)
        policy, lead = self.policy, self.policy.lead

        def build() -> PairList:
            points, reach = predicted(start, velocity, launch, radius, gravity, dt, lead, policy)
            # The step's own tasks keep the other threads; the background thread searches alone.
            tasks, half = PairList.tasks(points, reach, max(self.threads - 1, 1), skin, policy)
            return PairList.of([task() for task in tasks], points, ids, half, skin, policy)

        return Successor(parallel.background(build), 0, idle)

    # --- the step's searches -------------------------------------------------------------

    def start(
        self,
        start: np.ndarray,
        velocity: np.ndarray,
        launch: np.ndarray,
        radius: np.ndarray,
        ids: np.ndarray,
        gravity: np.ndarray,
        dt: float,
    ) -> None:
        """Called before the water moves: a large search on several threads builds a list on
        the drag-free paths of the drops (from ``start`` (C, 3) m with ``velocity`` (C, 3) m/s
        from step fraction ``launch`` (C,)) of ``radius`` (C,) m and ``ids`` (C,), on helper
        threads while the motion goes on: for this step if there is no list to reuse, or, if
        the list is wearing out, in the background for the step ``policy.lead`` steps on."""
        count = len(radius)
        if not self.enabled or not self.policy.in_slabs(count, self.threads):
            return
        service = self.service
        if service is not None and service.phase.succeeded and self.successor is None:
            # Lists live short here: the one built now gets its successor on its way at once.
            self.successor = self._launch(start, velocity, launch, radius, ids, gravity, dt)
        if service is not None and not self.retired:
            return
        points, reach = predicted(start, velocity, launch, radius, gravity, dt, 0, self.policy)
        self._begin_build(points, reach, ids)

    def candidates(
        self,
        origin: np.ndarray,
        rate: np.ndarray,
        radius: np.ndarray,
        ids: np.ndarray,
        parents: np.ndarray | None = None,
    ) -> np.ndarray:
        """(P, 2) pairs (i < j, sorted) of drops whose spheres can touch on the actual paths
        ``origin`` + t ``rate`` (both (N, 3) m), t in [0, 1]; ``radius`` (N,) m, ``ids`` (N,),
        and their ``parents`` (N,) ids, if given (a drop born of a merge or a split since a
        list was built then reuses the list under its parent's id)."""
        if self._pending is not None:
            self._finish_build()
        if not self.enabled or len(radius) < 2:
            self.service, self.view, self.successor = None, None, None
            return np.zeros((0, 2), dtype=np.intp)
        policy = self.policy
        points, reach, self.drift = search_points(origin, rate, radius, policy)
        # A successor that has just taken over serves whatever its strays: it is the newest list.
        limit = 1.0 if self.taken_over else policy.stray_share
        service = None if self.retired else self.service
        view = None if service is None else service.listed.view(points, reach, ids, service.age, limit, parents, policy)
        self.view_failed = view is None
        if view is None and self.successor is not None and self.successor.launched >= policy.lead - 2:
            # A successor at most two steps from its own step serves if few enough stray (a
            # younger one would have its drops' motion of more steps ahead to make up).
            listed = self._take_over()
            assert self.service is not None
            view = listed.view(points, reach, ids, self.service.age, 2 * policy.stray_share, parents, policy)
            self.doubt = policy.probe_interval if view is None else 0  # predictions fail here: pause them
        if view is None:
            self._begin_build(points, reach, ids)
            listed = self._finish_build()
            view = listed.view(points, reach, listed.ids, 0, 1.0, None, policy)
            assert view is not None  # a limit of 1 takes any strays
        self.view = view
        return view.pairs()

    def kept(self) -> Neighbors:
        """The cache for the next step: this list, one step older, unless so many drops are
        expected to stray that the next step would rebuild it anyway (it then builds one
        beside the motion, or takes over the successor being built)."""
        policy = self.policy
        view, service = self.view, self.service
        if view is None or service is None or len(view.reach) < policy.list_points or not policy.lists:
            return Neighbors(policy, self.threads)
        limit, lead, skin = policy.stray_share * len(view.reach), policy.lead, service.listed.skin
        retired = skin == 0 or view.later > limit
        succeed = lead > 0 and skin > 0 and self.doubt == 0
        succeed = succeed and (service.age + lead - 1 >= service.end or view.coming > limit)
        phase = {
            (False, False): Phase.SERVING,
            (False, True): Phase.WEARING,
            (True, True): Phase.WORN,
            (True, False): Phase.DROPPED,
        }[retired, succeed]
        kept = replace(service, phase=phase, served=service.served + 1, age=service.age + 1)
        successor = None if self.successor is None else replace(self.successor, launched=self.successor.launched + 1)
        return Neighbors(policy, self.threads, kept, successor, self.doubt)

    def near(self, points: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """(Q, 2) (k, row): drops ``row`` of the search whose path can come within ``reach``
        (K,) m of ``points`` (K, 3) m, where ``points`` are in the search's frame (see
        :meth:`frame`). A superset: the caller tests the touch exactly."""
        if self.view is None or len(points) == 0:
            return np.zeros((0, 2), dtype=np.intp)
        return self.view.near(points, reach)

    def among(self, centre: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """(P, 2) index pairs (i < j, sorted) of the path parts with ``centre`` (K, 3) m and
        ``reach`` (K,) m (see :meth:`frame`) that can touch each other."""
        return candidate_pairs(centre, reach, policy=self.policy)

    def frame(self, origin: np.ndarray, rate: np.ndarray, begin: np.ndarray, radius: np.ndarray):
        """Centres (K, 3) m and reaches (K,) m of the path parts origin + t rate, t in
        [begin, 1], in the search's frame: the search points are path midpoints and every
        drop's path stays within its reach of its midpoint once the common motion is taken
        out. Two parts can touch only if their centres are closer than the sum of reaches.

        With c = c(z of the part's own midpoint s) and the drift's slope s_c, the part in the
        search's frame, x(t) - (t - 1/2) c, runs within (1 - begin) / 2 |rate - c| of
        centre = s - begin c / 2; taking c for the other drop's c_j costs at most
        s_c (|centre - m_j| + begin |c| / 2) / 2, hence the reach
        (r + (1 - begin) |rate - c| / 2 + s_c begin |c| / 4) / (1 - s_c / 2)."""
        drift = self.drift
        own = origin + (0.5 * (1.0 + begin))[:, None] * rate
        common = drift.at(own[:, 2])
        centre = own - (0.5 * begin)[:, None] * common
        reach = radius + 0.5 * (1.0 - begin) * vec.norm(rate - common)
        if drift.slope > 0:
            reach += (0.25 * drift.slope) * begin * vec.norm(common)
            reach /= 1.0 - 0.5 * drift.slope
        return centre, reach


def predicted(
    start: np.ndarray,
    velocity: np.ndarray,
    launch: np.ndarray,
    radius: np.ndarray,
    gravity: np.ndarray,
    dt: float,
    ahead: int,
    policy: SearchPolicy = DEFAULT,
) -> tuple[np.ndarray, np.ndarray]:
    """Search points (C, 3) m and reaches (C,) m of the step ``ahead`` steps on (0: this one)
    as the drag-free paths predict them: drops start at ``start`` (C, 3) with ``velocity``
    (C, 3) from step fraction ``launch`` (C,) and fall x0 + v s + g s^2 / 2 (s counted from
    their start). Paths are straight over the step's fraction t in [0, 1]: this step's, for
    drops launched during it, is its chord extended back to t = 0."""
    count = len(radius)
    start, begin, velocity = start[:count], launch[:count], velocity[:count]
    if ahead:
        lag = (ahead - begin) * dt  # from each drop's start to the start of that step
        rate = velocity * dt + (dt * (lag + 0.5 * dt))[:, None] * gravity
        origin = start + velocity * lag[:, None] + (0.5 * lag * lag)[:, None] * gravity
        return search_points(origin, rate, radius, policy)[:2]
    rate = velocity * dt
    rate += (0.5 * dt * dt) * gravity
    origin = start
    late = np.flatnonzero(begin)  # a shorter fall: v dt + g dt^2 (1 - begin) / 2 per step
    if len(late):
        rate[late] -= (0.5 * dt * dt) * begin[late, None] * gravity
        origin = start.copy()
        origin[late] -= begin[late, None] * rate[late]
    return search_points(origin, rate, radius, policy)[:2]
