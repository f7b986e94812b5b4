"""Which comparison `falls check` makes: exact only where the platform decides the same bits."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import ROOT, SCENES

from pipeline import regress

RUNS = {3: {"impacts": 100.0, "mass_water": 0.5}, 4: {"impacts": 110.0, "mass_water": 0.52}}


def test_the_fingerprint_names_the_simd_paths_and_the_kernels_target():
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy 1.x
        from numpy.core import _multiarray_umath as umath
    fingerprint = regress.platform_fingerprint()
    used = [target for target in umath.__cpu_dispatch__ if umath.__cpu_features__.get(target)]
    assert fingerprint["numpy_dispatch"].split() == used
    assert fingerprint["numpy_baseline"].split() == list(umath.__cpu_baseline__)
    assert fingerprint["numba_cpu"] and fingerprint["numba"]
    # numba's target follows NUMBA_CPU_NAME (as its compiler does), so a build for another CPU differs.
    probe = "import json; from pipeline import regress; print(json.dumps(regress.numba_target()))"
    env = dict(os.environ, NUMBA_CPU_NAME="generic", NUMBA_CPU_FEATURES="")
    other = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert '"numba_cpu": "generic"' in other.stdout and '"numba_cpu_features": ""' in other.stdout


def test_exact_on_the_same_platform_and_by_the_band_elsewhere():
    baseline = regress.make_baseline("s", "hash", RUNS, 1.0)
    assert regress.same_platform(baseline["platform"])
    assert {d.mode for d in regress.compare(baseline, RUNS)} == {"exact"}
    # Another CPU's SIMD paths, another numba target, or a baseline that does not record
    # them (it may have been made anywhere) is another platform: the band decides, which
    # passes another CPU's last bits and still catches a real change.
    made_before = {key: value for key, value in baseline["platform"].items() if not key.startswith(("numpy_", "numba"))}
    last_bits = {seed: dict(values, mass_water=values["mass_water"] * (1 + 1e-6)) for seed, values in RUNS.items()}
    changed = {seed: dict(values, impacts=values["impacts"] * 2) for seed, values in RUNS.items()}
    for platform in (
        baseline["platform"] | {"numpy_dispatch": baseline["platform"]["numpy_dispatch"] + " ANOTHER_CPUS"},
        baseline["platform"] | {"numba_cpu": "another-cpu"},
        baseline["platform"] | {"python": "2.7"},
        made_before,
    ):
        elsewhere = baseline | {"platform": platform}
        assert not regress.same_platform(platform)
        differences = regress.compare(elsewhere, last_bits)
        assert {d.mode for d in differences} == {"band"} and not any(d.failed for d in differences)
        assert [d.statistic for d in regress.compare(elsewhere, changed) if d.failed] == ["impacts"]


def test_a_check_that_cannot_compare_is_refused_before_anything_runs():
    # The scene's hash, duration and overrides are known before its runs: a baseline they do
    # not match is refused at once, not after minutes of seeds.
    def never(members):
        raise AssertionError(f"ran {len(members)} members")

    with pytest.raises(regress.CheckError, match=r"cannot compare 'fountain'.*bounce_speed=3"):
        regress.check([SCENES / "fountain.toml"], ROOT / "baselines", ["collision.bounce_speed=3"], never)
