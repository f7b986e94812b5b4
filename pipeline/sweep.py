"""Parameter sweeps: the Cartesian product of ``--set path=v1,v2,...`` lists, times seeds.

A list may be a range, ``start:stop:step`` (stop included when the steps land on it; step 1 if
left out): ``--set winds.0.speed=2:10:2`` is 2, 4, 6, 8, 10. A ``--set`` with one value is a
fixed override of every member, not an axis of the sweep.
"""

from __future__ import annotations

import io
import itertools
import math
import re
from pathlib import Path

import numpy as np

from pipeline import files, scenes
from pipeline.batch import Member

#: Most values one axis may take (a range with a tiny step would ask for millions of runs).
MAX_VALUES = 1000
#: Most members one sweep may have: the product of its axes' lengths, times its seeds.
MAX_MEMBERS = 10 * MAX_VALUES
_NUMBER = r"\s*(-?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*"
_RANGE = re.compile(f"^{_NUMBER}:{_NUMBER}(?::{_NUMBER})?$")


def range_values(text: str) -> list[str] | None:
    """``"2:10:2"`` -> ``["2", "4", "6", "8", "10"]`` (None if ``text`` is not a range)."""
    match = _RANGE.match(text)
    if match is None:
        return None
    start, stop, step = match.group(1), match.group(2), match.group(3) or "1"
    integers = all(re.fullmatch(r"-?\d+", v) for v in (start, stop, step))
    first, last, delta = float(start), float(stop), float(step)
    if not delta > 0 or last < first:
        raise scenes.SceneError("--set", text, "a range start:stop:step needs step > 0 and stop >= start")
    count = int(np.floor((last - first) / delta + 1e-9)) + 1
    if count > MAX_VALUES:
        raise scenes.SceneError("--set", text, f"the range has {count} values; at most {MAX_VALUES}")
    values = first + delta * np.arange(count)
    return [str(round(float(v))) if integers else repr(round(float(v), 12)) for v in values]


def split_values(text: str) -> list[str]:
    """``"0,5,10"`` -> ``["0", "5", "10"]``; commas inside brackets or quotes do not split
    (``"[0,0,1],[1,0,0]"`` is two vectors); ``"2:10:2"`` is a range (see :func:`range_values`)."""
    expanded = range_values(text)
    if expanded is not None:
        return expanded
    values: list[str] = []
    current: list[str] = []  # the characters of the value being read
    depth, quote = 0, ""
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
    axes: list[tuple[str, list[str]]] = []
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


def swept(axes: list[tuple[str, list[str]]]) -> tuple[tuple[str, ...], list[tuple[str, list[str]]]]:
    """(fixed overrides, swept axes): a ``--set`` with one value applies to every member."""
    fixed = tuple(f"{path}={values[0]}" for path, values in axes if len(values) == 1)
    return fixed, [(path, values) for path, values in axes if len(values) > 1]


def check_size(axes: list[tuple[str, list[str]]], seeds: int) -> int:
    """The number of members of a sweep of the swept ``axes`` times ``seeds``: the product of
    their lengths, multiplied out before any combination is listed; a sweep of more than
    :data:`MAX_MEMBERS` is refused (:class:`~pipeline.scenes.SceneError`)."""
    count = math.prod(len(values) for _, values in axes) * seeds
    if count > MAX_MEMBERS:
        sizes = " x ".join(f"{len(values):,} ({path})" for path, values in axes)
        raise scenes.SceneError(
            "--set",
            "",
            f"{sizes} values x {seeds:,} seed{'s' if seeds > 1 else ''} = {count:,} members; a sweep has at most "
            f"{MAX_MEMBERS:,}",
        )
    return count


