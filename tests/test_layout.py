"""Results do not depend on how the particles are stored: every random draw belongs to a
particle (keyed by its id and the step), ties go by id, sums are exact, so a re-sort of the
rows, a thread count or a search policy moves no event."""

from __future__ import annotations

import dataclasses

import numba
import numpy as np
import pytest
from conftest import SCENES, run, scene
from test_core import BUSY

import sim
from pipeline import scenes
from sim import contacts, mist, streams

#: Random123's known-answer vectors of Philox4x32-10 (its tests/kat_vectors): counter, key, output.
PHILOX_KAT = [
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    (
        (0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344),
        (0xA4093822, 0x299F31D0),
        (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1),
    ),
]


@numba.njit
def _philox(counter, key):
    u = np.uint64
    return streams._philox(u(counter[0]), u(counter[1]), u(counter[2]), u(counter[3]), u(key[0]), u(key[1]))


@pytest.mark.parametrize(("counter", "key", "expected"), PHILOX_KAT)
def test_philox_gives_the_published_known_answers(counter, key, expected):
    words = _philox(np.array(counter, dtype=np.int64), np.array(key, dtype=np.int64))
    assert tuple(int(w) for w in words) == expected


@numba.njit
def _quantiles(p, out):
    for k in range(len(p)):
        out[k] = streams._quantile(p[k])


def test_normal_draws_are_the_normal_quantiles_of_uniform_ones(rng):
    """Normals are Wichura's AS 241 quantiles of uniforms in (0, 1): within a relative 1e-14
    of scipy's ndtri across the central region, both tails and the far tails (to p = 1e-300)."""
    from scipy.special import ndtri

    p = np.r_[rng.random(100_000), 10.0 ** -np.arange(1, 300, 7.0), 1 - 10.0 ** -np.arange(1, 16, 1.0)]
    out = np.empty_like(p)
    _quantiles(p, out)
    expected = ndtri(p)
    assert np.all(np.abs(out - expected) <= 1e-14 * np.abs(expected) + 1e-300)


def test_a_particles_draws_are_its_own_whatever_the_order_and_company(rng):
    """A draw is a function of (key, step, id, purpose): shuffling the ids, drawing for a
    subset, or for other particles alongside gives each particle the same numbers; another
    step, purpose or key gives others."""
    keyed = streams.Keyed.of(np.random.SeedSequence(7))
    ids = rng.permutation(10**6)[:3000]
    order = rng.permutation(3000)
    for draw in (keyed.uniform, keyed.normal):
        every = draw(12, ids, 5, 3)
        assert np.array_equal(draw(12, ids[order], 5, 3), every[order])
        assert np.array_equal(draw(12, ids[:10], 5, 3), every[:10])
        assert not np.array_equal(draw(13, ids, 5, 3), every)
        assert not np.array_equal(draw(12, ids, 6, 3), every)
    mean = rng.uniform(0, 30, 3000)
    counts = keyed.poisson(12, ids, 5, mean, 1000)
    assert np.array_equal(keyed.poisson(12, ids[order], 5, mean[order], 1000), counts[order])
    other = streams.Keyed.of(np.random.SeedSequence(8))
    assert not np.array_equal(other.uniform(12, ids, 5, 3), keyed.uniform(12, ids, 5, 3))
    a, b = rng.integers(0, 10**9, 500), rng.integers(0, 10**9, 500)
    assert np.array_equal(streams.pair_keys(a, b), streams.pair_keys(b, a))  # a pair's key is unordered
    assert len(np.unique(streams.pair_keys(a, b))) == 500


@pytest.mark.parametrize("mean", [0.05, 1.0, 7.0, 9.99, 10.0, 60.0, 5000.0])
def test_keyed_draws_have_their_distributions(mean):
    """200 000 draws: uniform mean 1/2 and variance 1/12, normal mean 0 and variance 1 (both
    to 5 standard errors), no correlation between a particle's components; Poisson counts of
    mean and variance ``mean`` (inversion below 10, rejection above), each capped where asked."""
    keyed = streams.Keyed.of(np.random.SeedSequence(3))
    ids = np.arange(200_000)
    error = 5 / np.sqrt(len(ids))
    uniform = keyed.uniform(4, ids, 1, 2)
    assert abs(uniform.mean() - 0.5) < error * np.sqrt(1 / 12) and abs(uniform.var() - 1 / 12) < error * 0.075
    assert uniform.min() >= 0 and uniform.max() < 1
    normal = keyed.normal(4, ids, 2, 3)
    assert np.all(np.abs(normal.mean(axis=0)) < error) and np.all(np.abs(normal.var(axis=0) - 1) < error * np.sqrt(2))
    assert abs(np.corrcoef(normal[:, 0], normal[:, 1])[0, 1]) < error
    assert abs(np.corrcoef(normal[:, 0], normal[:, 2])[0, 1]) < error
    counts = keyed.poisson(4, ids, 3, np.full(len(ids), mean), np.full(len(ids), 10**9))
    # Poisson: standard error of the mean sqrt(m / n); of the variance about m sqrt(2 / n).
    assert abs(counts.mean() - mean) < error * np.sqrt(mean) + 1e-9
    assert abs(counts.var() - mean) < error * (mean * np.sqrt(2) + np.sqrt(mean))
    capped = keyed.poisson(4, ids, 3, np.full(len(ids), mean), 2)
    assert capped.max() <= 2 and np.array_equal(capped, np.minimum(counts, 2))


