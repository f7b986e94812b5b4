"""The output folder as shared ground (second part of the hardening issue, its folder findings):
nothing written through a symlink or into a FIFO, nothing deleted that falls did not write, one
writer at a time, and summaries that keep every writer's rows. Each test drives the real CLI
(typer's CliRunner) on real folders and reads what it wrote back with the real readers."""

from __future__ import annotations

import contextlib
import csv
import errno
import fcntl
import json
import os
import shutil
import stat
import subprocess
import tempfile
import threading
from pathlib import Path

import pytest
from conftest import SCENES, one_line_error
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from pipeline import batch, files, runner, scenes
from pipeline.commands import app
from pipeline.manifest import Manifest

cli = CliRunner()
FOUNTAIN = SCENES / "fountain.toml"
TINY = ("--set", "duration=0.02")  # 5 steps
SECRET = b"the user's own bytes\n"


def falls(*args):
    return cli.invoke(app, [str(arg) for arg in args])


def run_into(out: Path, *sinks: str, seed: int | None = None):
    chosen = [item for sink in sinks for item in ("--sink", sink)] or ["--sink", "audio"]
    extra = ["--seed", seed] if seed is not None else []
    return falls("run", FOUNTAIN, *TINY, *chosen, *extra, "--threads", 1, "--out", out)