def expand(
    scene: Path,
    axes: list[tuple[str, list[str]]],
    seeds: int,
    out: Path,
    sinks: tuple[str, ...],
    threads: int | None = None,
) -> list[Member]:
    """Every combination of the swept axes' values, for each of ``seeds`` seeds, with the
    fixed overrides applied to all.

    With one seed the member scene's own seed is used (so ``--set seed=1,2,3`` sweeps it);
    with more, seeds are spawned from it. Folders are numbered (zero-padded, in product order)
    and spell the values, so every member has its own folder and re-running the same sweep
    finds its finished members.
    """
    fixed, axes = swept(axes)
    check_size(axes, seeds)
    text = scenes.read_text(scene)  # read once: every member carries it

    def load(overrides: tuple[str, ...]) -> scenes.RunSpec:
        return scenes.load_text(text, str(scene), overrides, base=Path(scene).parent)

    load(fixed)  # validates the file before any member runs
    combinations = list(itertools.product(*(values for _, values in axes)))
    width = max(3, len(str(len(combinations) * seeds - 1)))
    members: list[Member] = []
    paths = [path for path, _ in axes]
    for values in combinations:
        varied = tuple(f"{path}={value}" for path, value in zip(paths, values))
        overrides = fixed + varied
        own_seed = load(overrides).scene.seed  # a bad value stops the sweep before it starts
        params = {path: scenes.parse_value(value) for path, value in zip(paths, values)}
        for seed in [own_seed] if seeds == 1 else member_seeds(own_seed, seeds):
            name = "_".join(_slug(o) for o in varied) or "base"
            label = f"{len(members):0{width}d}_{name}_seed{seed}"
            members.append(Member.of(label, scene, out / label, overrides, seed, sinks, params, threads, text=text))
    return members


def plot(rows: list[dict], axes: list[tuple[str, list[str]]], path: Path) -> Path:
    """PNG: the main statistics against each swept parameter, each member a dot and the mean
    over seeds a line; with two or more parameters, dots and lines are coloured by the next
    parameter's value, so interactions show. Statistics that never change are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [row for row in rows if row.get("status") == "completed"]
    statistics = [
        name
        for name in ("impacts", "splits", "coalescences", "mist", "final_water")
        if len({row.get(name) for row in done}) > 1
    ] or ["impacts"]
    rows_of_axes = axes or [("seed", [])]
    figure, grid = plt.subplots(
        len(rows_of_axes), len(statistics), figsize=(3.2 * len(statistics), 2.8 * len(rows_of_axes)), squeeze=False
    )
    colours = plt.get_cmap("viridis")
    for r, (parameter, _) in enumerate(rows_of_axes):
        other = rows_of_axes[(r + 1) % len(rows_of_axes)][0] if len(rows_of_axes) > 1 else None
        groups = sorted({str(row.get(other)) for row in done}, key=lambda v: (len(v), v)) if other else ["all"]
        for c, statistic in enumerate(statistics):
            ax = grid[r][c]
            xs = [row[parameter] for row in done]
            numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs)
            labels = sorted({str(x) for x in xs}, key=lambda v: (len(v), v))

            def position(x, numeric=numeric, labels=labels):
                return float(x) if numeric else labels.index(str(x))

            for g, group in enumerate(groups):
                members = [row for row in done if other is None or str(row.get(other)) == group]
                colour = colours(g / max(len(groups) - 1, 1)) if other else "tab:blue"
                gx, gy = [position(row[parameter]) for row in members], [row[statistic] for row in members]
                ax.scatter(gx, gy, s=14, alpha=0.5, color=colour)
                means: dict[float, list[float]] = {}
                for x, y in zip(gx, gy):
                    means.setdefault(x, []).append(y)
                keys = sorted(means)
                label = f"{other} = {group}" if other else None
                ax.plot(keys, [np.mean(means[k]) for k in keys], color=colour, marker="o", label=label)
            if other and c == len(statistics) - 1:
                ax.legend(fontsize=7, loc="best")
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
    image = io.BytesIO()
    figure.savefig(image, format="png", dpi=90)
    plt.close(figure)
    return files.write_atomic(path, image.getvalue())  # never through a symlink, nor into a FIFO
