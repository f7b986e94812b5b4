"""Winds and the paper's density shielding (sim.wind)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import quiet, run, scene, spawn

import sim
from sim import wind


def compiled(**fields) -> wind.Wind:
    spec = sim.SceneSpec.from_dict({"name": "x", "duration": 1, "dt": 0.01, "max_particles": 1, "winds": [fields]})
    return wind.compile_wind(spec.winds[0], 1.0, rng=np.random.default_rng(0))


@pytest.mark.parametrize(
    ("law", "expected"),
    [("rational", 1 / (1 + 8 / 4.0)), ("exponential", np.exp(-8 / 4.0)), ("none", 1.0)],
)
def test_shield_factor_follows_the_chosen_law(law, expected):
    # Nine drops in one cell: n = 8 neighbours each; rational 1 / (1 + n / count),
    # exponential exp(-n / count), none 1.
    points = np.zeros((9, 3))
    assert np.allclose(wind.shield_factor(compiled(shield_law=law, shield_count=4.0), points), expected)


def test_shield_cells_are_patches_across_the_wind():
    # Cells are shield_depth deep along the wind and shield_width wide across it: two drops
    # 3 cm apart across a wind with 5 cm cells share a cell, 3 cm apart along it with 2 cm
    # cells do not.
    along = compiled(direction=[1, 0, 0], shield_width=0.05, shield_depth=0.02)
    across = np.array([[0.001, 0.001, 0.001], [0.001, 0.031, 0.001]])
    behind = np.array([[0.001, 0.001, 0.001], [0.031, 0.001, 0.001]])
    assert np.allclose(wind.shield_factor(along, across), 1 / (1 + 1 / 4.0))
    assert np.allclose(wind.shield_factor(along, behind), 1.0)


def test_dense_water_masks_the_wind_and_a_lone_drop_is_blown_away():
    wind_spec = {"direction": [1, 0, 0], "speed": 8.0, "shield_width": 0.05, "shield_depth": 0.02, "shield_count": 4}
    spec = quiet(winds=[wind_spec], physics={"gravity": [0, 0, 0]})
    # A 7 x 7 sheet (1 cm spacing) facing the wind, and a lone drop 1 m away.
    grid = np.stack(np.meshgrid(np.arange(7) * 0.01 + 0.0025, np.arange(7) * 0.01 + 0.0025), -1).reshape(-1, 2)
    sheet = np.column_stack([np.full(len(grid), 0.001), grid])
    model, state = spawn(spec, np.vstack([sheet, [[0.001, 1.0, 1.0]]]), np.zeros((50, 3)), 1e-3)
    _, state, _ = run(spec, 50, state, model)
    sheet_drift = state.water.position[:49, 0].mean()
    lone_drift = state.water.position[49, 0]
    assert lone_drift > 3 * sheet_drift > 0


def test_gusts_vary_smoothly_and_stay_within_their_amplitude():
    spec = scene(winds=[{"kind": "gust", "speed": 10.0, "gust": 0.5, "gust_period": 0.5}], duration=5.0)
    model, _ = sim.build(spec, rng=np.random.default_rng(4))
    times = np.linspace(0, 5, 2001)
    factors = np.array([wind.gust_factor(model.winds[0], t) for t in times])
    assert factors.min() >= 0.5 - 1e-12 and factors.max() <= 1.5 + 1e-12
    assert factors.std() > 0.05
    assert np.abs(np.diff(factors)).max() < 0.02  # no jumps between 2.5 ms samples
    # At t = j x gust_period the factor is exactly 1 + gust x knot j (the knots are a period apart).
    knots = model.winds[0].gust_knots
    assert np.allclose([wind.gust_factor(model.winds[0], 0.5 * j) for j in range(8)], 1.0 + 0.5 * knots[:8])
    # The air moves at speed x the gust factor, along the wind (checked where the gust is strong).
    strong = times[np.argmax(np.abs(factors - 1.0))]
    air = wind.air_velocity(model.winds, np.zeros((1, 3)), strong, shielded=False)
    assert abs(wind.gust_factor(model.winds[0], strong) - 1.0) > 0.2
    assert np.allclose(air, [[10.0 * wind.gust_factor(model.winds[0], strong), 0, 0]])


def test_region_wind_acts_only_inside_its_box_and_fades_at_its_faces():
    sharp = compiled(kind="region", direction=[0, 0, 1], speed=2.0, region_min=[0, 0, 0], region_max=[1, 1, 1])
    inside_outside = wind.wind_velocity(sharp, np.array([[0.5, 0.5, 0.5], [2.0, 0.5, 0.5]]), 0.0)
    assert np.allclose(inside_outside, [[0, 0, 2.0], [0, 0, 0]])
    # With a falloff of 0.2 m the weight is the product over axes of min(distance to the
    # nearer face / 0.2, 1).
    soft = compiled(
        kind="region", direction=[0, 0, 1], speed=2.0, region_min=[1, 1, 1], region_max=[2, 2, 2], falloff=0.2
    )
    points = np.array([[1.05, 1.5, 1.5], [1.5, 1.5, 1.5], [1.5, 1.9, 1.05], [0.9, 1.5, 1.5]])
    faded = wind.wind_velocity(soft, points, 0.0)
    assert np.allclose(faded[:, 2], 2.0 * np.array([0.25, 1.0, 0.5 * 0.25, 0.0]))


def test_several_winds_add_up():
    winds = (compiled(direction=[1, 0, 0], speed=3.0), compiled(direction=[0, 1, 0], speed=4.0))
    total = wind.air_velocity(winds, np.array([[0.0, 0, 0], [5, 5, 5]]), 0.0, shielded=False)
    assert np.allclose(total, [[3.0, 4.0, 0.0]] * 2)
