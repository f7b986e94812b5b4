"""The ``falls`` command line, through typer's CliRunner (and a real subprocess for ``view``)."""

from __future__ import annotations

import csv
import ipaddress
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import ROOT, SCENES, one_line_error
from typer.testing import CliRunner

from pipeline import batch, frames, readers, scenes, sweep
from pipeline import runner as run_loop
from pipeline.commands import app
from pipeline.commands import run as run_commands
from pipeline.runner import available_cores
from pipeline.viewer import SERVER_DEFAULT_MEMORY, viewer_memory

#: End-to-end: real runs of bundled scenes and the CLI (``pytest -m 'not slow'`` skips them).
pytestmark = pytest.mark.slow

runner = CliRunner()
TINY = ("--set", "duration=0.2")
COMMANDS = ("run", "batch", "sweep", "baseline", "check", "view", "scenes", "info", "export", "schema")


def falls(*args: str):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def tiny_scenes(tmp_path):
    """A folder with two short copies of bundled scenes."""
    folder = tmp_path / "tiny"
    folder.mkdir()
    for name in ("fountain", "obstacle"):
        text = (SCENES / f"{name}.toml").read_text().replace("duration = 3.0", "duration = 0.2")
        (folder / f"{name}.toml").write_text(text.replace("duration = 2.5", "duration = 0.2"))
    return folder


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_with_examples(command):
    result = falls(command, "--help")
    assert result.exit_code == 0
    assert "Examples" in result.output


# --- run ---------------------------------------------------------------------------------------


def test_run_writes_a_complete_run_folder(tmp_path):
    out = tmp_path / "run"
    result = falls(
        "run",
        SCENES / "obstacle.toml",
        *TINY,
        "--seed",
        4,
        "--out",
        out,
        "--set",
        "collision.restitution=0.3",
        "--threads",
        1,
    )
    assert result.exit_code == 0, result.output
    assert result.output.startswith("completed: obstacle seed 4")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 4 and manifest["overrides"] == ["duration=0.2", "collision.restitution=0.3"]
    assert manifest["threads"] == 1
    assert {p.name for p in out.iterdir()} == {
        "recording.rrd",
        "recording.mcap",
        "impacts.wav",
        "stats.json",
        "manifest.json",
    }
    assert readers.verify_rrd(out / "recording.rrd")[0]


def test_run_default_folder_and_chosen_sinks(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = falls("run", SCENES / "fountain.toml", *TINY, "--sink", "audio", "--fps", 25)
    assert result.exit_code == 0, result.output
    (folder,) = (tmp_path / "outputs" / "fountain").iterdir()
    assert folder.name.endswith("-seed7")
    assert {p.name for p in folder.iterdir()} == {"impacts.wav", "stats.json", "manifest.json"}
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["recording_fps"] == 25 and manifest["threads"] == available_cores()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("run", "scenes/missing.toml"), "scenes/missing.toml: no such file"),
        (
            ("run", SCENES / "fountain.toml", "--set", "colision.bounce_speed=1"),
            "--set colision.bounce_speed=1: colision: unknown key",
        ),
        (("run", SCENES / "fountain.toml", "--set", "collision.bounce_speed=fast"), "expected a number, got 'fast'"),
        (("run", SCENES / "fountain.toml", "--set", "dt=-0.01"), "dt: must be > 0"),
        (("run", SCENES / "fountain.toml", "--set", "emitters.7.rate=1"), "no item '7'"),
        (("run", SCENES / "fountain.toml", "--set", "duration"), "expected PATH=VALUE"),
    ],
)
def test_run_user_errors_are_one_line_and_exit_2(args, message):
    line = one_line_error(falls(*args))
    assert message in line


def test_bad_scene_file_names_file_and_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "x"\nduration = 1.0\ndt = 0.01\nmax_particles = 100\n[[solids]]\nkind = "sphere"\ncenter = [0, 0, 0]\nradius = -1\n'
    )
    line = one_line_error(falls("run", bad, "--out", tmp_path / "o"))
    assert line == f"falls: {bad}: solids.0.radius: must be >= 1e-06, got -1.0"
    assert not (tmp_path / "o").exists()  # nothing half-written


def test_option_validation_errors_exit_2():
    result = falls("run", SCENES / "fountain.toml", "--seed", "-3")
    assert result.exit_code == 2 and "Traceback" not in result.output
    result = falls("run", SCENES / "fountain.toml", "--sink", "video")
    assert result.exit_code == 2 and "video" in result.output


# --- batch -------------------------------------------------------------------------------------


