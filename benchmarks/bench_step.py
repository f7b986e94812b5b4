"""Time the full step on a dense falling sheet at 10k, 100k and 1M live particles.

    python benchmarks/bench_step.py [--sizes 10000 100000 1000000] [--steps 30] [--threads 2] [--record]

Prints particle-steps per second (over all steps: rebuilds of the pair list included), the
mean and best step, and peak memory per particle. A sheet of 3 mm drops (spacing
~1 cm, all physics on: drag, a shielded wind, collisions, a pool, mist) is pre-filled, then
stepped (6 steps untimed first: a run's first pair lists and their successors, as in any run
of more than a few steps). With --record the Rerun and MCAP sinks are attached and their cost reported.
--threads 1 runs the step on one thread. Steps run through :class:`sim.Simulation`, which
donates its state as ``falls run``'s does; --copy times steps that copy it instead.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

import sim
from pipeline.frames import Framer
from pipeline.memory import retain_freed_memory
from pipeline.scenes import AudioSpec, RecordingSpec, RunSpec
from pipeline.sinks.base import RunContext, StepFrame
from pipeline.sinks.mcap import McapSink
from pipeline.sinks.rerun import RerunSink

SPACING = 0.01  # m between neighbouring drops in the face of the sheet
WARM_UP = 6  # steps before timing (a run's first lists and their successors)


def sheet_size(particles: int) -> tuple[float, float]:
    """Width and height (m) of a sheet 3x wider than tall holding ``particles`` drops."""
    height = np.sqrt(particles * SPACING**2 / 3.0)
    return 3.0 * height, height


def sheet_scene(particles: int) -> sim.SceneSpec:
    width, height = sheet_size(particles)
    return sim.SceneSpec.from_dict(
        {
            "name": "bench_sheet",
            "duration": 10.0,
            "dt": 0.004,
            "max_particles": int(particles * 1.2),
            "seed": 1,
            "bounds": {"min": [-1.0, -1.0, -0.5], "max": [width + 1.0, 1.0, height + 2.0]},
            "collision": {"bounce_speed": 1.0},
            "mist": {"max_particles": max(1000, particles // 5)},
            "materials": {"pool": {"absorb": True}},
            "solids": [{"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "pool"}],
            "winds": [{"kind": "uniform", "direction": [0, 1, 0], "speed": 3.0}],
        }
    )


def prefill(model: sim.Model, state: sim.State, particles: int, rng: np.random.Generator) -> sim.State:
    width, height = sheet_size(particles)
    position = np.column_stack(
        [rng.uniform(0, width, particles), rng.normal(0, 0.02, particles), 0.5 + rng.uniform(0, height, particles)]
    )
    velocity = np.column_stack([np.zeros(particles), rng.normal(0, 0.05, particles), rng.normal(-4.0, 0.3, particles)])
    radius = np.clip(rng.lognormal(np.log(1.5e-3), 0.2, particles), 4e-4, 4e-3)
    return sim.spawn_water(model, state, position, velocity, radius)


def state_bytes(state: sim.State, neighbors: sim.Neighbors) -> int:
    """Bytes held between steps (allocated before tracing started): the particle arrays and
    the pair list the next step may reuse (its points, pairs, id index and trees' arrays)."""
    held = sum(getattr(group, name).nbytes for group in (state.water, state.mist) for name in sim.Particles.FIELDS)
    listed = None if neighbors.service is None else neighbors.service.listed
    if listed is not None:
        held += listed.points.nbytes + listed.pairs.nbytes + listed.ids.nbytes
        index = listed.__dict__.get("index", (0, None, None))  # a list without skin builds it only if asked
        held += sum(a.nbytes for a in index[1:] if a is not None)
        for tree in (part.tree for part in listed.parts if part.tree is not None):
            # A tree over all the list's points holds them, not a copy (see sim.search.search_points).
            held += tree.indices.nbytes + (0 if np.shares_memory(tree.data, listed.points) else tree.data.nbytes)
    return held


def bench(particles: int, steps: int, threads: int, donate: bool = True) -> dict:
    rng = np.random.default_rng(1)
    spec = sheet_scene(particles)
    model, state = sim.build(spec, rng=rng)
    state = prefill(model, state, particles, rng)
    simulation = sim.Simulation(model, state, rng, threads=threads, donate=donate)
    # Warm-up: a run's first steps build its first pair lists and start their successors.
    for _ in range(WARM_UP):
        simulation.step()
    live, times = [], []
    cpu_begin = time.process_time()
    for _ in range(steps):
        live.append(simulation.state.water.count + simulation.state.mist.count)
        begin = time.perf_counter()
        simulation.step()
        times.append(time.perf_counter() - begin)
    # All steps count: the pair list is rebuilt every few steps, so a median step would hide
    # the rebuilds (this shared 2-core VM drifts by +-30 %, so compare runs alternately).
    step_time = float(np.mean(times))
    cpu_time = (time.process_time() - cpu_begin) / steps
    # Peak memory of one more step (tracemalloc slows numpy down, so it is not timed).
    tracemalloc.start()
    held = tracemalloc.get_traced_memory()[0]
    simulation.step()
    peak = tracemalloc.get_traced_memory()[1] - held
    tracemalloc.stop()
    return {
        "particles": particles,
        "rate": float(np.mean(live)) / step_time,
        "step_ms": 1e3 * step_time,
        "best_ms": 1e3 * min(times),
        "cpu_ms": 1e3 * cpu_time,
        "bytes_per_particle": (peak + state_bytes(simulation.state, simulation.neighbors)) / particles,
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def bench_recording(particles: int, steps: int, threads: int, rounds: int = 5) -> dict:
    """Wall time of ``steps`` steps without sinks, then with the .rrd + MCAP sinks (including
    their background work and closing), from the same state; and bytes per particle-step."""
    rng = np.random.default_rng(1)
    spec = sheet_scene(particles)
    model, start = sim.build(spec, rng=rng)
    start = prefill(model, start, particles, rng)
    every_step = RecordingSpec(fps=1.0 / spec.dt, mist_fps=1.0 / spec.dt)  # each step a frame: bytes a frame
    run = RunSpec(spec, every_step, AudioSpec(), "bench", "")

    def simulate(sinks) -> tuple[float, int]:
        live, seen = 0, set()
        # The start state serves every round: the simulation steps a copy of it.
        simulation = sim.Simulation(model, start.copy(), np.random.default_rng(2), threads=threads)
        framer = Framer(every_step, steps, spec.dt)
        begin = time.perf_counter()
        for index in range(steps):
            result = simulation.step()
            state = result.state
            live += state.water.count + state.mist.count
            frame = StepFrame.of(index, result, framer.draw(index, state) if sinks else None, seen, model)
            for sink in sinks:
                sink.write(frame)
        for sink in sinks:
            sink.close("completed")
        return time.perf_counter() - begin, live

    # Alternate bare and recorded runs and take medians: this shared VM's speed drifts by
    # +-30% over seconds, which swamps a single before/after comparison.
    bare_times, recorded_times, ratios = [], [], []
    for _ in range(rounds):
        bare, _ = simulate([])
        with tempfile.TemporaryDirectory() as folder:
            context = RunContext(run, model, 1, Path(folder), "bench", "bench", {"scene": spec.name})
            sinks = [RerunSink(), McapSink()]
            for sink in sinks:
                sink.open(context)
            recorded, live = simulate(sinks)
            sizes = {name: path.stat().st_size for name, path in context.files.items()}
        bare_times.append(bare)
        recorded_times.append(recorded)
        ratios.append(recorded / bare)
    return {
        "particles": particles,
        "step_ms": 1e3 * float(np.median(bare_times)) / steps,
        "recorded_ms": 1e3 * float(np.median(recorded_times)) / steps,
        "overhead": float(np.median(ratios)) - 1.0,
        "bytes": {name: size / live for name, size in sizes.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--record", action="store_true", help="also time the .rrd and MCAP sinks")
    parser.add_argument(
        "--default-malloc", action="store_true", help="leave glibc's allocator as it is (falls run tunes it)"
    )
    parser.add_argument("--threads", type=int, default=2, help="threads the step runs on")
    parser.add_argument("--copy", action="store_true", help="steps copy their input state (no donation)")
    args = parser.parse_args()
    if not args.default_malloc:
        retain_freed_memory()
    if args.record:
        print(f"{'particles':>10} {'bare ms':>8} {'recorded ms':>12} {'overhead':>9}  bytes per particle-step")
        for size in args.sizes:
            r = bench_recording(size, args.steps, args.threads)
            files = ", ".join(f"{name} {value:.1f}" for name, value in r["bytes"].items())
            print(
                f"{r['particles']:>10} {r['step_ms']:>8.1f} {r['recorded_ms']:>12.1f}"
                f" {100 * r['overhead']:>8.0f}%  {files}"
            )
        return
    print(f"{'particles':>10} {'M p-steps/s':>12} {'mean ms':>10} {'best ms':>8} {'CPU ms':>7} {'peak B/particle':>16}")
    for size in args.sizes:
        r = bench(size, args.steps, args.threads, donate=not args.copy)
        print(
            f"{r['particles']:>10} {r['rate'] / 1e6:>12.2f} {r['step_ms']:>10.1f} {r['best_ms']:>8.1f}"
            f" {r['cpu_ms']:>7.1f} {r['bytes_per_particle']:>16.0f}"
        )


if __name__ == "__main__":
    main()
