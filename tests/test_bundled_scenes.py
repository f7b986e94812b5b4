"""Every bundled scene validates, runs headless and shows the events it is designed to show."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SCENES

import sim
import sim.events
from pipeline import scenes
from sim.curves import integral_of

#: End-to-end: real runs of bundled scenes and the CLI (``pytest -m 'not slow'`` skips them).
pytestmark = pytest.mark.slow

BUNDLED = sorted(p.stem for p in SCENES.glob("*.toml"))

#: Scenes tested over their first seconds only, which show everything they are designed to
#: show, several times over: the horseshoe's last second is its pool's spray at full strength
#: (two thirds of the whole run's time), the cascade's last 0.75 s more of the same splashes;
#: the obstacle has split 2 000 drops by 1.25 s (500 asked), the fountain coalesced 2 100 by
#: 1.5 s (1 000 asked), and the show's 3.5 s run into its curves' second cycle. ``falls check
#: scenes/`` (CI) runs every scene whole against its baseline, its capacity counts included.
SHORTENED = {"horseshoe": 2.0, "cascade": 2.25, "obstacle": 1.25, "fountain": 1.5, "fountain_show": 3.5}


def simulate(name: str) -> dict:
    """The scene's run (its whole duration, or its :data:`SHORTENED` one), stepped as a run
    steps it (:class:`sim.Simulation`: its pair lists kept between steps; the events are those
    of bare steps, only sooner)."""
    overrides = (f"duration={SHORTENED[name]}",) if name in SHORTENED else ()
    spec = scenes.load(SCENES / f"{name}.toml", overrides).scene
    rng = np.random.default_rng(spec.seed)
    model, state = sim.build(spec, rng=rng)
    totals: dict[str, float] = {}
    impacts_by_solid = np.zeros(model.solids.count, dtype=int)
    simulation = sim.Simulation(model, state, rng)
    for _ in range(spec.step_count):
        result = simulation.step()
        state = result.state
        for key, value in sim.step_statistics(state, result.events).items():
            totals[key] = totals.get(key, 0) + value
        impacts_by_solid += np.bincount(result.events.impacts.solid, minlength=model.solids.count)
    return {"totals": totals, "state": state, "model": model, "impacts_by_solid": impacts_by_solid}


@pytest.fixture(scope="module", params=BUNDLED)
def outcome(request):
    return request.param, simulate(request.param)


def test_the_three_paper_scenes_and_two_more_ship():
    assert {"fountain", "obstacle", "horseshoe"} <= set(BUNDLED)
    assert len(BUNDLED) >= 5


def test_bundled_scene_runs_and_conserves_mass(outcome):
    name, result = outcome
    ledger = result["state"].mass_ledger()
    assert ledger["emitted"] > 0
    assert ledger["water"] + ledger["mist"] + ledger["removed"] == pytest.approx(ledger["emitted"], rel=1e-12)
    totals = result["totals"]
    assert totals["impacts"] > 0, name
    assert sum(totals[n] for n in sim.events.names(group="overflow")) == 0, f"{name} hit its capacity"


EXPECTED = {
    "fountain": lambda t, r: t["coalescences"] > 1000 and t["merged"] > 1000 and t["impacts_absorbed"] > 0,
    "obstacle": lambda t, r: t["splits"] > 500 and t["mist_split"] > 0 and t["mist_impact"] > 0,
    "horseshoe": lambda t, r: (
        all(t[f"mist_{c.name.lower()}"] > 0 for c in sim.MistCause)
        and t["splits"] > 0
        and t["splashes"] > 1000
        and t["foam_born"] > 1000
    ),
    "cascade": lambda t, r: all(r["impacts_by_solid"][:3] > 100) and t["splits"] > 0 and t["splashes"] > 100,
    # Rain on a pond: most bubbles are the regular entrainment of the drizzle, and they ring.
    "pond": lambda t, r: (
        t["bubbles_regular"] > 1000
        and t["bubbles_regular"] > 0.5 * t["bubbles_born"]
        and t["foam_born"] > 0
        and r["state"].pools[0].energy > 0
    ),
    "veil": lambda t, r: t["mist_speed"] > 0 and t["removed_bounds"] > 0,
    # Six jets on repeating rate curves: the run launches each curve's integral (the carry keeps
    # each emitter within one drop of it), and they splash into the pool.
    "fountain_show": lambda t, r: (
        abs(t["emitted"] - launched_by_curves(r["model"].spec)) <= len(r["model"].spec.emitters)
        and t["splashes"] > 1000
        and t["foam_born"] > 1000
    ),
    # The sheet falls at x = 0.25 m onto the turning wheel, which lifts it and flings it back
    # over its top: water that reaches x < -0.3 m went there on the paddles.
    "water_wheel": lambda t, r: (
        r["impacts_by_solid"][0] > 5000
        and np.sum(r["state"].water.position[: r["state"].water.count, 0] < -0.3) > 100
        and t["impacts_absorbed"] > 1000
    ),
    # The rock read from terrain/gorge.obj is struck all along, and the water reaches the pool.
    "gorge": lambda t, r: r["impacts_by_solid"][0] > 1000 and t["impacts_absorbed"] > 100 and t["splits"] > 0,
}


def launched_by_curves(spec: sim.SceneSpec) -> float:
    """Drops the emitters owe over the run: each rate's integral over its window."""
    return sum(integral_of(e.rate, e.start, min(e.stop, spec.duration)) for e in spec.emitters)


def test_bundled_scene_shows_what_it_is_designed_to_show(outcome):
    name, result = outcome
    check = EXPECTED.get(name)
    assert check is not None, f"add an expectation for scene {name}"
    assert check(result["totals"], result), {k: v for k, v in result["totals"].items() if isinstance(v, int)}


def test_veil_wind_blows_sparse_drops_further_than_the_dense_sheet():
    spec = scenes.load(SCENES / "veil.toml").scene
    rng = np.random.default_rng(spec.seed)
    model, state = sim.build(spec, rng=rng)
    simulation = sim.Simulation(model, state, rng)
    simulation.run(300)
    water = simulation.state.water
    fallen = water.live("position")[:, 2] < 6.0
    drift = water.live("position")[fallen, 1]
    # The wind is +y: the front of the drift distribution is far ahead of the sheet's middle.
    assert np.percentile(drift, 98) > 3 * max(np.median(drift), 0.05)