def kind(path: Path) -> str | None:
    """What is at ``path`` itself (the test's own look, not the code's under test)."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    for name, test in (("symlink", stat.S_ISLNK), ("file", stat.S_ISREG), ("folder", stat.S_ISDIR)):
        if test(mode):
            return name
    return "special"


def tree(root: Path) -> dict[str, tuple]:
    """Everything under ``root`` (itself included), symlinks not followed: relative path ->
    (kind, content or link target)."""
    found: dict[str, tuple] = {}
    for path in [root, *sorted(root.rglob("*"))] if kind(root) == "folder" else [root]:
        what = kind(path)
        content = path.read_bytes() if what == "file" else os.readlink(path) if what == "symlink" else None
        found[str(path.relative_to(root))] = (what, content)
    return found


@pytest.fixture
def outside(tmp_path):
    """A sentinel tree beside the output folder: a file and a folder a symlink may point at."""
    root = tmp_path / "outside"
    (root / "elsewhere").mkdir(parents=True)
    (root / "target").write_bytes(SECRET)
    (root / "elsewhere" / "keep.txt").write_bytes(SECRET)
    return root


# --- symlinks: never written through ---


@pytest.mark.parametrize("name", [".reserve", "manifest.json.tmp"])
def test_a_symlink_at_the_old_temporary_names_is_left_alone_and_its_target_untouched(tmp_path, outside, name):
    out = tmp_path / "R"
    out.mkdir()
    (out / name).symlink_to(outside / "target")
    before = tree(outside)
    result = run_into(out)
    assert result.exit_code == 0, result.output
    assert tree(outside) == before  # not 256 KiB of zeros, not the manifest
    assert os.readlink(out / name) == str(outside / "target")
    assert Manifest.of_run(out).status == "completed"
    assert not list(out.glob(".reserve-*")) and not list(out.glob(".manifest.json.*.tmp"))  # temporaries gone


@pytest.mark.parametrize(
    "name", ["manifest.json", "stats.json", "stats.json.partial", "impacts.wav", "impacts.wav.partial"]
)
def test_a_symlink_where_the_run_writes_is_refused_in_one_line_and_its_target_untouched(tmp_path, outside, name):
    out = tmp_path / "R"
    out.mkdir()
    (out / name).symlink_to(outside / "target")
    before = tree(outside)
    line = one_line_error(run_into(out))
    assert str(out / name) in line and "symbolic link" in line
    assert tree(outside) == before
    assert {p.name for p in out.iterdir()} == {name}  # refused before anything was written


def test_baseline_never_writes_through_a_symlink(tmp_path, outside):
    baselines = tmp_path / "BL"
    baselines.mkdir()
    (baselines / "fountain.json.tmp").symlink_to(outside / "target")
    before = tree(outside)
    args = ("baseline", FOUNTAIN, *TINY, "--seeds", 1, "--jobs", 1, "--baseline", baselines)
    result = falls(*args)
    assert result.exit_code == 0, result.output
    assert tree(outside) == before
    assert json.loads((baselines / "fountain.json").read_text())["scene"] == "fountain"  # the baseline itself
    assert os.readlink(baselines / "fountain.json.tmp") == str(outside / "target")
    # The baseline's own name a symlink: refused, not replaced.
    (baselines / "fountain.json").unlink()
    (baselines / "fountain.json").symlink_to(outside / "target")
    line = one_line_error(falls(*args))
    assert str(baselines / "fountain.json") in line and "symbolic link" in line
    assert tree(outside) == before


# --- what the user put there: never deleted ---


def test_a_users_ply_folder_is_left_alone_by_a_run_without_the_ply_sink(tmp_path):
    out = tmp_path / "R"
    (out / "ply").mkdir(parents=True)
    (out / "ply" / "mine.ply").write_bytes(SECRET)
    result = run_into(out, "audio")
    assert result.exit_code == 0, result.output
    assert (out / "ply" / "mine.ply").read_bytes() == SECRET
    # With the ply sink, the folder is in the way: refused, not emptied.
    line = one_line_error(run_into(out, "ply"))
    assert str(out / "ply") in line and "did not write" in line
    assert (out / "ply" / "mine.ply").read_bytes() == SECRET


def test_a_users_file_in_an_earlier_runs_ply_folder_survives_every_later_run(tmp_path):
    from plyfile import PlyData

    out = tmp_path / "R"
    assert run_into(out, "ply").exit_code == 0
    frames = sorted(p.name for p in (out / "ply").iterdir())
    assert frames and all(PlyData.read(str(out / "ply" / name)) for name in frames)
    (out / "ply" / "mine.ply").write_bytes(SECRET)
    # A run that writes ply again: refused before anything is removed, naming the user's file.
    line = one_line_error(run_into(out, "ply"))
    assert str(out / "ply") in line and "mine.ply" in line
    assert sorted(p.name for p in (out / "ply").iterdir()) == sorted([*frames, "mine.ply"])
    # A run without the ply sink: the earlier run's frames go (they must not pass for this run's), the user's stays.
    result = run_into(out, "audio")
    assert result.exit_code == 0, result.output
    assert [p.name for p in (out / "ply").iterdir()] == ["mine.ply"]
    assert (out / "ply" / "mine.ply").read_bytes() == SECRET
    assert Manifest.of_run(out).files == {"stats.json": "stats.json", "impacts.wav": "impacts.wav"}


def test_a_folder_where_a_file_goes_is_refused_with_its_contents_kept(tmp_path):
    out = tmp_path / "R"
    (out / "stats.json").mkdir(parents=True)
    (out / "stats.json" / "notes.txt").write_bytes(SECRET)
    line = one_line_error(run_into(out))
    assert str(out / "stats.json") in line and "is a folder" in line
    assert (out / "stats.json" / "notes.txt").read_bytes() == SECRET


def test_a_folder_named_like_a_partial_recording_is_kept(tmp_path):
    out = tmp_path / "R"
    (out / "recording.mcap.partial").mkdir(parents=True)
    (out / "recording.mcap.partial" / "notes.txt").write_bytes(SECRET)
    line = one_line_error(run_into(out, "mcap"))  # where the run writes: refused
    assert str(out / "recording.mcap.partial") in line
    result = run_into(out, "audio")  # elsewhere: left alone
    assert result.exit_code == 0, result.output
    assert (out / "recording.mcap.partial" / "notes.txt").read_bytes() == SECRET


def test_a_second_run_removes_only_the_first_runs_own_files(tmp_path):
    from pipeline import readers

    out = tmp_path / "R"
    assert run_into(out, "rerun", "usd").exit_code == 0
    assert readers.verify_rrd(out / "recording.rrd")[0]
    (out / "notes.txt").write_bytes(SECRET)
    result = run_into(out, "audio", seed=3)
    assert result.exit_code == 0, result.output
    assert {p.name for p in out.iterdir()} == {"manifest.json", "stats.json", "impacts.wav", "notes.txt"}
    assert files.read_json(out / "stats.json")["seed"] == 3
    assert (out / "notes.txt").read_bytes() == SECRET


def test_a_killed_runs_reserve_and_partial_files_are_cleared_by_the_next_run(tmp_path):
    """What a SIGKILL leaves (a "running" manifest, the reserve, partial files), copied from a
    real run while it stepped, is the next run's to clear: its manifest lists all of it."""
    killed = tmp_path / "killed"

    class Snapshot:
        name, draws = "snapshot", False

        def open(self, context):
            pass

        def write(self, frame):
            if frame.index == 2:
                shutil.copytree(context_dir, killed, symlinks=True)

        def close(self, status):
            pass

    context_dir = tmp_path / "first"
    spec = scenes.load(FOUNTAIN, ("duration=0.02",))
    assert runner.run(spec, context_dir, sinks=("audio", "ply"), extra_sinks=[Snapshot()]).status == "completed"
    manifest = Manifest.of_run(killed)
    assert manifest.status == "running" and manifest.reserve and (killed / manifest.reserve).is_file()
    assert manifest.files == {"stats.json": "stats.json.partial", "impacts.wav": "impacts.wav.partial"} | {
        "ply": "ply.partial"
    }
    assert (killed / "ply.partial").is_dir()
    result = run_into(killed, "audio")
    assert result.exit_code == 0, result.output
    assert {p.name for p in killed.iterdir()} == {"manifest.json", "stats.json", "impacts.wav"}


