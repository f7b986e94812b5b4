"""``falls run``'s summary line says when a capacity ran out, what it refused and which key to
raise (typer's CliRunner, real runs of a bundled scene)."""

from __future__ import annotations

import json
import re

import pytest
from conftest import SCENES
from typer.testing import CliRunner

import sim.events
from pipeline.commands import app

OBSTACLE = str(SCENES / "obstacle.toml")


def summary(tmp_path, *overrides: str) -> tuple[str, dict]:
    """The run's summary line and its stats.json."""
    args = ["run", OBSTACLE, "--sink", "audio", "--out", str(tmp_path)]
    for override in ("duration=0.3", *overrides):
        args += ["--set", override]
    done = CliRunner().invoke(app, args)
    assert done.exit_code == 0, done.output
    (line,) = [text for text in done.output.splitlines() if text.startswith("completed: ")]
    return line, json.loads((tmp_path / "stats.json").read_text())


@pytest.mark.parametrize(
    ("overrides", "key"),
    [(("max_particles=200",), "max_particles = 200"), (("mist.max_particles=50",), "mist.max_particles = 50")],
)
def test_a_full_capacity_is_named_with_what_it_refused_and_the_key_to_raise(tmp_path, overrides, key):
    line, stats = summary(tmp_path, *overrides)
    totals = stats["totals"]
    refused = {name: totals[name] for name in sim.events.names(group="overflow") if totals[name]}
    assert refused  # the scene overflows with this capacity
    note = line.split("; capacity ran out, ", 1)[1]
    assert note.startswith(f"{sum(refused.values())} creations refused")
    assert {name: int(count) for name, count in re.findall(r"(overflow_\w+) (\d+)", note)} == refused
    assert note.endswith(f"raise {key}")


def test_a_run_within_its_capacities_says_nothing_of_them(tmp_path):
    line, stats = summary(tmp_path)
    assert not any(stats["totals"][name] for name in sim.events.names(group="overflow"))
    assert "capacity" not in line
