"""The benchmark scripts still run against the current pipeline (tiny sizes; timings not judged)."""

from __future__ import annotations

import sys

import pytest
from conftest import ROOT, SCENES

sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_cold_start
import bench_scenes
import bench_step
import profile_scenes

pytestmark = pytest.mark.slow


def test_bench_step_times_the_step_and_the_recorders():
    result = bench_step.bench_recording(3000, steps=3, threads=2, rounds=1)
    # Every step is a frame: a drop costs 28 B in the .rrd and a puff 16 B (plus, at this tiny
    # size, the fixed cost of the solids, blueprint and metadata); the MCAP is compressed.
    assert 16 < result["bytes"]["recording.rrd"] < 80 and result["bytes"]["recording.mcap"] > 5
    assert result["step_ms"] > 0 and result["recorded_ms"] > 0


def test_bench_scenes_measures_a_bundled_scene_with_and_without_recording():
    row = bench_scenes.measure(SCENES / "fountain.toml", threads=1, duration=0.2, profile=3)
    assert row["bare"] > 0 and row["recorded"] > 0 and row["mb"] > 0 and row["kb_frame"] > 0
    assert "function calls" in row["profile"]


def test_profile_scenes_splits_a_run_into_its_mechanisms():
    seconds = profile_scenes.profile(SCENES / "fountain.toml", duration=0.2, threads=1, warm=False)
    # Every part is a function of the step that ran: none is missing, and the parts of the step
    # and of the contact rounds fit inside what holds them.
    assert all(seconds[label] > 0 for label in ("step", "emission", "water motion", "contacts", "  touches"))
    assert seconds["step"] <= seconds["run"] and seconds["contacts"] <= seconds["step"]
    rounds = [seconds[label] for label, _, _ in profile_scenes.PARTS if label.startswith("  ")]
    assert sum(rounds) <= seconds["contacts"] * (1 + 1e-9)


def test_a_warm_numba_cache_compiles_nothing_where_an_empty_one_compiles_each_kernel_once(tmp_path):
    """bench_cold_start's probe counts numba's compile events: a first run on an empty cache
    compiles the kernels its steps use, and a second run on that cache loads every one of them
    (a kernel not cached on disk would compile again)."""
    scene = SCENES / "horseshoe.toml"
    short = ["duration=0.008"]  # two steps: winds, solids' pre-filters, cell counts
    _, cold = bench_cold_start.falls_run(scene, tmp_path / "cache", tmp_path / "cold", short, probe=True)
    _, warm = bench_cold_start.falls_run(scene, tmp_path / "cache", tmp_path / "warm", short, probe=True)

    def compiled(log: str) -> int:
        return int(next(line.split()[2] for line in log.splitlines() if line.startswith("COMPILED")))

    assert compiled(cold) >= 4 and compiled(warm) == 0
    assert any((tmp_path / "cache").rglob("*.nbi"))


def test_every_named_mutation_finds_its_text_once():
    # The study applies each mutation to the one place its original text stands; code that
    # moved on leaves a mutation that stops the whole study, so each must still match once.
    import named_mutations

    for name, (path, original, mutated) in named_mutations.MUTATIONS.items():
        assert (ROOT / path).read_text().count(original) == 1, name
        assert mutated != original, name