# --- FIFOs: no hang ---


@pytest.mark.timeout(120)
def test_fifos_in_the_run_folder_are_left_alone_or_refused_never_opened(tmp_path):
    out = tmp_path / "R"
    out.mkdir()
    for name in (".reserve", "manifest.json.tmp"):
        os.mkfifo(out / name)
    result = run_into(out)  # names the run no longer writes: left alone
    assert result.exit_code == 0, result.output
    assert all(kind(out / name) == "special" for name in (".reserve", "manifest.json.tmp"))
    os.mkfifo(out / "impacts.wav.partial")  # where the run writes: refused
    line = one_line_error(run_into(out))
    assert str(out / "impacts.wav.partial") in line and "pipe" in line
    assert kind(out / "impacts.wav.partial") == "special"


@pytest.mark.timeout(120)
def test_schema_and_preview_out_a_fifo_or_symlink_are_one_line_not_a_hang(tmp_path, outside):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    link = tmp_path / "link.json"
    link.symlink_to(outside / "target")
    before = tree(outside)
    for out in (fifo, link):
        assert str(out) in one_line_error(falls("schema", "--out", out))
        assert str(out) in one_line_error(falls("preview", FOUNTAIN, "--no-view", "--out", out))
    assert kind(fifo) == "special" and tree(outside) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left
    # A regular file is replaced, atomically, with what reads back.
    schema = tmp_path / "scene.schema.json"
    schema.write_text("old")
    assert falls("schema", "--out", schema).exit_code == 0
    assert json.loads(schema.read_text())["title"]
    from pipeline import readers

    preview = tmp_path / "aim.rrd"
    assert falls("preview", FOUNTAIN, "--no-view", "--out", preview).exit_code == 0
    assert readers.verify_rrd(preview)[0]


# --- export ---


@pytest.fixture
def completed(tmp_path):
    """A completed seed-7 run folder (stats and sound only), for export."""
    out = tmp_path / "run"
    result = run_into(out, "audio", seed=7)
    assert result.exit_code == 0, result.output
    return out


def export(run: Path, form: str = "usd"):
    return falls("export", run, "--format", form, "--threads", 1)


def test_export_refuses_a_users_folder_or_a_symlink_where_its_cache_goes(completed, outside):
    (completed / "recording.usdc").mkdir()
    (completed / "recording.usdc" / "notes.txt").write_bytes(SECRET)
    line = one_line_error(export(completed))
    assert str(completed / "recording.usdc") in line and "is a folder" in line
    assert (completed / "recording.usdc" / "notes.txt").read_bytes() == SECRET
    (completed / "ply").symlink_to(outside / "elsewhere")
    before = tree(outside)
    line = one_line_error(export(completed, "ply"))
    assert str(completed / "ply") in line and "symbolic link" in line
    assert tree(outside) == before
    assert not list(completed.glob(".export-*"))  # the scratch folder went with the refusal


def test_export_replaces_its_own_cache_and_lists_it_for_later_runs(completed):
    from plyfile import PlyData
    from pxr import Usd

    assert export(completed).exit_code == 0
    assert export(completed).exit_code == 0  # its own, listed in the manifest: replaced
    stage = Usd.Stage.Open(str(completed / "recording.usdc"))
    assert stage.GetRootLayer().customLayerData["seed"] == "7"
    assert export(completed, "ply").exit_code == 0
    frames = sorted((completed / "ply").iterdir())
    assert frames and PlyData.read(str(frames[0]))
    (completed / "ply" / "mine.ply").write_bytes(SECRET)
    line = one_line_error(export(completed, "ply"))
    assert str(completed / "ply") in line and "mine.ply" in line
    listed = Manifest.of_run(completed).files
    assert listed is not None and listed["recording.usdc"] == "recording.usdc" and listed["ply"] == "ply"
    # A later run into the folder removes the caches falls wrote, and only them.
    result = run_into(completed, "audio", seed=7)
    assert result.exit_code == 0, result.output
    assert not (completed / "recording.usdc").exists()
    assert [p.name for p in (completed / "ply").iterdir()] == ["mine.ply"]


