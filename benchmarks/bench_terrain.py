"""Time the impact test against terrain meshes of growing triangle counts over the same area.

    python benchmarks/bench_terrain.py [--drops 20000] [--triangles 1000 10000 100000]

A rough 4 x 4 m heightfield is triangulated at each count and given to the model as a mesh
(``kind = "mesh"``, as a mesh file would be); ``drops`` drops 0-5 cm above it move 2 cm down
and sideways in one step. Prints the time of one earliest-hit search (the solids part of a
contact round) and one mist near-surface test, and the candidate-free cost of an empty
search for comparison.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import sim
from sim import solids


def terrain(triangles: int, rng: np.random.Generator) -> dict:
    side = max(2, round(float(np.sqrt(triangles / 2)))) + 1
    x, y = np.meshgrid(np.linspace(-2, 2, side), np.linspace(-2, 2, side))
    z = 0.3 * np.sin(1.7 * x) * np.cos(1.3 * y) + rng.normal(0, 0.01, x.shape)
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    index = np.arange(x.size).reshape(x.shape)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return {"kind": "mesh", "vertices": vertices.tolist(), "triangles": faces.tolist()}


def best_of(work, rounds: int = 7) -> float:
    times = []
    for _ in range(rounds):
        begin = time.perf_counter()
        work()
        times.append(time.perf_counter() - begin)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--drops", type=int, default=20_000)
    parser.add_argument("--triangles", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    args = parser.parse_args()
    print(f"{'triangles':>10} {'first hits ms':>14} {'near surface ms':>16} {'hits':>7}")
    for count in args.triangles:
        rng = np.random.default_rng(1)
        data = {"name": "t", "duration": 1, "dt": 0.004, "max_particles": 10, "solids": [terrain(count, rng)]}
        model, _ = sim.build(sim.SceneSpec.from_dict(data), rng=rng)
        group = model.solids.triangle_groups[0]
        xy = rng.uniform(-1.9, 1.9, (args.drops, 2))
        z = 0.3 * np.sin(1.7 * xy[:, 0]) * np.cos(1.3 * xy[:, 1]) + rng.uniform(0.0, 0.05, args.drops)
        start = np.column_stack([xy, z])
        path = np.tile([0.01, 0.005, -0.02], (args.drops, 1))
        radius = np.full(args.drops, 1.5e-3)
        reach = np.full(args.drops, 0.01)
        solids.first_hits(model.solids, start, path, radius)  # compile and warm up
        hits = len(solids.first_hits(model.solids, start, path, radius).rows)
        first = best_of(lambda s=model.solids, a=(start, path, radius): solids.first_hits(s, *a))
        near = best_of(lambda s=model.solids, a=(start, reach): solids.near_surface(s, *a))
        print(f"{len(group.a):>10} {1e3 * first:>14.1f} {1e3 * near:>16.1f} {hits:>7}")


if __name__ == "__main__":
    main()