def test_batch_runs_a_folder_in_parallel_with_a_summary(tiny_scenes, tmp_path):
    out = tmp_path / "batch"
    result = falls("batch", tiny_scenes, "-j", 2, "--out", out, "--sink", "rerun")
    assert result.exit_code == 0, result.output
    assert "fountain" in result.output and "obstacle" in result.output and "completed" in result.output
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert sorted(r["scene"] for r in rows) == ["fountain", "obstacle"]
    for column in ("steps", "particles", "impacts", "splits", "coalescences", "mist", "wall_time", "status"):
        assert column in rows[0]
    assert all(r["status"] == "completed" and r["steps"] == "50" for r in rows)
    assert json.loads((out / "summary.json").read_text())[0]["status"] == "completed"
    assert (out / "000_fountain" / "recording.rrd").exists() and (out / "001_obstacle" / "manifest.json").exists()


def test_batch_scenes_of_the_same_name_get_their_own_folders(tiny_scenes, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "fountain.toml").write_text((tiny_scenes / "fountain.toml").read_text().replace("seed = 7", "seed = 8"))
    out = tmp_path / "batch"
    result = falls("batch", tiny_scenes / "fountain.toml", other / "fountain.toml", "--out", out, "--stats-only")
    assert result.exit_code == 0, result.output
    seeds = [
        json.loads((out / name / "manifest.json").read_text())["seed"] for name in ("000_fountain", "001_fountain")
    ]
    assert seeds == [7, 8]


def test_batch_rejects_an_invalid_scene_before_running(tiny_scenes, tmp_path):
    (tiny_scenes / "zz_bad.toml").write_text('name = "bad"\nduration = 1.0\n')
    line = one_line_error(falls("batch", tiny_scenes, "--out", tmp_path / "b"))
    assert "zz_bad.toml: dt: missing" in line
    assert not (tmp_path / "b").exists()
    assert "no such file" in one_line_error(falls("batch", tmp_path / "missing_folder"))
    (tmp_path / "empty").mkdir()
    assert "no scene files" in one_line_error(falls("batch", tmp_path / "empty"))


# --- sweep -------------------------------------------------------------------------------------

SWEEP = ("--set", "collision.bounce_speed=0.5,3", "--set", "duration=0.12,0.2", "--stats-only")


def sweep_rows(folder):
    return json.loads((folder / "summary.json").read_text())


def comparable(rows):
    return [{k: v for k, v in row.items() if k not in ("wall_time", "out_dir", "resumed")} for row in rows]


def test_sweep_runs_the_product_with_summary_plot_and_resume(tmp_path):
    out = tmp_path / "sweep"
    result = falls("sweep", SCENES / "fountain.toml", *SWEEP, "-j", 2, "--out", out)
    assert result.exit_code == 0, result.output
    members = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert len(members) == 4
    assert (out / "sweep.png").stat().st_size > 10_000 and (out / "summary.csv").exists()
    rows = sweep_rows(out)
    assert sorted((r["collision.bounce_speed"], r["duration"]) for r in rows) == [
        (0.5, 0.12),
        (0.5, 0.2),
        (3, 0.12),
        (3, 0.2),
    ]
    assert all(r["status"] == "completed" for r in rows)
    stamps = {m: (out / m / "manifest.json").stat().st_mtime_ns for m in members}
    again = falls("sweep", SCENES / "fountain.toml", *SWEEP, "-j", 2, "--out", out)
    assert again.exit_code == 0 and "resuming: 4 of 4" in again.output
    assert stamps == {m: (out / m / "manifest.json").stat().st_mtime_ns for m in members}
    assert comparable(sweep_rows(out)) == comparable(rows)


def test_sweep_seeds_are_spawned_and_recorded(tmp_path):
    out = tmp_path / "seeds"
    result = falls(
        "sweep", SCENES / "fountain.toml", "--set", "duration=0.08", "--seeds", 3, "--stats-only", "--out", out, "-j", 1
    )
    assert result.exit_code == 0, result.output
    seeds = [r["seed"] for r in sweep_rows(out)]
    assert len(set(seeds)) == 3 and 7 not in seeds


def test_sweeping_the_seed_runs_each_seed(tmp_path):
    out = tmp_path / "seed-axis"
    result = falls(
        "sweep", SCENES / "fountain.toml", "--set", "seed=1,2", "--set", "duration=0.08", "--stats-only", "--out", out
    )
    assert result.exit_code == 0, result.output
    assert sorted(r["seed"] for r in sweep_rows(out)) == [1, 2]
    totals = [
        json.loads((out / f"00{k}_seed={s}_seed{s}" / "stats.json").read_text())["totals"] for k, s in enumerate((1, 2))
    ]
    assert totals[0] != totals[1]