def _mount_tmpfs(mount: Path, size: str) -> None:
    mount.mkdir()
    command = ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount)]
    if os.geteuid() != 0 or subprocess.run(command).returncode:
        pytest.skip("needs root to mount a small tmpfs")


@pytest.fixture
def disk(tmp_path):
    """A small file system (tmpfs, root only), unmounted afterwards."""
    mount = tmp_path / "disk"
    _mount_tmpfs(mount, "4m")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def test_export_into_a_read_only_folder_is_one_line(tmp_path):
    mount = tmp_path / "ro"
    if os.geteuid() != 0:  # a folder without write permission does it for anyone but root
        mount.mkdir()
        result = run_into(mount / "run", "audio")
        assert result.exit_code == 0, result.output
        (mount / "run").chmod(0o555)
    else:  # root writes anywhere: a file system mounted read-only
        _mount_tmpfs(mount, "4m")
    try:
        if os.geteuid() == 0:
            assert run_into(mount / "run", "audio").exit_code == 0
            subprocess.run(["mount", "-o", "remount,ro", str(mount)], check=True)
        before = tree(mount / "run")
        line = one_line_error(export(mount / "run"))
        assert str(mount / "run") in line and "cannot write the export there" in line
        assert tree(mount / "run") == before
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", "-l", str(mount)], check=False)
        else:
            (mount / "run").chmod(0o755)


@pytest.mark.parametrize("left", [0, 64 * 1024, 600 * 1024])
def test_export_on_a_full_disk_is_one_line_and_leaves_the_run_as_it_was(disk, left):
    run = disk / "run"
    assert run_into(run, "audio").exit_code == 0
    before = tree(run)
    filler = disk / "filler"
    with filler.open("wb") as stream:  # fill the disk up ...
        with contextlib.suppress(OSError):
            while True:
                stream.write(b"\0" * 65536)
                stream.flush()
    os.truncate(filler, max(0, filler.stat().st_size - left))  # ... then leave ``left`` bytes
    result = export(run)
    assert result.exit_code in (1, 2), result.output
    line = one_line_error(result, result.exit_code)
    assert "export" in line or "No space" in line
    assert tree(run) == before  # the scratch folder gone, no cache, the manifest as it was


def test_an_export_beside_a_run_into_the_same_folder_is_refused(completed):
    """The run (seed 99) holds its folder while it writes: an export started then is refused,
    so no seed-7 cache lands in the seed-99 run."""
    outcome = {}

    class ExportNow:
        name, draws = "export-now", False

        def open(self, context):
            outcome["export"] = export(completed)

        def write(self, frame):
            pass

        def close(self, status):
            pass

    spec = scenes.load(FOUNTAIN, ("duration=0.02",))
    result = runner.run(spec, completed, seed=99, sinks=("audio",), extra_sinks=[ExportNow()])
    assert result.status == "completed"
    assert "another run is writing into this folder" in one_line_error(outcome["export"])
    assert not (completed / "recording.usdc").exists()


def test_a_run_beside_an_export_of_the_same_folder_is_refused(completed, monkeypatch):
    """The export holds the run folder while it simulates the run again: a seed-99 run into
    the folder then is refused, and the cache is the seed-7 run's, as the manifest says."""
    from pxr import Usd

    real = runner.run
    outcome = {}

    def run_beside(spec, out_dir, **options):
        if Path(out_dir).name.startswith(".export-"):  # the export's own re-run: try a run beside it
            try:
                real(scenes.load(FOUNTAIN, ("duration=0.02",)), completed, seed=99, sinks=("audio",))
            except files.FileProblem as error:
                outcome["refused"] = str(error)
        return real(spec, out_dir, **options)

    monkeypatch.setattr(runner, "run", run_beside)
    result = export(completed)
    assert result.exit_code == 0, result.output
    assert "another run is writing into this folder" in outcome["refused"]
    stage = Usd.Stage.Open(str(completed / "recording.usdc"))
    assert stage.GetRootLayer().customLayerData["seed"] == "7" == str(Manifest.of_run(completed).seed)


# --- the lock itself ---


