"""The benchmark scripts still run against the current pipeline (tiny sizes; timings not judged)."""

from __future__ import annotations

import sys

import pytest
from conftest import ROOT, SCENES

sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_scenes
import bench_step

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