def test_a_failing_member_is_reported_and_the_others_finish(tmp_path):
    out = tmp_path / "partly"
    out.mkdir()
    (out / "001_collision.bounce_speed=3_seed7").write_text("a file where the member's folder should go")
    result = falls(
        "sweep", SCENES / "fountain.toml", "--set", "collision.bounce_speed=0.5,3", *TINY, "--stats-only", "--out", out
    )
    assert result.exit_code == 1
    rows = {r["collision.bounce_speed"]: r for r in sweep_rows(out)}
    assert rows[0.5]["status"] == "completed"
    assert rows[3]["status"] == "failed" and "FileExistsError" in rows[3]["error"]
    assert "001_collision.bounce_speed=3_seed7: failed" in result.stderr


def test_sweep_ranges_fixed_overrides_numbered_folders_and_one_member(tmp_path):
    """`a:b:s` is a range (stop included); a one-value --set is fixed, not an axis (not in the
    folder names or the summary's columns); folders are numbered; --member runs one of them."""
    out = tmp_path / "ranged"
    args = ["sweep", SCENES / "fountain.toml", "--set", "collision.bounce_speed=1:3:1", "--set", "duration=0.08"]
    result = falls(*args, "--stats-only", "--out", out, "--member", 1, "--threads", 1)
    assert result.exit_code == 0, result.output
    assert [p.name for p in out.iterdir()] == ["001_collision.bounce_speed=2_seed7"]
    manifest = json.loads((out / "001_collision.bounce_speed=2_seed7" / "manifest.json").read_text())
    assert manifest["overrides"] == ["duration=0.08", "collision.bounce_speed=2"] and manifest["threads"] == 1
    result = falls(*args, "--stats-only", "--out", out)
    assert result.exit_code == 0 and "resuming: 1 of 3" in result.output
    names = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert names == [f"00{k}_collision.bounce_speed={k + 1}_seed7" for k in range(3)]
    rows = sweep_rows(out)
    assert [r["collision.bounce_speed"] for r in rows] == [1, 2, 3] and "duration" not in rows[0]
    assert "--member 5: the sweep has members 0 to 2" in one_line_error(falls(*args, "--out", out, "--member", 5))
    assert "at most 1000" in one_line_error(falls("sweep", SCENES / "fountain.toml", "--set", "duration=0:1:0.0001"))


def test_sweep_members_whose_labels_slug_alike_get_their_own_folders(tmp_path):
    # "x/y" and "x:y" slug to the same text, and long values are cut at 60 characters: the
    # member number in front keeps every folder distinct.
    long = "d" * 80
    axes = sweep.parse_axes([f'description="x/y","x:y","{long}1","{long}2"'])
    members = sweep.expand(SCENES / "fountain.toml", axes, 1, tmp_path, ("audio",))
    folders = [member.out_dir for member in members]
    assert len(set(folders)) == 4 and len({f.split("_", 1)[1] for f in map(lambda p: p.rsplit("/", 1)[1], folders)}) < 4


def test_the_sweep_plot_colours_by_the_second_parameter_and_skips_constant_statistics(tmp_path):
    from pipeline import sweep as sweeps

    rows = [
        {"scene": "s", "status": "completed", "a": a, "b": b, "impacts": a * (1 + (b == "y")), "splits": 0,
         "coalescences": a, "mist": 10 + (b == "y"), "final_water": 1}
        for a in (1, 2, 3) for b in ("x", "y")
    ]  # fmt: skip
    figure_path = sweeps.plot(rows, [("a", ["1", "2", "3"]), ("b", ["x", "y"])], tmp_path / "p.png")
    assert figure_path.stat().st_size > 5000
    import matplotlib.pyplot as plt

    captured = {}
    real = plt.subplots

    def spy(rows_, columns, **kwargs):
        captured["shape"] = (rows_, columns)
        captured["result"] = real(rows_, columns, **kwargs)
        return captured["result"]

    plt.subplots = spy
    try:
        sweeps.plot(rows, [("a", ["1", "2", "3"]), ("b", ["x", "y"])], tmp_path / "q.png")
    finally:
        plt.subplots = real
    assert captured["shape"] == (2, 3)  # splits and final_water never change: left out
    legend = captured["result"][1][0][-1].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["b = x", "b = y"]


def test_sweep_input_errors():
    assert "at least one --set" in one_line_error(falls("sweep", SCENES / "fountain.toml"))
    line = one_line_error(falls("sweep", SCENES / "fountain.toml", "--set", "collision.bounce_speed=1,fast"))
    assert "expected a number, got 'fast'" in line
    line = one_line_error(
        falls("sweep", SCENES / "fountain.toml", "--set", "duration=0.1", "--scheduler", "tcp://127.0.0.1:1")
    )
    assert "cannot reach the Dask scheduler" in line