def test_the_lock_refuses_a_second_writer_and_falls_back_to_a_safe_lock_file(tmp_path, monkeypatch, outside):
    folder = tmp_path / "R"
    folder.mkdir()
    with files.locked(folder):
        with pytest.raises(files.FolderBusy, match="another run is writing into this folder"):
            with files.locked(folder, wait=0.1):
                pass
    assert not list(folder.iterdir())  # no lock file where the folder itself locks
    real = fcntl.flock

    def no_folder_locks(handle, operation):  # as on NFS: flock is a byte-range lock there
        if os.path.isdir(f"/proc/self/fd/{handle}"):
            raise OSError(errno.EBADF, "Bad file descriptor")
        return real(handle, operation)

    monkeypatch.setattr(fcntl, "flock", no_folder_locks)
    with files.locked(folder):
        with pytest.raises(files.FolderBusy):
            with files.locked(folder):
                pass
    assert kind(folder / files.LOCK_FILE) == "file"
    (folder / files.LOCK_FILE).unlink()
    (folder / files.LOCK_FILE).symlink_to(outside / "target")
    before = tree(outside)
    with pytest.raises(files.FileProblem, match="symbolic link"):
        with files.locked(folder):
            pass
    (folder / files.LOCK_FILE).unlink()
    os.mkfifo(folder / files.LOCK_FILE)
    with pytest.raises(files.FileProblem, match="pipe"):
        with files.locked(folder):
            pass
    assert tree(outside) == before


# --- sweep summaries ---


def sweep(out: Path, *values: str):
    return falls("sweep", FOUNTAIN, *TINY, "--set", *values, "--stats-only", "-j", 1, "--out", out)


def summary_rows(out: Path) -> tuple[list[dict], list[dict]]:
    with (out / "summary.csv").open(newline="") as stream:
        return files.read_json(out / "summary.json"), list(csv.DictReader(stream))


def test_two_sweeps_into_one_folder_keep_both_views(tmp_path):
    out = tmp_path / "S"
    first = sweep(out, "collision.bounce_speed=0.5,1")
    assert first.exit_code == 0, first.output
    second = sweep(out, "seed=1,2")
    assert second.exit_code == 0, second.output
    rows, table = summary_rows(out)
    labels = [row["label"] for row in rows]
    assert len(labels) == 4 and any("bounce_speed" in label for label in labels)
    assert any("seed=1" in label for label in labels)
    assert [row["label"] for row in table] == labels
    # The same sweep again (resumed): its rows replace themselves, the other sweep's stay.
    again = sweep(out, "seed=1,2")
    assert again.exit_code == 0 and "resuming: 2 of 2" in again.output
    assert [row["label"] for row in summary_rows(out)[0]] == labels


def test_a_sweep_summary_waits_for_another_writer_then_refuses(tmp_path, monkeypatch):
    out = tmp_path / "S"
    out.mkdir()
    released = threading.Event()
    holding = threading.Event()

    def hold(seconds: float) -> None:
        with files.locked(out):
            holding.set()
            released.wait(seconds)

    # Held a moment (another sweep writing its summary): this one waits, then merges.
    holder = threading.Thread(target=hold, args=(1.0,))
    holder.start()
    holding.wait()
    result = sweep(out, "seed=1,2")
    holder.join()
    assert result.exit_code == 0, result.output
    assert len(summary_rows(out)[0]) == 2
    # Held for longer than a summary waits: one line, exit 2, the summary as it was.
    monkeypatch.setattr(batch, "SUMMARY_WAIT", 0.2)
    before = (out / "summary.json").read_bytes()
    holding.clear()
    holder = threading.Thread(target=hold, args=(60.0,))
    holder.start()
    holding.wait()
    try:
        line = one_line_error(sweep(out, "seed=3,4"))
    finally:
        released.set()
        holder.join()
    assert str(out) in line and "another run is writing into this folder" in line
    assert (out / "summary.json").read_bytes() == before


def test_a_damaged_or_linked_summary_is_refused_not_overwritten(tmp_path, outside):
    out = tmp_path / "S"
    out.mkdir()
    (out / "summary.json").write_text('{"not": "rows"}')
    line = one_line_error(sweep(out, "seed=1,2"))
    assert str(out / "summary.json") in line and "damaged summary" in line
    assert (out / "summary.json").read_text() == '{"not": "rows"}'
    (out / "summary.json").unlink()
    (out / "summary.json").symlink_to(outside / "target")
    before = tree(outside)
    line = one_line_error(sweep(out, "seed=1,2"))
    assert str(out / "summary.json") in line and "symbolic link" in line
    assert tree(outside) == before


