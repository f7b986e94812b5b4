"""The water's pair search: every pair that can touch is found, whatever the policy, the
threads, or the lists kept between steps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import scene
from test_core import BUSY

import sim
from sim import pairs, vec
from sim.search import (
    Drift,
    Neighbors,
    PairList,
    Phase,
    SearchPolicy,
    Service,
    StepSearch,
    build_tree,
    candidate_pairs,
    predicted,
    search_points,
    unique_pairs,
    within,
)
from sim.search.drift import column_median

#: Slab tasks and lists for the small sets of these tests, as for large ones.
SMALL = SearchPolicy(parallel_points=100, list_points=100)


def assert_same(state: sim.State, other: sim.State) -> None:
    """Every live field of water and mist equal, to the bit."""
    assert state.water.count == other.water.count and state.mist.count == other.mist.count
    for name in sim.Particles.FIELDS:
        assert np.array_equal(state.water.live(name), other.water.live(name)), name
    for name in sim.Mist.FIELDS:
        assert np.array_equal(state.mist.live(name), other.mist.live(name)), name


def brute_pairs(points, reach):
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    i, j = np.nonzero(np.triu(d <= reach[:, None] + reach[None], k=1))
    return {(a, b) for a, b in zip(i, j)}


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("far_share", [None, 0.0, 0.01, 0.5])
def test_candidate_pairs_match_brute_force(rng, threads, far_share):
    """Pairs within the sum of their reaches, whether one reach serves all (None: a scalar),
    a few points reach far (they search their own balls) or many do; one task, or slabs on
    several threads."""
    points = rng.uniform(0, 1, (1500, 3))
    reach = np.full(1500, 0.025)
    if far_share is not None:
        reach[rng.random(1500) < far_share] = rng.uniform(0.03, 0.1)
    found = candidate_pairs(points, 0.025 if far_share is None else reach, threads, SMALL)  # slabs on threads
    assert len(found) == len({tuple(p) for p in found})  # no duplicates
    assert (found[:, 0] < found[:, 1]).all()
    assert {tuple(p) for p in found} == brute_pairs(points, reach)


@pytest.mark.parametrize("spread", [1, 40])
def test_a_list_without_skin_indexes_its_ids_only_when_asked(rng, spread):
    """A list with no skin serves the step that built it, whose drops are its rows: it
    builds no id index unless another step's drops are looked up, and then finds the rows
    a list with a skin (indexed at once) finds."""
    points = rng.uniform(0, 0.3, (300, 3))
    reach, ids = np.full(300, 0.004), rng.permutation(300) * spread
    lists = {}
    for skin in (0.0, 1.0):
        tasks, half = PairList.tasks(points, reach, 1, skin)
        lists[skin] = PairList.of([task() for task in tasks], points, ids, half, skin)
    bare, skinned = lists[0.0], lists[1.0]
    assert "index" not in bare.__dict__ and "index" in skinned.__dict__
    assert np.array_equal(bare.rows(bare.ids), np.arange(300)) and "index" not in bare.__dict__
    asked = np.r_[ids[::-3], [10**7, -5]]  # some listed, in another order, and two not listed
    assert np.array_equal(bare.rows(asked), skinned.rows(asked))
    assert (bare.rows(asked)[-2:] == -1).all() and np.array_equal(ids[bare.rows(asked)[:-2]], asked[:-2])


@pytest.mark.parametrize("count", [1, 2, 7, 180, 225])
def test_a_drifts_median_is_numpys_to_the_bit(rng, count):
    """The middle value, or the mean of the two middle ones, per column, ties and the sign
    of zero included (compared as bits)."""
    zeros = np.where(rng.random((count, 3)) < 0.5, -0.0, 0.0)
    for shift in (rng.normal(0, 1e-3, (count, 3)), np.round(rng.normal(0, 1, (count, 3)), 1), zeros):
        assert column_median(shift).tobytes() == np.median(shift, axis=0).tobytes()


@pytest.mark.parametrize("count", [2, 3, 40, 256])
def test_a_few_points_find_the_pairs_of_many_with_one_query(rng, count):
    """Up to ``few_points`` points (a contact round's drops on new paths) query once at the
    two longest reaches' sum: the same pairs, in the same order, as the shared-reach search
    with balls for the far-reaching points, and as brute force; two points reaching far, and
    touching only by their two reaches (0.65 m apart, 0.4 + 0.3 m)."""
    points = rng.uniform(0, 0.3, (count, 3))
    reach = rng.uniform(0.005, 0.05, count)
    points[:2], reach[:2] = [[0.0, 0.0, 0.0], [0.65, 0.0, 0.0]], [0.4, 0.3]
    few = candidate_pairs(points, reach)
    assert np.array_equal(few, candidate_pairs(points, reach, policy=SearchPolicy(few_points=0)))
    assert {tuple(p) for p in few} == brute_pairs(points, reach) and len(few) >= count - 1


@pytest.mark.parametrize("threads", [1, 3])
def test_a_pair_list_holds_each_pair_within_reach_once_however_it_was_cut(rng, threads):
    """A list's pairs are the pairs within twice its half reach, each once, in one search or
    in slabs on several threads (the slab holding a pair's lower point alone reports it); the
    list keeps its trees and holds its pairs only once."""
    points = rng.uniform(0, 1, (1500, 3))
    reach, ids = np.full(1500, 0.02), np.arange(1500)
    tasks, half = PairList.tasks(points, reach, threads, 0.25, SMALL)
    listed = PairList.of([task() for task in tasks], points, ids, half, 0.25, SMALL)
    assert len(listed.parts) == (1 if threads == 1 else max(SMALL.slabs, threads + 1))
    pairs = {tuple(p) for p in listed.pairs}
    assert len(pairs) == len(listed.pairs)
    assert pairs == brute_pairs(points, np.full(1500, half))
    assert all(len(part.pairs) == 0 and part.tree is not None for part in listed.parts)


def brute_touching(start, path, radius):
    """Pairs whose spheres first touch while approaching along their paths, by brute force."""
    i, j = np.triu_indices(len(start), k=1)
    p0, dp = start[i] - start[j], path[i] - path[j]
    a, b = (dp * dp).sum(1), (p0 * dp).sum(1)
    closest = np.clip(-b / np.where(a > 0, a, 1.0), 0.0, 1.0)
    gap = p0 + closest[:, None] * dp
    touch = (b < 0) & ((gap * gap).sum(1) < (radius[i] + radius[j]) ** 2)
    return {(a, b) for a, b in zip(i[touch], j[touch])}


def touching(candidates, start, path, radius):
    touches = pairs.first_touch(candidates, start, start + path, np.zeros(len(radius)), radius)
    return set(zip(touches.i.tolist(), touches.j.tolist()))


@pytest.mark.parametrize("bend", [0.0, 1e-4, 0.05])
def test_predicted_pair_search_finds_exactly_the_touching_pairs(rng, bend):
    """Started on drag-free predicted paths, the search finds the pairs that touch along the
    actual paths, whether they bent a little (within the margin) or far (searched again)."""
    start = rng.uniform(0, 0.3, (1200, 3))
    velocity = rng.normal(0, 2.0, (1200, 3))
    radius = rng.uniform(0.002, 0.006, 1200)
    gravity, dt = np.array([0.0, 0.0, -9.81]), 0.004
    path = velocity * dt + 0.5 * dt * dt * gravity + rng.normal(0, bend, (1200, 3))
    search = Neighbors(SMALL, threads=2).begin()
    ids = np.arange(1200)
    search.start(start, velocity, np.zeros(1200), radius, ids, gravity, dt)
    assert search._pending is not None  # a list is being built on the predicted paths
    found = touching(search.candidates(start, path, radius, ids), start, path, radius)
    expected = brute_touching(start, path, radius)
    assert len(expected) > 20
    assert found == expected
    plain = Neighbors(SMALL, threads=1).begin()
    plain.start(start, velocity, np.zeros(1200), radius, ids, gravity, dt)
    assert touching(plain.candidates(start, path, radius, ids), start, path, radius) == expected


@pytest.mark.parametrize("threads", [1, 2])
def test_a_reused_pair_list_finds_exactly_the_touching_pairs(rng, threads):
    """A later step reuses the list while few drops stray: rows permuted, drops gone, new
    drops born, some thrown far. The candidates still hold every pair that touches, as brute
    force finds them, and the list served (it was not rebuilt)."""
    count, dt = 1500, 0.004
    start = rng.uniform(0, 0.3, (count, 3))
    velocity = rng.normal(0, 1.0, (count, 3)) + np.array([0.0, 0.0, -4.0])
    radius = rng.uniform(0.002, 0.006, count)
    ids = np.arange(count)
    first = Neighbors(SMALL, threads).begin()
    first.candidates(start, velocity * dt, radius, ids)
    kept = first.kept()
    assert kept.service is not None and kept.service.served == 1
    # The next step: the drops moved on; 30 left, 20 were born, 10 were knocked far off course.
    keep = np.sort(rng.choice(count, count - 30, replace=False))
    order = rng.permutation(len(keep))
    start2 = (start + velocity * dt)[keep][order]
    velocity2 = velocity[keep][order]
    velocity2[:10] += rng.normal(0, 20.0, (10, 3))
    radius2, ids2 = radius[keep][order], ids[keep][order]
    start2 = np.concatenate([start2, rng.uniform(0, 0.3, (20, 3))])
    velocity2 = np.concatenate([velocity2, rng.normal(0, 1.0, (20, 3))])
    radius2, ids2 = np.concatenate([radius2, rng.uniform(0.002, 0.006, 20)]), np.r_[ids2, np.arange(count, count + 20)]
    second = kept.begin()
    path2 = velocity2 * dt
    found = touching(second.candidates(start2, path2, radius2, ids2), start2, path2, radius2)
    assert second.service is not None and second.service.listed is kept.service.listed  # reused, not rebuilt
    assert second.view is not None and len(second.view.strays) >= 30  # new and knocked drops search themselves
    expected = brute_touching(start2, path2, radius2)
    assert len(expected) > 20
    assert found == expected


def test_a_drop_settles_only_while_its_reach_plus_drift_fits_the_list(rng):
    """Settled drops need reach + drift <= half the list radius (drift: the move since the
    list, less the water's common shift); a drop beyond that searches for itself, as do new
    drops and none of the others."""
    points = rng.uniform(0, 1, (400, 3))
    reach = np.full(400, 0.01)
    ids = np.arange(400)
    tasks, half = PairList.tasks(points, reach, 1, 1.0)
    listed = PairList.of([task() for task in tasks], points, ids, half, 1.0)
    assert half == pytest.approx(0.02)
    moved = points + np.array([0.3, 0.0, -0.2])  # the common shift: no drift
    wider = reach.copy()
    moved[0, 0] += 0.5 * half  # drift 0.5 half, reach 0.4 half: settled
    wider[0] = 0.4 * half
    moved[1, 0] += 0.5 * half  # drift 0.5 half, reach 0.6 half: strays
    wider[1] = 0.6 * half
    moved[2, 1] += 1.01 * half  # drift beyond half alone: strays
    view = listed.view(moved, wider, np.r_[ids[:-1], 999])  # the last drop is new
    assert view is not None and view.strays.tolist() == [1, 2, 399]


@pytest.mark.parametrize("spread", [1, 100])  # ids found in a table, or by a binary search
def test_merged_and_split_water_is_matched_to_the_list_under_its_parents_id(rng, spread):
    """A blob (a new id, its heavier drop's id as its parent's) and the halves of a split (new
    ids, their parent's id) settle on their parent's listed row while their drift fits, so
    merging water does not search for itself; two halves cannot both hold one row (the first
    settles, the second strays). The pairs within reach are all found either way:
    |m_i - m_j| <= a_i + a_j, checked against every pair."""
    points = rng.uniform(0, 0.3, (300, 3))
    reach = np.full(300, 0.004)
    ids = np.arange(300) * spread
    tasks, half = PairList.tasks(points, reach, 1, 1.0)
    listed = PairList.of([task() for task in tasks], points, ids, half, 1.0)
    assert (listed.table is None) == (spread > 1)
    moved = points + np.array([0.0, 0.0, -0.05])  # the common shift
    now_ids, parents = ids.copy(), np.full(300, -1)
    now_ids[10], parents[10] = 10**6, ids[10]  # drop 10 merged into a blob, a little off its path
    moved[10, 0] += 0.2 * half
    now_ids[[7, 20]], parents[[7, 20]] = [10**6 + 1, 10**6 + 2], ids[7]  # drop 7 split: halves in rows 7, 20
    moved[[7, 20]] = moved[7] + np.array([[0.1, 0, 0], [-0.1, 0, 0]]) * half
    alone = listed.view(moved, reach, now_ids)
    assert alone is not None and alone.strays.tolist() == [7, 10, 20]
    view = listed.view(moved, reach, now_ids, parents=parents)
    assert view is not None and view.strays.tolist() == [20]
    assert view.row_of[[7, 10, 20]].tolist() == [7, 10, -1]
    gap = np.linalg.norm(moved[:, None] - moved[None], axis=-1)
    i, j = np.nonzero(np.triu(gap <= reach[:, None] + reach[None], 1))
    for found in (alone, view):
        assert found.pairs().tolist() == np.column_stack([i, j]).tolist()


def test_reusing_the_pair_list_changes_no_result():
    """The pair list only saves work: stepping with every step's list thrown away gives the
    same state to the bit, and lists did serve later steps."""
    spec = scene(**BUSY)
    model, state = sim.build(spec, rng=np.random.default_rng(4))
    reused = sim.Simulation(model, state.copy(), sim.Streams.of(np.random.default_rng(5)), policy=SMALL)
    policy = dataclasses.replace(SMALL, lists=False)
    fresh = sim.Simulation(model, state.copy(), sim.Streams.of(np.random.default_rng(5)), policy=policy)
    served = []
    for _ in range(120):
        reused.step()
        fresh.step()
        service = reused.neighbors.service
        served.append(0 if service is None else service.served)
        assert fresh.neighbors.service is None
    assert sum(s > 0 for s in served) >= 30, served
    assert_same(reused.state, fresh.state)


def tall_fall(count, rng, dt=0.004, height=6.0, splash=0.1):
    """Paths (start, path, radius) of drops in a curtain ``height`` m tall that fell from rest at
    its top: speed sqrt(2 g (top - z)), plus a spread of 0.3 m/s, a share ``splash`` of them
    splashing."""
    z = rng.uniform(0, height, count)
    start = np.column_stack([rng.uniform(0, 0.4, count), rng.normal(0, 0.01, count), z])
    velocity = np.column_stack([np.zeros(count), np.zeros(count), -np.sqrt(2 * 9.81 * (height + 0.05 - z))])
    velocity += rng.normal(0, 0.3, (count, 3))
    splash = rng.uniform(size=count) < splash
    velocity[splash] = rng.normal(0, 3.0, (int(splash.sum()), 3))
    return start, velocity * dt, rng.uniform(0.002, 0.006, count)


def test_the_drift_follows_a_fall_and_bounds_its_own_slope(rng):
    """In a tall fall the common shift follows the height (drops near the crest move less than
    those near the pool), and |c(z1) - c(z2)| <= slope |z1 - z2| for any two heights, the one
    property the searches rely on; water at one height, or too little, gets one shift."""
    start, path, radius = tall_fall(30000, rng, splash=0.002)
    midpoint, reach, drift = search_points(start, path, radius)
    assert len(drift.height) > 8 and 0 < drift.slope <= SearchPolicy().drift_slope
    assert drift.at(np.array([5.9]))[0, 2] > 0.5 * drift.at(np.array([0.5]))[0, 2]  # slower high up
    z = rng.uniform(-1, 7, (2, 20000))
    change = vec.norm(drift.at(z[0]) - drift.at(z[1]))
    assert (change <= drift.slope * np.abs(z[0] - z[1]) * (1 + 1e-12) + 1e-18).all()
    # r + |d - c(z)| / 2, widened by 1 / (1 - slope / 2): the motion relative to the height's.
    own = radius + 0.5 * vec.norm(path - drift.at(midpoint[:, 2]))
    np.testing.assert_allclose(reach, own / (1 - 0.5 * drift.slope), rtol=1e-12)
    assert np.median(reach) < np.median(radius + 0.5 * vec.norm(path - np.median(path, axis=0)))
    flat = Drift.of(np.zeros(5000), rng.normal(0, 1, (5000, 3)))
    assert flat.slope == 0 and len(flat.height) == 1
    assert Drift.of(np.arange(100.0), rng.normal(0, 1, (100, 3))).slope == 0


@pytest.mark.parametrize("threads", [1, 2])
def test_a_tall_fall_finds_exactly_the_touching_pairs_step_after_step(rng, threads):
    """With the drift following the fall's acceleration, the search, its list over later
    steps and the drops near changed paths still give every pair that touches (brute force)."""
    policy = dataclasses.replace(SMALL, drift_samples=16)  # a drift of several slabs for few drops
    count, dt = 2500, 0.004
    start, path, radius = tall_fall(count, rng, dt, height=1.5, splash=0.002)
    start[:, 0] *= 0.1  # dense: about 500 touching pairs
    ids = np.arange(count)
    kept, served = Neighbors(policy, threads), []
    for _ in range(4):
        search = kept.begin()
        found = touching(search.candidates(start, path, radius, ids), start, path, radius)
        assert search.drift.slope > 0
        expected = brute_touching(start, path, radius)
        assert len(expected) > 20
        assert found == expected
        changed = rng.choice(count, 40, replace=False)
        begin = rng.uniform(0, 1, 40)
        rate = rng.normal(0, 0.03, (40, 3))
        origin = start[changed] + begin[:, None] * path[changed] - begin[:, None] * rate
        near = {
            (int(changed[k]), int(row)) for k, row in search.near(*search.frame(origin, rate, begin, radius[changed]))
        }
        lines_origin, lines_rate, lines_begin = start.copy(), path.copy(), np.zeros(count)
        lines_origin[changed], lines_rate[changed], lines_begin[changed] = origin, rate, begin
        for row in changed:
            others = np.column_stack([np.full(count, row), np.arange(count)])[np.arange(count) != row]
            hit = pairs.first_touch(others, lines_origin, lines_origin + lines_rate, lines_begin, radius)
            unchanged = ~np.isin(hit.j, changed)
            assert {(int(row), int(j)) for j in hit.j[unchanged]} <= near
        kept = search.kept()
        served.append(0 if kept.service is None else kept.service.served)
        start = start + path  # on to the next step, each drop accelerating a little
        path = path + np.array([0.0, 0.0, -9.81 * dt * dt])
        knocked = rng.choice(count, 60, replace=False)  # and some knocked off course: strays
        path[knocked] += rng.normal(0, 0.01, (60, 3))
    assert max(served) >= 2, served  # the list did serve later steps


def falling_sheet(count: int, rng: np.random.Generator, height: float = 0.3):
    """A model and state of ``count`` drops ~1 cm apart in a vertical sheet ``height`` m tall,
    falling at 4 m/s with a little spread, above an absorbing pool, in a crosswind."""
    width = count * 1e-4 / height
    spec = scene(
        duration=1.0,
        max_particles=int(count * 1.2),
        collision={"bounce_speed": 1.0},
        materials={"pool": {"absorb": True}},
        solids=[{"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "pool"}],
        winds=[{"kind": "uniform", "direction": [0, 1, 0], "speed": 3.0}],
        bounds={"min": [-1, -1, -0.5], "max": [width + 1, 1, height + 2]},
    )
    model, state = sim.build(spec, rng=rng)
    position = np.column_stack(
        [rng.uniform(0, width, count), rng.normal(0, 0.01, count), 0.5 + rng.uniform(0, height, count)]
    )
    velocity = np.column_stack([np.zeros(count), rng.normal(0, 0.05, count), rng.normal(-4.0, 0.3, count)])
    radius = np.clip(rng.lognormal(np.log(1.5e-3), 0.2, count), 4e-4, 4e-3)
    return spec, model, sim.spawn_water(model, state, position, velocity, radius)


@pytest.mark.parametrize("height", [0.3, 3.0])
def test_successors_built_in_the_background_change_no_result(monkeypatch, height):
    """On several threads a list that will wear out has a successor built in the background
    for a step ``lead`` steps on, which takes over before that step. Stepping a falling sheet
    so (a short one, and one tall enough for its drift to follow the height) gives the same
    state to the bit as stepping with every step's list thrown away, and successors did take
    over."""
    taken, take_over = [], StepSearch._take_over
    monkeypatch.setattr(StepSearch, "_take_over", lambda self: taken.append(1) or take_over(self))
    _, model, state = falling_sheet(4000, np.random.default_rng(4), height)
    stepped = sim.Simulation(model, state.copy(), sim.Streams.of(np.random.default_rng(5)), threads=2, policy=SMALL)
    fresh_policy = dataclasses.replace(SMALL, lists=False)
    fresh = sim.Simulation(model, state.copy(), sim.Streams.of(np.random.default_rng(5)), policy=fresh_policy)
    for _ in range(40):
        stepped.step()
        fresh.step()
    assert len(taken) >= 5, len(taken)
    assert_same(stepped.state, fresh.state)


@pytest.mark.parametrize("ahead", [0, 1, 4])
def test_predicted_search_points_follow_the_drag_free_paths(rng, ahead):
    """A list built ahead holds each drop's search point of the step ``ahead`` steps on: the
    midpoint of its path x0 + v s + g s^2 / 2 over that step (s from its launch at a fraction
    ``begin`` of this step), and a reach covering that path: r + |d - c| / 2 with d the step's
    displacement and c their common part (this step's path of a late drop is its chord,
    extended back to the step's start)."""
    count, dt, gravity = 400, 0.004, np.array([0.0, 0.0, -9.81])
    start, velocity = rng.uniform(0, 1, (count, 3)), rng.normal(0, 3, (count, 3))
    begin = np.where(rng.uniform(size=count) < 0.3, rng.uniform(0, 1, count), 0.0)
    radius = rng.uniform(0.001, 0.003, count)
    points, reach = predicted(start, velocity, begin, radius, gravity, dt, ahead)

    def at(fraction):  # where each drop is at a fraction of this step (extended back: its chord)
        s = (np.maximum(fraction, begin) - begin) * dt
        x = start + velocity * s[:, None] + 0.5 * gravity * (s * s)[:, None]
        if ahead == 0:  # this step: straight chords through the launch point
            end = start + velocity * ((1 - begin) * dt)[:, None] + 0.5 * gravity * (((1 - begin) * dt) ** 2)[:, None]
            chord = (end - start) / (1 - begin)[:, None]
            return start + (fraction - begin)[:, None] * chord
        return x

    first, last = at(np.full(count, float(ahead))), at(np.full(count, ahead + 1.0))
    rounding = 1e-12 * (1 + ahead)
    np.testing.assert_allclose(points, 0.5 * (first + last), atol=rounding)
    step = last - first
    _, expected, _ = search_points(first, step, radius)
    np.testing.assert_allclose(reach, expected, atol=1e-9)


def test_dense_water_thins_a_serving_list_skin_to_the_thinnest_but_short_service_to_none(rng):
    """Skin policy (changes the work, never the pairs): a list holding more than
    LIST_PAIRS_PER_POINT pairs per drop passes on half its skin, down to SKIN_RANGE[0] and no
    further while it serves (dense water is where reuse pays most: Niagara's pool stepped in
    about 330 ms on the thinnest skin and 460 ms with none, every step searched afresh); only
    a list that served at most one step after its own passes on none; a sparse list that
    served LONG_SERVICE steps passes on half as much again."""
    points = rng.uniform(0.0, 0.1, (4000, 3))  # dense: thousands of pairs within 2 half
    ids = np.arange(4000)
    policy = SearchPolicy()
    tasks, half = PairList.tasks(points, np.full(4000, 0.004), 1, policy.skin)
    dense = PairList.of([task() for task in tasks], points, ids, half, policy.skin)
    assert len(dense.pairs) > policy.list_pairs_per_point * len(points)
    thinnest = policy.skin_range[0]
    serving = Service(dense, served=3, age=3)
    assert serving.next_skin(policy) == 0.5 * policy.skin
    assert Service(dataclasses.replace(dense, skin=thinnest), served=3, age=3).next_skin(policy) == thinnest
    assert Service(dataclasses.replace(dense, skin=1.5 * thinnest), served=3, age=3).next_skin(policy) == thinnest
    short = Service(dataclasses.replace(dense, skin=thinnest), served=1, age=1)
    assert short.next_skin(policy) == 0.0
    assert short.next_skin(policy, early=True) == thinnest  # a successor started early is not judged
    sparse = Service(dataclasses.replace(dense, pairs=dense.pairs[:10]), served=policy.long_service, age=4)
    assert sparse.next_skin(policy) == 1.5 * policy.skin


def test_a_successor_that_predicted_badly_still_finds_exactly_the_touching_pairs(rng):
    """Built on predictions that all went wrong (the drops were thrown elsewhere), a successor
    that takes over serves with most drops searching for themselves: the candidates still hold
    every pair that touches, as brute force finds them."""
    count, dt, gravity = 1500, 0.004, np.array([0.0, 0.0, -9.81])
    start = rng.uniform(0, 0.3, (count, 3))
    velocity = rng.normal(0, 1.0, (count, 3))
    radius = rng.uniform(0.002, 0.006, count)
    ids = np.arange(count)
    first = Neighbors(SMALL, threads=2).begin()
    first.candidates(start, velocity * dt, radius, ids)
    kept = first.kept()
    assert kept.service is not None
    kept = dataclasses.replace(kept, service=dataclasses.replace(kept.service, phase=Phase.WEARING))
    second = kept.begin()
    wrong = -velocity + rng.normal(0, 5.0, (count, 3))
    second.start(start, wrong, np.zeros(count), radius, ids, gravity, dt)  # launches the successor
    assert second.successor is not None
    second.candidates(start, velocity * dt, radius, ids)
    after = second.kept()
    assert after.successor is not None
    third = dataclasses.replace(after, successor=dataclasses.replace(after.successor, launched=SMALL.lead)).begin()
    assert third.taken_over and third.service is not None and third.service.listed is not kept.service.listed
    start3 = start + velocity * dt
    path3 = velocity * dt
    found = touching(third.candidates(start3, path3, radius, ids), start3, path3, radius)
    assert third.view is not None and len(third.view.strays) > count // 2
    expected = brute_touching(start3, path3, radius)
    assert len(expected) > 20
    assert found == expected


@pytest.mark.parametrize("threads", [1, 2])
def test_the_search_finds_every_drop_a_changed_path_can_touch(rng, threads):
    """Later contact rounds ask the search which drops lie near a path part that changed
    (from a fraction begin of the step to its end): a superset of those it can touch."""
    count = 1500
    start = rng.uniform(0, 0.3, (count, 3))
    path = rng.normal(0, 0.01, (count, 3)) + np.array([0.02, 0, -0.03])
    radius = rng.uniform(0.002, 0.006, count)
    search = Neighbors(SMALL, threads).begin()
    ids = np.arange(count)
    search.start(start, path / 0.004, np.zeros(count), radius, ids, np.zeros(3), 0.004)
    search.candidates(start, path, radius, ids)
    # 60 drops continue on new paths from fractions of the step, in new directions.
    changed = rng.choice(count, 60, replace=False)
    begin = rng.uniform(0, 1, 60)
    rate = rng.normal(0, 0.05, (60, 3))
    origin = start[changed] + begin[:, None] * path[changed] - begin[:, None] * rate
    near = search.near(*search.frame(origin, rate, begin, radius[changed]))
    found = {(int(changed[k]), int(row)) for k, row in near}
    lines_origin, lines_rate = start.copy(), path.copy()
    lines_begin = np.zeros(count)
    for k, row in enumerate(changed):
        candidates = np.column_stack([np.full(count, row), np.arange(count)])
        candidates = candidates[candidates[:, 1] != row]
        o, r, b = lines_origin.copy(), lines_rate.copy(), lines_begin.copy()
        o[row], r[row], b[row] = origin[k], rate[k], begin[k]
        candidates = np.sort(candidates, axis=1)
        touches = pairs.first_touch(candidates, o, o + r, b, radius)
        for i, j in zip(touches.i, touches.j):
            other = j if i == row else i
            assert (int(row), int(other)) in found


def test_pair_order_does_not_depend_on_how_the_search_is_cut(rng):
    points = rng.uniform(0, 1, (3000, 3))
    reach = rng.uniform(0.01, 0.03, 3000)
    whole = candidate_pairs(points, reach)
    for slabs in (2, 3, 7):
        cut = dataclasses.replace(SMALL, slabs=slabs)
        assert np.array_equal(candidate_pairs(points, reach, 2, cut), whole)
    assert (whole[:, 0] < whole[:, 1]).all()


@pytest.mark.parametrize(("crowd", "centres"), [(0.02, 500), (0.08, 500), (0.02, 40), (0.08, 40)])
def test_ball_searches_find_every_point_within_each_radius(rng, crowd, centres):
    """``within`` returns every (centre, point) pair closer than the centre's radius and none
    farther than a relative 1e-9 beyond, for centres in sparse water (nearest-neighbour
    queries, some asked again for more) and in crowded water (lists), and for no more
    centres than the probe (which ask for lists at once)."""
    points = rng.uniform(0, 1, (20000, 3))
    tree = build_tree(points)
    centre = rng.uniform(0, 1, (centres, 3))
    radius = rng.uniform(0.5, 1.5, centres) * crowd
    radius[:20] *= 4  # a few reach far: more than 8 neighbours
    k, j = within(tree, centre, radius)
    distance = vec.norm(centre[k] - points[j])
    assert (distance <= radius[k] * (1 + 1e-9)).all()
    gap = np.linalg.norm(centre[:, None, :] - points[None, :, :], axis=2)
    expected = set(zip(*np.nonzero(gap <= radius[:, None])))
    assert expected <= set(zip(k.tolist(), j.tolist())) and len(expected) > 100


@pytest.mark.parametrize("count", [1, 300, 12_000])
def test_unique_pairs_are_the_distinct_unordered_pairs_sorted_by_i_then_j(rng, count):
    """Each pair once, as (min, max), in lexicographic order, however the input held it."""
    a, b = rng.integers(0, 300, count), rng.integers(0, 300, count)
    pairs = np.column_stack([a, b])[a != b]
    expected = sorted({(min(i, j), max(i, j)) for i, j in pairs.tolist()})
    assert unique_pairs(pairs).tolist() == [list(p) for p in expected]
