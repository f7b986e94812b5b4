"""The command line's own start: help, version and shell completion load no heavy library.

Each case runs ``falls`` as its script does (:func:`pipeline.entry.main`) in a fresh Python,
which reports at exit the modules it imported: numpy, scipy, numba and the recording SDKs
cost seconds of CPU to import, and a TAB must not pay them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT

from pipeline import commands, defaults, runner

#: Libraries only a command's work needs (and the simulation package, which imports them).
HEAVY = ("numpy", "scipy", "numba", "llvmlite", "rerun", "mcap", "trimesh", "pxr", "matplotlib", "soundfile", "sim")

#: ``falls ARGS`` in a fresh interpreter; at exit it prints the heavy modules it imported.
PROBE = f"""
import atexit, json, sys
heavy = {HEAVY!r}
atexit.register(lambda: print("IMPORTED " + json.dumps(sorted(m for m in heavy if m in sys.modules)), file=sys.stderr))
sys.argv = ["falls", *sys.argv[1:]]
from pipeline.entry import main
main()
"""


def falls_imports(*args: str, env: dict[str, str] | None = None) -> tuple[subprocess.CompletedProcess, list[str]]:
    done = subprocess.run(
        [sys.executable, "-c", PROBE, *args],
        cwd=ROOT,
        env={**os.environ, "COLUMNS": "100", **(env or {})},
        capture_output=True,
        text=True,
        timeout=120,
    )
    (line,) = [line for line in done.stderr.splitlines() if line.startswith("IMPORTED ")]
    return done, json.loads(line.removeprefix("IMPORTED "))


@pytest.mark.parametrize(
    ("args", "printed"),
    [
        (("--help",), "Usage: falls"),
        (("--version",), "falls "),
        (("run", "--help"), "--max-steps"),
        (("check", "--help"), "Examples"),
        (("view", "--help"), "--bind"),
    ],
    ids=["help", "version", "run-help", "check-help", "view-help"],
)
def test_help_and_version_import_nothing_heavy(args, printed):
    done, imported = falls_imports(*args)
    assert done.returncode == 0, done.stderr
    assert printed in done.stdout
    assert imported == [], f"falls {' '.join(args)} imported {imported}"


def test_shell_completion_imports_nothing_heavy():
    # What bash asks when TAB is pressed after `falls ru` (typer's completion protocol).
    done, imported = falls_imports(
        env={"_FALLS_COMPLETE": "complete_bash", "COMP_WORDS": "falls ru", "COMP_CWORD": "1"}
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["run"]
    assert imported == []


def test_a_command_still_imports_what_it_needs():
    # The probe sees imports: a command that works (here a scene listing) loads the simulation.
    done, imported = falls_imports("scenes", str(ROOT / "scenes"))
    assert done.returncode == 0, done.stderr
    assert "sim" in imported and "numpy" in imported


def test_the_light_defaults_are_the_runs_own():
    # The options' choices and defaults come from pipeline.defaults, which the runner uses too.
    assert set(runner.SINKS) == {name.value for name in defaults.SinkName}
    assert runner.DEFAULT_SINKS is defaults.DEFAULT_SINKS
    from pipeline import scenes

    assert scenes.Limits().steps == defaults.MAX_STEPS == 2_000_000
    assert [c.name for c in commands.app.registered_commands] == [
        "run", "batch", "sweep", "baseline", "check", "view", "preview", "scenes", "schema", "export", "info"
    ]  # fmt: skip