def test_the_earliest_contacts_tie_by_id_not_by_row():
    """Contacts at the same moment go solids first, then by the ids involved (a pair by its
    lower id, then its higher): drop 5 touched by drops 9 and 2 at once meets 2 first; drop 7
    meets its solid before drop 4, and drop 4's pair with 8, ranked after its pair with 7,
    waits for the next round. Storing the drops in other rows changes nothing."""
    ids = np.array([9, 5, 2, 7, 4, 8])
    hit_rows, hit_time = np.array([3]), np.array([0.5])
    pairs = np.array([[0, 1], [1, 2], [3, 4], [4, 5]])  # (9, 5), (5, 2), (7, 4), (4, 8)
    pair_time = np.array([0.5, 0.5, 0.5, 0.5])
    take_hit, take_pair = contacts.earliest(hit_rows, hit_time, pairs[:, 0], pairs[:, 1], pair_time, ids)
    assert take_hit.tolist() == [True]  # drop 7's solid contact before its pair with 4
    assert take_pair.tolist() == [False, True, False, False]  # (5, 2) before (9, 5); (4, 8) waits
    for seed in range(5):
        row_of = np.random.default_rng(seed).permutation(len(ids))  # drop k stored in row row_of[k]
        moved_ids = np.empty_like(ids)
        moved_ids[row_of] = ids
        moved = contacts.earliest(
            row_of[hit_rows], hit_time, row_of[pairs[:, 0]], row_of[pairs[:, 1]], pair_time, moved_ids
        )
        assert moved[0].tolist() == take_hit.tolist() and moved[1].tolist() == take_pair.tolist()


@pytest.mark.parametrize("box", ["table", "sorted search"])
def test_cell_means_are_exact_sums_whatever_the_order_of_the_points(rng, box):
    """The water's mean velocity in a puff's cell sums integers (values times a power of two),
    so permuting the water gives the same means to the bit, in the compiled table and in the
    sorted search of a huge box; each term is rounded by at most 2^-(62 - log2(N max|v|))."""
    points = rng.uniform(0, 1, (5000, 3))
    values = rng.normal(0, 5, (5000, 3))
    query = rng.uniform(0, 1, (300, 3))
    if box == "sorted search":
        query = np.vstack([query, [[5000.0, 5000.0, 5000.0]]])  # a box of ~10^17 cells
    order = rng.permutation(5000)
    mean = mist.cell_mean(query, points, values, 0.1)
    assert np.array_equal(mist.cell_mean(query, points[order], values[order], 0.1), mean)
    cell = np.floor(points / 0.1)
    for q in range(0, 300, 30):
        same = (cell == np.floor(query[q] / 0.1)).all(axis=1)
        assert np.allclose(mean[q], values[same].mean(axis=0) if same.any() else 0.0, rtol=0, atol=1e-12)


#: Ways of running the same steps: re-sorting the rows every step or never, two threads, a
#: search whose lists, slabs and successors work on small sets, no lists at all.
LAYOUTS = {
    "every step sorted, two threads, lists": {
        "sort_interval": 1,
        "threads": 2,
        "policy": sim.SearchPolicy(parallel_points=100, list_points=100),
    },
    "never sorted, no lists": {"sort_interval": 0, "policy": sim.SearchPolicy(lists=False)},
    "sorted every 5 steps, thin skin": {
        "sort_interval": 5,
        "threads": 2,
        "policy": sim.SearchPolicy(list_points=100, skin=0.125, lead=2),
    },
}


def by_id(state: sim.State) -> dict[str, np.ndarray]:
    """Every live field of water and mist, in id order."""
    fields = {}
    for name, group in (("water", state.water), ("mist", state.mist)):
        order = np.argsort(group.live("id"))
        fields |= {f"{name}.{field}": group.live(field)[order] for field in group.FIELDS}
    return fields


def assert_same_steps(first, other) -> None:
    (state, events), (other_state, other_events) = first, other
    for k, (a, b) in enumerate(zip(events, other_events, strict=True)):
        assert dict(a.counts) == dict(b.counts), k
    fields, other_fields = by_id(state), by_id(other_state)
    for name, values in fields.items():
        assert np.array_equal(values, other_fields[name]), name


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_the_layout_of_the_rows_moves_no_event(layout):
    """A busy scene (two jets, a pool, a rock that splits drops, the O'Rourke criterion's
    random coalescence, mist by every cause, a gusting wind, a capacity that overflows)
    stepped with its rows re-sorted every step or never, on one thread or two, with any pair
    list policy: the same counts in every step and the same particles, field by field."""
    spec = scene(**{**BUSY, "max_particles": 2500, "collision": {"criterion": "orourke"}})
    _, state, events = run(spec, 150, seed=3)
    assert sum(e["overflow_emission"] for e in events) > 0 and sum(e["splits"] for e in events) > 0
    assert sum(e["coalescences"] for e in events) > 0 and sum(e["bounces"] for e in events) > 0
    _, other, other_events = run(spec, 150, seed=3, **LAYOUTS[layout])
    assert_same_steps((state, events), (other, other_events))