# --- property: whatever the folder holds ---

#: Names a run writes (final and partial), the old fixed temporaries, and a summary's.
FILE_NAMES = [
    *(
        f"{name}{partial}"
        for name in ("stats.json", "impacts.wav", "recording.rrd", "recording.mcap")
        for partial in ("", ".partial")
    ),
    *("recording.usdc", "recording.partial.usdc", ".reserve", "manifest.json", "manifest.json.tmp"),
]
FOLDER_NAMES = ["ply", "ply.partial"]
#: What the user puts at a name: a symlink to a file, to a folder or to nothing outside, a FIFO,
#: a folder holding a file, a regular file, a folder of "frames" of the user's own.
KINDS = ["link-file", "link-folder", "link-missing", "fifo", "folder", "file", "frames"]
SINK_NAMES = ["rerun", "mcap", "audio", "usd", "ply"]


def place(path: Path, what: str, outside: Path) -> None:
    if what == "link-file":
        path.symlink_to(outside / "target")
    elif what == "link-folder":
        path.symlink_to(outside / "elsewhere")
    elif what == "link-missing":
        path.symlink_to(outside / "missing")  # writing through it would make a file outside
    elif what == "fifo":
        os.mkfifo(path)
    elif what == "folder":
        path.mkdir()
        (path / "notes.txt").write_bytes(SECRET)
    elif what == "frames":
        path.mkdir()
        (path / "water_00000.ply").write_bytes(SECRET)  # named like a frame, but not falls'
    else:
        path.write_bytes(SECRET)


@pytest.mark.slow
@pytest.mark.timeout(300)
@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    contents=st.dictionaries(st.sampled_from(FILE_NAMES + FOLDER_NAMES), st.sampled_from(KINDS), max_size=4),
    sinks=st.lists(st.sampled_from(SINK_NAMES), unique=True, max_size=3),
    earlier=st.sampled_from([(), ("audio",), ("ply", "usd")]),
    mine_in_ply=st.booleans(),
)
def test_whatever_the_output_folder_holds_the_run_completes_or_refuses_and_keeps_it(
    tmp_path, contents, sinks, earlier, mine_in_ply
):
    """Symlinks, FIFOs, folders where files go and files where folders go, at the names a run
    writes, with or without an earlier run's files: exit 0 or 2 (one line naming the path), no
    hang (the timeout), nothing outside the folder written or deleted, nothing the user put
    there deleted, and on exit 0 a completed run whose files read back."""
    root = Path(tempfile.mkdtemp(dir=tmp_path))
    outside = root / "outside"
    (outside / "elsewhere").mkdir(parents=True)
    (outside / "target").write_bytes(SECRET)
    (outside / "elsewhere" / "keep.txt").write_bytes(SECRET)
    out = root / "R"
    out.mkdir()
    listed: set[str] = set()
    if earlier:  # an earlier run's files: its own to replace (the user's things go elsewhere)
        assert run_into(out, *earlier).exit_code == 0
        listed = set((Manifest.of_run(out).files or {}).values()) | {"manifest.json"}
    placed = []
    for name, what in contents.items():
        if name not in listed:
            place(out / name, what, outside)
            placed.append(name)
    if mine_in_ply and kind(out / "ply") == "folder":  # a user's file in a folder, the earlier run's or not
        (out / "ply" / "mine.ply").write_bytes(SECRET)
        placed.append("ply/mine.ply")
    users = {name: tree(out / name) for name in placed}
    before = tree(outside)
    result = run_into(out, *sinks) if sinks else falls("run", FOUNTAIN, *TINY, "--sink", "audio", "--out", out)
    assert result.exit_code in (0, 2), result.output
    assert "Traceback" not in result.output
    event(f"exit {result.exit_code}")
    if result.exit_code == 2:
        line = one_line_error(result)
        assert str(out) in line, line
    else:
        manifest = Manifest.of_run(out)
        assert manifest.status == "completed" and manifest.reserve is None
        for name in (manifest.files or {}).values():
            assert kind(out / name) == ("folder" if name == "ply" else "file"), name
        assert files.read_json(out / "stats.json")["steps"] == 5
    assert tree(outside) == before  # nothing outside written or deleted
    for name, kept in users.items():  # nothing the user put there deleted or changed
        assert tree(out / name) == kept, name
    assert not list(out.glob(".reserve-*")) and not list(out.glob(".*.tmp"))  # no temporary left
    shutil.rmtree(root)