def test_sweep_on_a_dask_cluster_matches_the_process_pool(tmp_path):
    distributed = pytest.importorskip("distributed")
    pool = tmp_path / "pool"
    assert falls("sweep", SCENES / "fountain.toml", *SWEEP, "-j", 2, "--out", pool).exit_code == 0
    local = tmp_path / "local"
    result = falls("sweep", SCENES / "fountain.toml", *SWEEP, "-j", 2, "--out", local, "--scheduler", "local")
    assert result.exit_code == 0, result.output
    relabel = lambda rows: [dict(r, label=r["label"]) for r in comparable(rows)]  # noqa: E731
    assert relabel(sweep_rows(local)) == relabel(sweep_rows(pool))
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=":0"
    ) as cluster:
        remote = tmp_path / "remote"
        result = falls(
            "sweep", SCENES / "fountain.toml", *SWEEP, "--out", remote, "--scheduler", cluster.scheduler_address
        )
        assert result.exit_code == 0, result.output
    assert relabel(sweep_rows(remote)) == relabel(sweep_rows(pool))


# --- baselines and checks ----------------------------------------------------------------------


def test_check_passes_on_a_matching_baseline_and_refuses_other_overrides(tmp_path):
    # A baseline of the same scene text, duration and overrides matches, and says so in one
    # line (CI's `falls check scenes/ --baseline baselines` runs the stored ones in full); one
    # made without the runs' overrides is refused before anything runs. A regression is shown
    # on a short baseline in the next tests.
    folder, short = tmp_path / "baselines", ("--set", "duration=0.2")
    assert falls("baseline", SCENES / "fountain.toml", "--baseline", folder, "--seeds", 1, *short).exit_code == 0
    result = falls("check", SCENES / "fountain.toml", "--baseline", folder, *short)
    assert result.exit_code == 0, result.output
    assert result.output.strip().endswith("match the baselines")
    assert "┃" not in result.output  # no empty table when everything matched
    change = ("--set", "collision.bounce_speed=3")
    refused = one_line_error(falls("check", SCENES / "fountain.toml", "--baseline", ROOT / "baselines", *change))
    assert "overrides [], these runs with [collision.bounce_speed=3]" in refused and "--force" in refused


def test_baseline_then_check_a_run_folder_exactly_and_elsewhere_by_band(tmp_path):
    folder = tmp_path / "baselines"
    scene = SCENES / "obstacle.toml"
    short = tmp_path / "obstacle.toml"
    short.write_text(scene.read_text().replace("duration = 2.5", "duration = 0.3"))
    result = falls("baseline", short, "--baseline", folder, "--seeds", 2)
    assert result.exit_code == 0, result.output
    document = json.loads((folder / "obstacle.json").read_text())
    assert document["seeds"][0] == 3 and len(document["seeds"]) == 2
    # An existing run with a baseline seed compares exactly.
    run_dir = tmp_path / "run"
    assert falls("run", short, "--out", run_dir, "--sink", "audio").exit_code == 0
    exact = falls("check", run_dir, "--baseline", folder, "--all")
    assert exact.exit_code == 0, exact.output
    assert "exact" in exact.stdout
    # Another platform: the same statistics pass the tolerance band...
    document["platform"]["machine"] = "elsewhere"
    (folder / "obstacle.json").write_text(json.dumps(document))
    banded = falls("check", short, "--baseline", folder, "--all")
    assert banded.exit_code == 0, banded.output
    assert "band" in banded.stdout and "exact" not in banded.stdout
    # ...and a real change of the physics does not.
    moved = falls("check", short, "--baseline", folder, "--set", "collision.enabled=false", "--force")
    line = one_line_error(moved, code=1)
    assert line.startswith("falls: regression:") and "obstacle:coalescences" in line
    assert "REGRESSION" in moved.stdout
    # Reports for CI systems: JUnit XML and JSON on stdout, the verdict on stderr.
    junit = falls(
        "check", short, "--baseline", folder, "--set", "collision.enabled=false", "--force", "--report", "junit"
    )
    assert junit.exit_code == 1
    from xml.etree import ElementTree

    suite = ElementTree.fromstring(junit.stdout.split("?>", 1)[1]).find("testsuite")
    assert int(suite.get("failures")) > 0 and int(suite.get("tests")) == len(suite.findall("testcase"))
    assert any(
        "coalescences" in case.get("name") for case in suite.iter("testcase") if case.find("failure") is not None
    )
    report = falls("check", run_dir, "--baseline", folder, "--report", "json")
    assert report.exit_code == 0 and json.loads(report.stdout)["regressions"] == 0
    # A different duration, or a changed scene file, is refused until the baseline is renewed.
    shorter = falls("check", short, "--baseline", folder, "--set", "duration=0.2")
    assert "the baseline covers 0.3 s, these runs 0.2 s" in one_line_error(shorter)
    short.write_text(short.read_text() + "\n# an edit\n")
    assert "scene file changed" in one_line_error(falls("check", short, "--baseline", folder))


