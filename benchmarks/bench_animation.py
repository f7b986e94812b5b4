"""What animation costs: a scene of 100 moving solids and 50 curved emitters against the same
scene frozen (every solid resting where it starts, every rate and speed curve replaced by its
mean over its cycle, so that both hold the same water, and the direction by its first value),
and against the frozen scene ``held`` by curves and motions that never change (the machinery
of animation with the physics of the frozen scene: what animating costs by itself; moving
paddles also meet more water, which is physics, not overhead).

    python benchmarks/bench_animation.py [--steps 150] [--warm 100] [--rounds 3]

Both scenes are stepped from the same seed to ``--warm`` steps (the water fills the scene),
then ``--steps`` more are timed, alternating animated and frozen runs ``--rounds`` times (a
machine drifts by tens of percent; alternation shares the drift). Prints CPU ms per step of
each and the ratio; the bar is animated / frozen <= 1.10.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sim  # noqa: E402
from sim.curves import integral_of  # noqa: E402


def mean(curve: dict) -> float:
    """A repeating curve's mean over its cycle (its integral / its span)."""
    nozzle = {"kind": "nozzle", "position": [0, 0, 0], "rate": curve}
    spec = sim.SceneSpec.from_dict({"name": "c", "duration": 1, "dt": 0.1, "max_particles": 9999, "emitters": [nozzle]})
    keys = curve["keys"]
    return integral_of(spec.emitters[0].rate, keys[0][0], keys[-1][0]) / (keys[-1][0] - keys[0][0])


def held(value) -> dict:
    """A curve that holds ``value`` (two equal keys, smooth, repeating)."""
    return {"keys": [[0, value], [2.0, value]], "interpolation": "smooth", "ends": "repeat"}


def scene(mode: str) -> sim.SceneSpec:
    """50 jets on a 10 x 5 grid playing over 100 solids: 50 paddles turning, 25 sliding
    plates and 25 bobbing spheres (``frozen``: the same, resting, the jets steady; ``held``:
    frozen, but by curves and motions that hold still)."""
    animated = mode != "frozen"
    rng = np.random.default_rng(7)
    emitters, solids = [], []
    for k in range(50):
        x, y = -4.5 + (k % 10), -2.0 + (k // 10)
        phase = rng.uniform(0.3, 1.7)
        rate = {"keys": [[0, 200], [phase, 1500], [2.0, 200]], "interpolation": "smooth", "ends": "repeat"}
        speed = {"keys": [[0, 4.0], [phase, 6.0], [2.0, 4.0]], "interpolation": "smooth", "ends": "repeat"}
        direction = [[0, [0.1, 0.0, 1.0]], [2.0, [-0.1, 0.05, 1.0]]]
        emitters.append({
            "kind": "nozzle", "position": [x, y, 0.2], "spread_deg": 3.0,
            "rate": rate if animated else mean(rate), "speed": speed if animated else mean(speed),
            "direction": direction if animated else [0.1, 0.0, 1.0],
        })  # fmt: skip
        if mode == "held":
            emitters[-1] |= {"rate": held(mean(rate)), "speed": held(mean(speed)), "direction": held([0.1, 0.0, 1.0])}
    for k in range(50):  # paddles turning about vertical axes, above the jets
        x, y = -4.5 + (k % 10), -2.0 + (k // 10)
        motion = {"axis": [0, 0, 1], "pivot": [x, y, 0], "angular_velocity_deg": 90.0 + 3 * k}
        if mode == "held":
            motion = {"axis": [0, 0, 1], "pivot": [x, y, 0], "angle_deg": held(0.0)}
        solids.append({
            "kind": "rectangle", "center": [x + 0.2, y, 1.2], "u": [0.4, 0, 0], "v": [0, 0.1, 0.05],
            **({"motion": motion} if animated else {}),
        })  # fmt: skip
    for k in range(25):  # plates sliding to and fro
        x, y = -4.5 + 2 * (k % 5) + 0.5, -2.0 + (k // 5)
        motion = {"translate": {"keys": [[0, [0, 0, 0]], [1, [0.3, 0, 0]], [2, [0, 0, 0]]], "ends": "repeat"}}
        if mode == "held":
            motion = {"translate": held([0.0, 0.0, 0.0])}
        solids.append({
            "kind": "rectangle", "center": [x, y, 1.6], "u": [0.3, 0, 0], "v": [0, 0.3, 0],
            **({"motion": motion} if animated else {}),
        })  # fmt: skip
    for k in range(25):  # spheres bobbing
        x, y = -4.5 + 2 * (k % 5) + 1.0, -2.0 + (k // 5) + 0.5
        motion = {"translate": {"keys": [[0, [0, 0, 0]], [0.5, [0, 0, 0.3]], [1, [0, 0, 0]]],
                                "interpolation": "smooth", "ends": "repeat"}}  # fmt: skip
        if mode == "held":
            motion = {"translate": held([0.0, 0.0, 0.0])}
        sphere = {"kind": "sphere", "center": [x, y, 1.0], "radius": 0.15}
        solids.append({**sphere, **({"motion": motion} if animated else {})})
    solids.append({"kind": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "floor"})
    return sim.SceneSpec.from_dict({
        "name": "animation", "duration": 10.0, "dt": 0.004, "max_particles": 60_000, "seed": 1,
        "bounds": {"min": [-7, -5, -0.5], "max": [7, 5, 5]}, "mist": {"enabled": False},
        "materials": {"floor": {"absorb": True}}, "emitters": emitters, "solids": solids,
    })  # fmt: skip


def warmed(mode: str, warm: int) -> sim.Simulation:
    spec = scene(mode)
    rng = sim.Streams.from_seed(spec.seed)
    model, state = sim.build(spec, rng=rng)
    simulation = sim.Simulation(model, state, rng)
    for _ in range(warm):
        simulation.step()
    return simulation


def timed(simulation: sim.Simulation, steps: int) -> float:
    """CPU ms per step over ``steps`` steps of a copy (the warmed state is kept)."""
    copy = sim.Simulation(simulation.model, simulation.state.copy(), simulation.streams)
    start = time.process_time()
    for _ in range(steps):
        copy.step()
    return 1e3 * (time.process_time() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--warm", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    runs = {name: warmed(name, args.warm) for name in ("animated", "held", "frozen")}
    for name, simulation in runs.items():
        print(f"{name}: {simulation.state.water.count} drops after {args.warm} steps")
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.rounds):
        for name, simulation in runs.items():
            times[name].append(timed(simulation, args.steps))
    for name, values in times.items():
        print(f"{name:9s} " + " ".join(f"{v:7.2f}" for v in values) + f"   median {np.median(values):.2f} ms/step")
    for name in ("animated", "held"):
        ratio = np.median(times[name]) / np.median(times["frozen"])
        print(f"{name} / frozen = {ratio:.3f}")


if __name__ == "__main__":
    main()
