"""The scene format's JSON Schema: generated from the spec dataclasses, committed current,
accepting every bundled scene and refusing what the loader refuses."""

from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path

import jsonschema
import pytest
from conftest import SCENES
from typer.testing import CliRunner

import sim
from pipeline import scenes, schema
from pipeline.commands import app

BUNDLED = sorted(SCENES.glob("*.toml")) + sorted((SCENES / "large").glob("*.toml"))


@pytest.fixture(scope="module")
def validator():
    document = schema.scene_schema()
    jsonschema.Draft202012Validator.check_schema(document)
    return jsonschema.Draft202012Validator(document)


def test_the_committed_schema_is_current():
    """scenes/scene.schema.json is what `falls schema` prints (regenerate with
    `falls schema --out scenes/scene.schema.json` after changing a spec)."""
    result = CliRunner().invoke(app, ["schema"])
    assert result.exit_code == 0
    assert result.output == (SCENES / "scene.schema.json").read_text()
    assert json.loads(result.output)["$defs"]["NozzleSpec"]["properties"]["kind"] == {"const": "nozzle"}


@pytest.mark.parametrize("path", BUNDLED, ids=lambda p: p.stem)
def test_every_bundled_scene_is_valid(validator, path):
    assert list(validator.iter_errors(tomllib.loads(path.read_text()))) == []


def test_ranges_units_defaults_and_choices_are_in_the_schema():
    defs = schema.scene_schema()["$defs"]
    dt = schema.scene_schema()["properties"]["dt"]
    assert dt["exclusiveMinimum"] == 0 and dt["maximum"] == 0.1 and dt["description"] == "s"
    assert defs["RecordingSpec"]["properties"]["fps"]["default"] == 60.0
    assert set(defs["MaterialSpec"]["properties"]["restitution"]["enum"]) == {"smooth", "bai-gosman", "constant"}
    assert defs["NozzleSpec"]["description"]


MUTATIONS = [
    ("dt", "fast"),
    ("dt", -0.004),
    ("duration", None),
    ("frobnicate", 1),
    ("bounds", {"min": [0, 0]}),
    ("emitters", [{"kind": "hose"}]),
    ("collision", {"criterion": "telepathy"}),
    ("recording", {"fps": 0}),
]


@pytest.mark.parametrize(("key", "value"), MUTATIONS, ids=[f"{k}={v}" for k, v in MUTATIONS])
def test_a_mutated_scene_is_refused_by_the_schema_and_the_loader(validator, key, value):
    data = tomllib.loads((SCENES / "fountain.toml").read_text())
    mutated = copy.deepcopy(data)
    if value is None:
        del mutated[key]
    else:
        mutated[key] = value
    assert list(validator.iter_errors(mutated))
    with pytest.raises((scenes.SceneError, sim.SpecError)):
        scenes._parse_table(scenes.RecordingSpec, mutated, "recording", "mutated")
        sim.SceneSpec.from_dict({k: v for k, v in mutated.items() if k not in ("recording", "audio")})


def test_the_readmes_scene_example_is_a_valid_scene(tmp_path):
    # The README's scene in brief is what a newcomer copies first: it must load as written.
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    block = readme.split("```toml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "demo.toml"
    path.write_text(block)
    run_spec = scenes.load(path)
    assert run_spec.scene.name == "demo" and run_spec.scene.emitters and run_spec.scene.solids