#: What the `falls` script runs, in a fresh interpreter (for an environment of its own).
FALLS = [sys.executable, "-c", "from pipeline.entry import main; main()"]


def foreign_cpu() -> dict[str, str]:
    """The environment of a run whose numpy takes other SIMD paths than this CPU's, as on a
    CPU without its AVX-512: ``NPY_DISABLE_CPU_FEATURES`` turns off the AVX-512 dispatch
    targets numpy uses here (on a CPU without any, every target it uses)."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:  # numpy 1.x
        from numpy.core import _multiarray_umath as umath
    used = [target for target in umath.__cpu_dispatch__ if umath.__cpu_features__.get(target)]
    if not used:
        pytest.skip("numpy uses no dispatched SIMD path on this CPU: no other CPU to stand in for")
    wide = [target for target in used if "AVX512" in target or target == "X86_V4"]
    return dict(os.environ, NPY_DISABLE_CPU_FEATURES=" ".join(wide or used))


def test_on_a_foreign_cpu_check_compares_by_the_band_which_still_catches_a_change(tmp_path):
    # A baseline made here compares exactly here; under another CPU's SIMD paths the
    # fingerprint differs, so the same unchanged scene is compared by the band and passes,
    # and the band still catches a real change of the physics.
    folder, short = tmp_path / "baselines", ("--set", "duration=0.3")
    made = falls("baseline", SCENES / "fountain.toml", "--baseline", folder, "--seeds", 2, *short)
    assert made.exit_code == 0, made.output
    here = falls("check", SCENES / "fountain.toml", "--baseline", folder, *short, "--all")
    assert here.exit_code == 0 and "exact" in here.stdout and "band" not in here.stdout, here.output
    env = foreign_cpu()
    probe = "import json; from pipeline import regress; print(json.dumps(regress.platform_fingerprint()))"
    elsewhere = json.loads(
        subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, check=True).stdout
    )
    recorded = json.loads((folder / "fountain.json").read_text())["platform"]
    assert elsewhere["numpy_dispatch"] != recorded["numpy_dispatch"]
    assert {k: v for k, v in elsewhere.items() if k != "numpy_dispatch"} == {
        k: v for k, v in recorded.items() if k != "numpy_dispatch"
    }

    def check(*args: str) -> subprocess.CompletedProcess:
        command = [*FALLS, "check", str(SCENES / "fountain.toml"), "--baseline", str(folder), *short, *args]
        return subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)

    banded = check("--all")
    assert banded.returncode == 0, banded.stderr
    assert "band" in banded.stdout and "exact" not in banded.stdout
    assert banded.stdout.strip().endswith("match the baselines")
    moved = check("--set", "collision.enabled=false", "--force")
    assert moved.returncode == 1, moved.stderr
    (line,) = moved.stderr.strip().splitlines()
    assert line.startswith("falls: regression:") and "fountain:coalescences" in line
    assert "REGRESSION" in moved.stdout and "band" in moved.stdout


def test_baseline_with_overrides_is_checked_with_the_same_overrides(tmp_path):
    folder = tmp_path / "baselines"
    short = tmp_path / "fountain.toml"
    short.write_text((SCENES / "fountain.toml").read_text().replace("duration = 3.0", "duration = 0.2"))
    fast = ("--set", "collision.bounce_speed=3")
    assert falls("baseline", short, "--baseline", folder, "--seeds", 1, *fast).exit_code == 0
    assert json.loads((folder / "fountain.json").read_text())["overrides"] == ["collision.bounce_speed=3"]
    assert falls("check", short, "--baseline", folder, *fast).exit_code == 0
    assert "overrides [collision.bounce_speed=3], these runs with []" in one_line_error(
        falls("check", short, "--baseline", folder)
    )


def test_check_errors(tmp_path):
    line = one_line_error(falls("check", SCENES / "veil.toml", "--baseline", tmp_path))
    assert "no baseline for 'veil'" in line
    interrupted = tmp_path / "run"
    interrupted.mkdir()
    manifest = {"status": "interrupted", "scene": "veil", "seed": 9, "scene_file": "veil.toml", "scene_sha256": "0"}
    (interrupted / "manifest.json").write_text(json.dumps(manifest))
    assert "not completed" in one_line_error(falls("check", interrupted, "--baseline", ROOT / "baselines"))


# --- scenes, info, view ------------------------------------------------------------------------


def test_scenes_lists_and_validates(tmp_path):
    result = falls("scenes", SCENES)
    assert result.exit_code == 0
    for name in ("fountain", "obstacle", "horseshoe", "cascade", "veil"):
        assert name in result.output
    shutil.copy(SCENES / "veil.toml", tmp_path / "veil.toml")
    (tmp_path / "broken.toml").write_text('name = "b"\nduration = 1\ndt = 0.01\nmax_particles = 10\nwinds = 3\n')
    result = falls("scenes", tmp_path)
    line = one_line_error(result)
    assert "broken.toml: winds: expected a list" in line and "veil" in result.stdout


def test_info_summarises_a_run(tmp_path):
    out = tmp_path / "run"
    assert falls("run", SCENES / "obstacle.toml", *TINY, "--out", out).exit_code == 0
    result = falls("info", out)
    assert result.exit_code == 0
    assert "obstacle: completed, seed 3, 50/50 steps" in result.output
    assert "recording.rrd" in result.output and "impacts" in result.output and "mass: water" in result.output
    assert "not a run folder" in one_line_error(falls("info", tmp_path))


def test_the_viewer_is_given_memory_for_the_whole_recording():
    # At least the viewer's default (1 GiB), 2x the file otherwise; past 3/4 of the RAM a warning
    # says how to make the recording smaller.
    assert viewer_memory(10_000_000, 16 << 30) == (SERVER_DEFAULT_MEMORY, None)
    assert viewer_memory(3 << 30, 16 << 30) == (6 << 30, None)
    memory, warning = viewer_memory(20 << 30, 16 << 30)
    assert memory == 12 << 30 and "recording.fps" in warning and "oldest" in warning


def test_threads_are_shared_out_among_the_members_running_at_once():
    assert [batch.threads_per_member(w, cores=8) for w in (1, 2, 3, 8, 16)] == [8, 4, 2, 1, 1]


def test_a_run_that_may_write_a_huge_recording_says_so_first(tmp_path, monkeypatch):
    quiet = falls("run", SCENES / "fountain.toml", *TINY, "--out", tmp_path / "small")
    assert quiet.exit_code == 0 and "may reach" not in quiet.output
    manifest = json.loads((tmp_path / "small" / "manifest.json").read_text())
    spec = scenes.load(SCENES / "fountain.toml", ("duration=0.2",))
    assert manifest["recording_bytes_at_most"] == frames.largest_recording(spec.recording, spec.scene)
    info = falls("info", tmp_path / "small")
    assert "kB a frame" in info.output
    monkeypatch.setattr(run_commands, "LARGE_RECORDING", manifest["recording_bytes_at_most"] - 1)
    loud = falls("run", SCENES / "fountain.toml", *TINY, "--out", tmp_path / "loud")
    assert loud.exit_code == 0 and "may reach" in loud.output and "recording.fps" in loud.output
    assert "free where they go" not in loud.output
    # A bound beyond the free space of the disk the run folder goes to (a folder not made yet:
    # its nearest existing ancestor's) is said too, with the room there is.
    monkeypatch.undo()
    monkeypatch.setattr(run_loop, "free_bytes_at", lambda folder: manifest["recording_bytes_at_most"] - 1)
    tight = falls("run", SCENES / "fountain.toml", *TINY, "--out", tmp_path / "new" / "tight")
    assert tight.exit_code == 0 and "may reach" in tight.output and " MB are free where they go" in tight.output


def test_the_free_space_of_a_run_folder_not_made_yet_is_its_nearest_ancestors(tmp_path, monkeypatch):
    monkeypatch.setattr(run_loop, "_free_bytes", lambda folder: folder)  # which folder is asked
    assert run_loop.free_bytes_at(tmp_path / "a" / "b" / "c") == tmp_path


def test_view_errors():
    assert "no such file" in one_line_error(falls("view", "nowhere.rrd"))
    assert "expected a .rrd or .mcap" in one_line_error(falls("view", SCENES / "fountain.toml"))
    assert "no recording" in one_line_error(falls("view", SCENES))


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def listening(port: int) -> set[str]:
    """The addresses on which a socket listens at TCP ``port`` on this machine, as the kernel
    lists them (/proc/net/tcp and tcp6: what was bound, whoever bound it)."""
    found = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, _, hex_port = local.partition(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(address)  # 32-bit words in the host's (little-endian) order
                found.add(str(ipaddress.ip_address(b"".join(raw[k : k + 4][::-1] for k in range(0, len(raw), 4)))))
    return found


@pytest.mark.parametrize("recording", ["recording.rrd", "recording.mcap"])
def test_view_serves_the_web_viewer_without_a_display(tmp_path, recording, processes):
    out = tmp_path / "run"
    assert falls("run", SCENES / "obstacle.toml", *TINY, "--out", out).exit_code == 0
    port, grpc = free_port(), free_port()
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}  # no DISPLAY
    viewer = processes.start(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "view",
            str(out / recording),
            "--port",
            str(port),
            "--grpc-port",
            str(grpc),
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        address = viewer.stdout.readline()
        assert address.startswith(f"web viewer: http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}")
        deadline = time.time() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as page:
                    assert page.status == 200 and b"<html" in page.read().lower()
                    break
            except OSError:
                assert time.time() < deadline, "web viewer did not come up"
                time.sleep(0.5)
        # The server keeps the whole recording (its default 1 GiB drops a long run's start).
        assert "keeps up to 1.1 GB" in address
        commands = []
        for proc in Path("/proc").glob("[0-9]*"):
            try:
                commands.append((proc / "cmdline").read_bytes().split(b"\0"))
            except OSError:
                continue
        rerun = [c for c in commands if b"--serve-web" in c and str(grpc).encode() in c]
        assert rerun and all(c[c.index(b"--server-memory-limit") + 1] == b"1024MiB" for c in rerun)
        # This machine only, as the address printed says (and the README).
        wait_for_port(grpc)
        assert listening(port) == listening(grpc) == {"127.0.0.1"}
    finally:
        viewer.terminate()
        viewer.wait(timeout=30)
    time.sleep(1)
    with socket.socket() as probe:  # the viewer process it started is gone too
        assert probe.connect_ex(("127.0.0.1", port)) != 0


def test_view_binds_every_interface_only_when_asked(tmp_path, processes):
    out = tmp_path / "run"
    made = falls("run", SCENES / "fountain.toml", "--set", "duration=0.02", "--sink", "rerun", "--out", out)
    assert made.exit_code == 0, made.output
    port, grpc = free_port(), free_port()
    command = [sys.executable, "-m", "pipeline.cli", "view", str(out), "--web", "--bind", "0.0.0.0"]
    view = processes.start(
        [*command, "--port", str(port), "--grpc-port", str(grpc)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    address = view.stdout.readline()  # other machines reach it by this one's name
    host = socket.gethostname()
    assert address.startswith(f"web viewer: http://{host}:{port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{grpc}")
    wait_for_port(port)
    wait_for_port(grpc)
    assert listening(port) == listening(grpc) == {"0.0.0.0"}


def test_version_completion_and_help_defaults_that_print():
    from importlib.metadata import version

    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"falls {version('falls')}"
    top = runner.invoke(app, ["--help"]).output
    assert "--install-completion" in top and "--show-completion" in top
    # Defaults with placeholders print (markdown ate "<scene>" before: "outputs//-seed"); a wide
    # terminal, so that rich does not cut the path short.
    help_text = runner.invoke(app, ["run", "--help"], env={"COLUMNS": "200"}).output
    assert "outputs/SCENE/TIME-seedSEED" in help_text and "outputs//-seed" not in help_text


@pytest.mark.parametrize("address", ["lcoal", "bogus://x", "127.0.0.1", "tcp://:8786", "tcp://host:port"])
def test_a_malformed_scheduler_is_one_line_and_exit_2(tmp_path, address):
    args = ["sweep", str(SCENES / "fountain.toml"), "--set", "seed=1,2", "--scheduler", address, "--out", str(tmp_path)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert len(result.output.strip().splitlines()) == 1 and "--scheduler" in result.output
    assert not list(tmp_path.iterdir())  # refused before any member ran


def test_the_recording_carries_a_name_and_the_run_properties(tmp_path):
    """The viewer's recording list shows `scene seed N overrides`; the run's identity is in the
    recording properties (read back with Rerun's own CLI)."""
    out = tmp_path / "run"
    result = runner.invoke(app, ["run", str(SCENES / "fountain.toml"), *TINY, "--sink", "rerun", "--out", str(out)])
    assert result.exit_code == 0, result.output
    printed = readers.rerun_cli("rrd", "print", "-vvv", str(out / "recording.rrd")).stdout
    assert "fountain seed 7 duration=0.2" in printed
    at = printed.index("/__properties/falls")
    block = printed[at : printed.index("Chunk(", at)]  # that chunk's table
    assert all(key in block for key in ("run_id", "scene_sha256", "seed", "overrides", "falls"))
    assert "duration=0.2" in block


def wait_for_port(port: int, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"nothing listens on port {port}")


def rerun_binary() -> str:
    return str(Path(sys.executable).with_name("rerun"))


def test_connect_streams_the_run_to_a_running_viewer_server(tmp_path, processes):
    """`--connect URL` streams to a Rerun server (here `rerun --save`, Rerun's own CLI, which
    writes what it receives) while the run still writes its own complete .rrd."""
    port = free_port()
    # The `rerun` script runs the binary as its child: only ending the group ends the server.
    server = processes.start([rerun_binary(), "--port", str(port), "--save", str(tmp_path / "live.rrd")])
    try:
        wait_for_port(port)
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        args = [
            "run",
            str(SCENES / "fountain.toml"),
            *TINY,
            "--sink",
            "rerun",
            "--connect",
            url,
            "--out",
            str(tmp_path / "r"),
        ]
        result = falls(*args)
        assert result.exit_code == 0, result.output
    finally:
        time.sleep(1.0)
        processes.stop(server)
    live = readers.rrd_summary(tmp_path / "live.rrd")  # a stream saved by the server: no footer
    assert live["/world/water"]["rows"] == readers.rrd_summary(tmp_path / "r" / "recording.rrd")["/world/water"]["rows"]
    assert readers.verify_rrd(tmp_path / "r" / "recording.rrd")[0]


def test_serve_streams_a_run_that_viewers_can_watch_while_it_goes(tmp_path, processes):
    """`--serve` hosts a gRPC server and the web viewer: the page loads, and a viewer client
    (Rerun's CLI, connected while the run goes) receives the recording."""
    web, grpc = free_port(), free_port()
    command = [sys.executable, "-m", "pipeline.cli", "run", str(SCENES / "fountain.toml"), "--set", "duration=1.5"]
    command += [
        "--sink",
        "rerun",
        "--serve",
        "--web-port",
        str(web),
        "--grpc-port",
        str(grpc),
        "--out",
        str(tmp_path / "r"),
    ]
    run = processes.start(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_port(grpc, 60)
    wait_for_port(web, 60)
    # The page and the recording's server listen on this machine only (the address printed).
    assert listening(web) == listening(grpc) == {"127.0.0.1"}
    page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read().decode()
    assert "<html" in page.lower()
    client = processes.start(
        [rerun_binary(), f"rerun+http://127.0.0.1:{grpc}/proxy", "--save", str(tmp_path / "watched.rrd")],
        stderr=subprocess.PIPE,
    )
    _, client_err = client.communicate(timeout=120)
    assert client.returncode == 0, client_err[-2000:]
    _, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    assert not listening(web)  # the page ended with the run
    assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in err
    watched = readers.rrd_summary(tmp_path / "watched.rrd")
    assert watched["/world/water"]["rows"] > 10


def test_live_view_errors_are_one_line():
    scene = str(SCENES / "fountain.toml")
    assert "choose one of" in one_line_error(falls("run", scene, "--serve", "--connect", "default"))
    assert "--connect: expected" in one_line_error(falls("run", scene, "--connect", "http://x"))
    assert "keep the rerun sink" in one_line_error(falls("run", scene, "--serve", "--sink", "mcap"))
    assert "--bind: expected an IP address" in one_line_error(falls("run", scene, "--serve", "--bind", "my-host"))
    assert "--bind: expected an IP address" in one_line_error(falls("view", "x.rrd", "--web", "--bind", "1.2.3"))


@pytest.mark.parametrize(
    "args",
    [
        ["run", SCENES / "fountain.toml", "--seed", "-1"],
        ["run", SCENES / "fountain.toml", "--threads", "0"],
        ["run", SCENES / "fountain.toml", "--sink", "bogus"],
        ["run", SCENES / "fountain.toml", "--bogus"],
        ["run"],
        ["bogus"],
        ["sweep", SCENES / "fountain.toml", "--jobs", "x"],
    ],
    ids=["negative-seed", "zero-threads", "unknown-sink", "unknown-option", "missing-scene", "unknown-command", "jobs"],
)
def test_usage_errors_are_one_line_not_a_box(args):
    # typer draws usage errors in a multi-line box; here they are one line like every other
    # error, exit 2, naming the command and pointing to its --help.
    line = one_line_error(falls(*args))
    assert line.startswith("falls: falls") and "--help" in line and "─" not in line


def test_help_keeps_its_rich_layout():
    result = falls("run", "--help")
    assert result.exit_code == 0 and "Usage: falls run" in result.output and "--max-steps" in result.output
