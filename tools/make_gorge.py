"""Write scenes/terrain/gorge.obj, the rock of the bundled gorge scene: a ledge that breaks
into three rough, tilted shelves down to a plunge pool (a 40 x 20 grid of heights with seeded
noise, 1 482 triangles), as a terrain tool would export it.

    python tools/make_gorge.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

OUT = Path(__file__).resolve().parents[1] / "scenes" / "terrain" / "gorge.obj"


def heights(x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Shelves at 2.2, 1.4 and 0.6 m stepping down along +x, each tilted 20 degrees toward
    the fall, with a rim of boulder-sized bumps (seeded noise, smoothed)."""
    shelf = np.clip(np.floor(x / 0.9), 0, 2)
    top = 2.2 - 0.8 * shelf
    z = top - np.tan(np.radians(20)) * (x - 0.9 * shelf)
    noise = rng.normal(0.0, 0.05, x.shape)
    kernel = np.ones((3, 3)) / 9.0
    padded = np.pad(noise, 1, mode="edge")
    smooth = sum(padded[i : i + x.shape[0], j : j + x.shape[1]] * kernel[i, j] for i in range(3) for j in range(3))
    return z + 3.0 * smooth - 0.1 * (np.abs(y) / 1.3) ** 4


def main() -> None:
    rng = np.random.default_rng(7)
    xs, ys = np.linspace(0.05, 2.75, 40), np.linspace(-1.3, 1.3, 20)
    x, y = np.meshgrid(xs, ys)
    z = heights(x, y, rng)
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    index = np.arange(x.size).reshape(x.shape)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    OUT.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(vertices=np.round(vertices, 4), faces=faces, process=False).export(OUT)
    print(f"{OUT}: {len(vertices)} vertices, {len(faces)} triangles")


if __name__ == "__main__":
    main()
