"""Recorded frames (pipeline.frames): the frame schedule, the particle subset, streak arrows."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import scene, spawn

import sim
from pipeline import frames
from pipeline.scenes import ArrowSpan, RecordingSpec


@pytest.mark.parametrize(("dt", "fps"), [(0.004, 60.0), (0.001, 24.0), (0.002, 50.0), (1 / 300, 60.0)])
def test_one_frame_per_frame_interval_of_simulated_time(dt, fps):
    # Over T = 3 s a frame opens every 1/fps s: 1 + floor(T fps) frames (the first step and one
    # per crossed frame time); each sits on the first step at or past its time.
    steps = round(3.0 / dt)
    chosen = np.flatnonzero(frames.frame_steps(steps, dt, fps))
    assert chosen[0] == 0 and chosen[-1] == steps - 1
    assert len(chosen) == 1 + round(3.0 * fps)
    ends = (chosen[1:] + 1) * dt
    assert np.all(np.diff(np.floor(ends * fps + 1e-9)) >= 1)  # one frame per interval
    assert np.all((ends - dt) * fps < np.floor(ends * fps + 1e-9) + 1e-9)  # the first step of it


def test_water_and_mist_keep_their_own_frame_rates():
    framer = frames.Framer(RecordingSpec(fps=60.0, mist_fps=30.0), 250, 0.004)
    assert framer.water_frames.sum() == 61 and framer.mist_frames.sum() == 31
    _, state = drops(10)
    drawings = [framer.draw(k, state) for k in range(250)]
    assert sum(d is not None and d.water is not None for d in drawings) == 61
    assert sum(d is not None and d.mist is not None for d in drawings) == 31
    assert all(
        (d is None) == (not framer.water_frames[k] and not framer.mist_frames[k]) for k, d in enumerate(drawings)
    )


def test_at_or_above_the_step_rate_every_step_is_a_frame():
    assert frames.frame_steps(100, 0.004, 250.0).all() and frames.frame_steps(100, 0.004, 1000.0).all()
    assert frames.frame_steps(0, 0.004, 60.0).shape == (0,)


def test_the_id_hash_is_uniform_and_fixed():
    ids = np.arange(200_000)
    u = frames.unit_hash(ids)
    assert np.array_equal(u, frames.unit_hash(ids.copy())) and u.min() >= 0 and u.max() < 1
    counts, _ = np.histogram(u, bins=10, range=(0, 1))
    # Binomial(200k, 0.1) per bin: s.d. ~134; 5 s.d. bounds.
    assert np.all(np.abs(counts - 20_000) < 5 * 134)
    assert abs(np.corrcoef(u[:-1], u[1:])[0, 1]) < 0.01  # neighbouring ids are unrelated


def drops(count: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    spec = scene(max_particles=count)
    model, state = spawn(spec, rng.uniform(-1, 1, (count, 3)), rng.normal(0, 1, (count, 3)), 1e-3)
    return model, state


def test_the_subset_keeps_ids_by_stride_fraction_and_region():
    _, state = drops(20_000)
    water = state.water
    every = frames.subset(water, RecordingSpec())
    assert np.array_equal(every, np.arange(water.count))
    stride = frames.subset(water, RecordingSpec(stride=4))
    assert np.all(water.id[stride] % 4 == 0) and len(stride) == np.count_nonzero(water.id[: water.count] % 4 == 0)
    half = frames.subset(water, RecordingSpec(fraction=0.25))
    assert abs(len(half) - 5000) < 5 * np.sqrt(20_000 * 0.25 * 0.75)
    boxed = frames.subset(water, RecordingSpec(region_min=(0.0, -1.0, -1.0), region_max=(0.5, 1.0, 0.0)))
    inside = (water.position[: water.count, 0] >= 0) & (water.position[: water.count, 0] <= 0.5)
    inside &= water.position[: water.count, 2] <= 0
    assert np.array_equal(boxed, np.flatnonzero(inside))
    # The choice follows ids, not rows: reordering the drops keeps the same drops.
    shuffled = water.copy(order=np.random.default_rng(1).permutation(water.count))
    assert set(shuffled.id[frames.subset(shuffled, RecordingSpec(fraction=0.25))]) == set(water.id[half])


def test_frame_arrows_span_the_path_since_the_previous_frame():
    # A drop at constant velocity v drawn every k steps: its streak is v k dt, its step arrow v dt.
    spec = scene(dt=0.004, physics={"drag": False, "gravity": [0, 0, 0]}, max_particles=10)
    model, state = spawn(spec, [[0, 0, 0], [1, 0, 0]], [[1.0, 0, 0], [0, 2.0, 0]], 1e-3)
    streaks = frames.Framer(RecordingSpec(fps=50.0, mist_fps=50.0, arrows=ArrowSpan.FRAME), 40, spec.dt)
    steps = frames.Framer(RecordingSpec(fps=50.0, mist_fps=50.0), 40, spec.dt)
    rng = np.random.default_rng(0)
    drawn = []
    for index in range(40):
        state = sim.step(model, state, spec.dt, rng=rng).state
        streak, step = streaks.draw(index, state), steps.draw(index, state)
        assert (streak is None) == (step is None)
        if streak is not None:
            drawn.append((index, streak.water, step.water))
    assert [index for index, *_ in drawn] == [0, 4, 9, 14, 19, 24, 29, 34, 39]
    velocity = np.array([[1.0, 0, 0], [0, 2.0, 0]])
    for (before, *_), (index, streak, step) in itertools.pairwise(drawn):
        # Rows may be re-sorted between steps: compare the sorted arrow lengths.
        assert np.allclose(np.sort(np.abs(step.arrow).sum(1)), np.sort(np.abs(velocity * spec.dt).sum(1)), atol=1e-7)
        span = (index - before) * spec.dt
        assert np.allclose(np.sort(np.abs(streak.arrow).sum(1)), np.sort(np.abs(velocity * span).sum(1)), atol=1e-6)


def test_the_largest_recording_is_every_frame_full_to_capacity():
    # bytes <= frames x capacity x bytes a particle, per file; a stride of 4 a quarter of it.
    spec = scene(duration=1.0, dt=0.004, max_particles=1000, mist={"max_particles": 3000})
    rec = RecordingSpec(fps=60.0, mist_fps=30.0)
    per = frames.BYTES_PER_PARTICLE
    both = 61 * 1000 * (per["rrd"]["water"] + per["mcap"]["water"]) + 31 * 3000 * (
        per["rrd"]["mist"] + per["mcap"]["mist"]
    )
    assert frames.largest_recording(rec, spec) == both
    assert frames.largest_recording(RecordingSpec(fps=60.0, mist_fps=30.0, stride=4), spec) == both // 4
    only_rrd = 61 * 1000 * per["rrd"]["water"] + 31 * 3000 * per["rrd"]["mist"]
    assert frames.largest_recording(rec, spec, ("rerun", "audio")) == only_rrd
    assert frames.largest_recording(rec, spec, ("audio",)) == 0
