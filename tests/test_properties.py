"""Property-based hardening (hypothesis): generated and mutated scenes and CLI arguments.

Whatever a scene file or a command line holds, falls answers with exit 0 or one line and
exit 2: never a traceback, never a hang, never a file outside the folder the user chose, and a
scene it accepts builds and steps to finite positions. CI runs the "ci" profile (a few hundred
examples in all); ``HYPOTHESIS_PROFILE=thorough pytest tests/test_properties.py -n0``
runs thousands (see the README for the counts measured).
"""

from __future__ import annotations

import copy
import math
import os
import tomllib

import numpy as np
import pytest
from conftest import SCENES
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import sim
from pipeline import scenes
from pipeline.commands import app

settings.register_profile(
    "ci", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
settings.register_profile("thorough", max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

#: Bundled scenes whose geometry is inline (no terrain files), shortened to a few steps.
BASES = {name: tomllib.loads((SCENES / f"{name}.toml").read_text()) for name in ("fountain", "obstacle", "veil")}
for data in BASES.values():
    data["duration"] = 3 * data["dt"]

HOSTILE_NUMBERS = [0, -0.0, -1, 1e-300, 1e300, -1e300, math.inf, -math.inf, math.nan, 1e9, 1e10, 2**63, 10**30, 3.5]
LEAVES = st.one_of(
    st.sampled_from(HOSTILE_NUMBERS),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["", "nozzle", "plane", "mesh", "gust", "../../escape", "a\x00b", "weber"]),
    st.lists(st.sampled_from(HOSTILE_NUMBERS), max_size=4),
    st.lists(st.lists(st.integers(min_value=-5, max_value=5), max_size=3), max_size=3),
    st.dictionaries(st.sampled_from(["kind", "x", "speed", "min"]), st.sampled_from(HOSTILE_NUMBERS), max_size=2),
)


def paths_of(node, prefix=()):
    """Every (path, value) below ``node``: tables, arrays and their items."""
    found = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for key, value in items:
        found.append(((*prefix, key), value))
        found.extend(paths_of(value, (*prefix, key)))
    return found


@st.composite
def mutated_scenes(draw) -> dict:
    """A bundled scene with 1-3 of its fields replaced, removed, or joined by an unknown one."""
    data = copy.deepcopy(BASES[draw(st.sampled_from(sorted(BASES)))])
    for _ in range(draw(st.integers(min_value=1, max_value=3))):
        action = draw(st.sampled_from(["scale", "scale", "scale", "replace", "replace", "remove", "add"]))
        numbers = [p for p, v in paths_of(data) if isinstance(v, (int, float)) and not isinstance(v, bool)]
        path, _ = draw(st.sampled_from(paths_of(data) if action != "scale" else [(p, None) for p in numbers]))
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        value = parent[path[-1]]
        if action == "scale" and isinstance(value, (int, float)) and not isinstance(value, bool):
            # Extreme but well-typed: most of these pass validation and reach the step.
            factor = draw(st.sampled_from([0, -1, 1e-6, 1e-3, 0.5, 2, 10, 1e3, 1e6]))
            parent[path[-1]] = type(value)(value * factor) if isinstance(value, float) else int(value * factor)
        elif action in ("replace", "scale"):
            parent[path[-1]] = draw(LEAVES)
        elif action == "remove":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(["bogus", "kind", "speed", "radius"]))] = draw(LEAVES)
        if not paths_of(data):
            break
    return data


@pytest.mark.timeout(600)
@given(mutated_scenes())
def test_a_mutated_scene_is_refused_with_its_field_or_builds_and_steps(data):
    # Validation raises SpecError naming the field, or the spec builds; an accepted scene
    # within the work limits steps to finite positions, quickly.
    try:
        spec = sim.SceneSpec.from_dict(data)
    except sim.SpecError as error:
        assert error.path is not None and error.message
        event("refused at validation")
        return
    run_spec = scenes.RunSpec(spec, scenes.RecordingSpec(), scenes.AudioSpec(), "<generated>", "")
    try:
        scenes.check_work(run_spec, scenes.Limits(steps=10_000, memory=4e9))
    except scenes.SceneError:
        event("refused: over the work limits")
        return
    event("accepted and stepped")
    rng = sim.Streams.from_seed(spec.seed)
    model, state = sim.build(spec, rng=rng)
    for _ in range(min(spec.step_count, 3)):
        state = sim.step(model, state, spec.dt, rng=rng).state
    assert np.all(np.isfinite(state.water.live("position")))
    assert np.all(np.isfinite(state.mist.live("position")))


def toml_literal(value) -> str:
    """``value`` as a TOML literal for ``--set`` (nan and inf as TOML spells them)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\x00", "\\u0000") + '"'
    if isinstance(value, list):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_literal(v)}" for k, v in value.items()) + "}"
    return str(value)


FOUNTAIN_PATHS = [".".join(map(str, path)) for path, _ in paths_of(BASES["fountain"])]
ARGUMENTS = st.lists(
    st.one_of(
        st.tuples(st.just("--set"), st.builds(lambda p, v: f"{p}={toml_literal(v)}", st.sampled_from(FOUNTAIN_PATHS),
                                              LEAVES)),
        st.tuples(st.just("--seed"), st.sampled_from(["-1", "0", "7", "x", "1e3", str(2**70)])),
        st.tuples(st.just("--threads"), st.sampled_from(["0", "1", "2", "3", "-2", "many"])),
        st.tuples(st.just("--sink"), st.sampled_from(["audio", "bogus", "rerun", ""])),
        st.tuples(st.just("--fps"), st.sampled_from(["0", "-1", "nan", "inf", "30", "1e9"])),
        st.tuples(st.just("--max-steps"), st.sampled_from(["0", "1", "10", "-5"])),
        st.tuples(st.sampled_from(["--bogus", "--every", "-x"]), st.just("1")),
    ),
    max_size=3,
)  # fmt: skip


@pytest.mark.timeout(900)
@settings(max_examples=int(settings().max_examples / 3))
@given(ARGUMENTS)
def test_any_run_command_line_exits_0_or_2_with_one_line_and_writes_only_its_folder(tmp_path_factory, arguments):
    # Exit 0, or exit 2 with one line on stderr; no traceback; nothing written outside the
    # temporary folder that holds the scene and the run's --out.
    root = tmp_path_factory.mktemp("cli")
    scene = root / "scene.toml"
    scene.write_text((SCENES / "fountain.toml").read_text().replace("duration = 3.0", "duration = 0.02"))
    args = ["run", str(scene), "--out", str(root / "run")]
    for pair in arguments:
        args.extend(pair)
    before = set(os.listdir(root.parent))
    result = CliRunner().invoke(app, args)
    event(f"exit {result.exit_code}")
    assert result.exit_code in (0, 2), (args, result.output)
    assert "Traceback" not in result.output
    if result.exit_code == 2:
        assert len([line for line in result.stderr.splitlines() if line.strip()]) == 1, (args, result.stderr)
    assert set(os.listdir(root.parent)) == before  # nothing beside the folder
    assert {p.name for p in root.iterdir()} <= {"scene.toml", "run"}
