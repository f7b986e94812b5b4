"""Parameter sweeps: the Cartesian product of ``--set path=v1,v2,...`` lists, times seeds."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np

from pipeline import scenes
from pipeline.batch import Member


def split_values(text: str) -> list[str]:
    """``"0,5,10"`` -> ``["0", "5", "10"]``; commas inside brackets or quotes do not split
    (``"[0,0,1],[1,0,0]"`` is two vectors)."""
    values, depth, quote, current = [], 0, "", []
    for char in text:
        if quote:
            quote = "" if char == quote else quote
        elif char in "\"'":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            values.append("".join(current).strip())
            current = []
            continue
        current.append(char)
    values.append("".join(current).strip())
    if any(not v for v in values):
        raise scenes.SceneError("--set", text, "empty value in the list")
    return values


def parse_axes(items: list[str]) -> list[tuple[str, list[str]]]:
    """``["a.b=1,2", "c=x"]`` -> ``[("a.b", ["1", "2"]), ("c", ["x"])]``."""
    axes = []
    for item in items:
        path, text = scenes.split_override(item)
        if any(path == existing for existing, _ in axes):
            raise scenes.SceneError("--set", path, "given twice")
        axes.append((path, split_values(text)))
    return axes


def member_seeds(base: int, count: int) -> list[int]:
    """``count`` independent seeds spawned from ``base`` with SeedSequence (SPEC 7)."""
    return [int(child.generate_state(1)[0]) for child in np.random.SeedSequence(base).spawn(count)]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.=+-]+", "_", text).strip("_")[:60]


def expand(
    scene: Path, axes: list[tuple[str, list[str]]], seeds: int, out: Path, sinks: tuple[str, ...]
) -> list[Member]:
    """Every combination of the axes' values, for each of ``seeds`` seeds.

    With one seed the member scene's own seed is used (so ``--set seed=1,2,3`` sweeps it);
    with more, seeds are spawned from it. Folder names spell the values, so re-running the
    same sweep finds its finished members.
    """
    scenes.load(scene)  # validates the file before any member runs
    members = []
    paths = [path for path, _ in axes]
    for values in itertools.product(*(values for _, values in axes)):
        overrides = tuple(f"{path}={value}" for path, value in zip(paths, values))
        own_seed = scenes.load(scene, overrides).scene.seed  # a bad value stops the sweep before it starts
        params = {path: scenes.parse_value(value) for path, value in zip(paths, values)}
        for seed in [own_seed] if seeds == 1 else member_seeds(own_seed, seeds):
            name = "_".join(_slug(o) for o in overrides) or "base"
            label = f"{name}_seed{seed}"
            members.append(Member(label, str(scene), str(out / label), overrides, seed, sinks, params))
    return members


def plot(rows: list[dict], axes: list[tuple[str, list[str]]], path: Path) -> Path:
    """PNG: the main statistics (mean over seeds and the other axes, and each member) against
    each swept parameter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    statistics = ("impacts", "splits", "coalescences", "mist", "final_water")
    done = [row for row in rows if row.get("status") == "completed"]
    figure, grid = plt.subplots(
        len(axes), len(statistics), figsize=(3.2 * len(statistics), 2.8 * len(axes)), squeeze=False
    )
    for r, (parameter, _) in enumerate(axes):
        for c, statistic in enumerate(statistics):
            ax = grid[r][c]
            xs = [row[parameter] for row in done]
            ys = [row[statistic] for row in done]
            numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs)
            labels = sorted({str(x) for x in xs}, key=lambda v: (len(v), v))

            def position(x, numeric=numeric, labels=labels):
                return float(x) if numeric else labels.index(str(x))

            ax.scatter([position(x) for x in xs], ys, s=14, alpha=0.5, color="tab:blue")
            means = {}
            for x, y in zip(xs, ys):
                means.setdefault(position(x), []).append(y)
            keys = sorted(means)
            ax.plot(keys, [np.mean(means[k]) for k in keys], color="tab:orange", marker="o")
            if not numeric:
                ax.set_xticks(range(len(labels)), labels, rotation=30)
            ax.set_xlabel(parameter)
            ax.set_ylabel(statistic)
            ax.grid(alpha=0.3)
    failed = len(rows) - len(done)
    figure.suptitle(
        f"{rows[0]['scene'] if rows else ''}: {len(done)} members" + (f", {failed} failed" if failed else "")
    )
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path