#: The bundled scenes' layouts: two, as far from the reference (one thread, default policy,
#: rows sorted every few steps) and from each other as :data:`LAYOUTS` goes, each knob at its
#: extreme (the busy scene above tries each of them alone).
BUNDLED_LAYOUTS = {
    "every step sorted, two threads, slabs, lists of thin skin": {
        "sort_interval": 1,
        "threads": 2,
        "policy": sim.SearchPolicy(parallel_points=100, list_points=100, skin=0.125, lead=2),
    },
    "never sorted, no lists": LAYOUTS["never sorted, no lists"],
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(path.stem for path in SCENES.glob("*.toml")))
def test_no_bundled_scene_depends_on_the_layout_of_its_rows(name):
    """Every bundled scene's first second under two far-apart layouts: the same steps."""
    spec = scenes.load(SCENES / f"{name}.toml", ("duration=1.0",)).scene
    reference = sim.Simulation.of(spec)
    events = [reference.step().events for _ in range(spec.step_count)]
    assert sum(e["impacts"] + e["bounces"] + e["coalescences"] for e in events) > 0
    for layout in BUNDLED_LAYOUTS.values():
        other = sim.Simulation.of(spec, **layout)
        other_events = [other.step().events for _ in range(spec.step_count)]
        assert_same_steps((reference.state, events), (other.state, other_events))


def test_a_policy_changes_the_work_not_the_candidates():
    """The same policy knobs reach the search: no lists means no kept service."""
    spec = scene(**BUSY)
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    simulation = sim.Simulation(model, state, sim.Streams.from_seed(0), policy=sim.SearchPolicy(lists=False))
    for _ in range(30):
        simulation.step()
    assert simulation.neighbors.service is None
    kept = sim.Simulation(
        model, state.copy(), sim.Streams.from_seed(0), policy=dataclasses.replace(sim.SearchPolicy(), list_points=10)
    )
    for _ in range(30):
        kept.step()
    assert kept.neighbors.service is not None


def ties(order: np.ndarray):
    """A scene of exact ties, its drops stored in ``order``: rows of identical drops meeting
    head-on at the same moment (blobs of equal masses), triples whose middle drop is met by
    both neighbours at once (which pair goes first is a tie), and a row of drops striking a
    plate at once, fast enough to split (several splits in one round). Each drop keeps its
    id wherever it is stored."""
    spec = scene(
        duration=0.2,
        max_particles=400,
        physics={"gravity": [0, 0, 0], "drag": False},
        collision={"bounce_speed": 1.0, "restitution": 0.5},
        mist={"enabled": False},
        materials={"plate": {"split_speed": 3.0, "roughness": 0.0, "restitution": "constant"}},
        solids=[{"kind": "plane", "point": [0, 0, -0.05], "normal": [0, 0, 1], "material": "plate"}],
    )
    position, velocity = [], []
    for k in range(10):
        x = 0.05 * k
        position += [[x, -0.01, 0.2], [x, 0.01, 0.2]]  # a pair closing at 0.4 m/s: coalescence
        velocity += [[0, 0.2, 0], [0, -0.2, 0]]
        position += [[x, -0.012, 0.5], [x, 0.0, 0.5], [x, 0.012, 0.5]]  # a triple, met at once
        velocity += [[0, 3.0, 0], [0, 0, 0], [0, -3.0, 0]]
        position += [[x, 0.0, -0.04]]  # a drop striking the plate at 5 m/s: it splits
        velocity += [[0, 0, -5.0]]
    model, state = sim.build(spec, rng=np.random.default_rng(0))
    state = sim.spawn_water(model, state, np.array(position), np.array(velocity), 3e-3)
    state.water.reorder(order)
    simulation = sim.Simulation(model, state, sim.Streams.from_seed(4), sort_interval=0)
    events = [simulation.step().events for _ in range(spec.step_count)]
    return simulation.state, events


def test_exact_ties_are_broken_by_id_whatever_the_rows():
    """Exact ties everywhere (equal masses, equal moments, several splits in one round): the
    same blobs, children and ids whichever rows the drops are stored in."""
    count = 60
    state, events = ties(np.arange(count))
    assert sum(e["coalescences"] for e in events) >= 10 and sum(e["bounces"] for e in events) >= 10
    assert max(e["splits"] for e in events) >= 5  # splits in one step
    for seed in (1, 2):
        shuffled = np.random.default_rng(seed).permutation(count)
        assert_same_steps((state, events), ties(shuffled))
