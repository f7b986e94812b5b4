"""Real signals at every moment of a run: exit 130 (SIGINT) or 143 (SIGTERM), a manifest
that says "interrupted" (or "completed" only if every file was written), partial files that
Rerun's and MCAP's own checkers read, and one line on stderr, never a traceback."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, SCENES, wait_for
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from pipeline import readers, runner, scenes
from pipeline.sinks import mcap

FALLS = [sys.executable, "-c", "from pipeline.entry import main; main()"]  # what the `falls` script runs


@pytest.fixture
def start(processes):
    """``start(ARGS..., out=DIR)``: ``falls ARGS`` in a subprocess with SIGINT at its default (a
    shell's background job would ignore it; a person's Ctrl-C never is), in a process group that
    is killed when the test ends (:func:`conftest.processes`)."""

    def start(*args, out=None):
        return processes(
            [*FALLS, *map(str, args), *(["--out", str(out)] if out else [])],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )

    return start


def stepping(out):
    """True once a run in ``out`` has written some steps (its MCAP has a chunk on disk)."""
    mcap = out / "recording.mcap.partial"
    return mcap.exists() and mcap.stat().st_size > 50_000


def finish(process, code):
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == code, stderr
    assert "Traceback" not in stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "interrupted" in lines[0], stderr
    return lines[0]


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["int", "term"])
def test_a_signal_while_stepping_ends_the_run_with_readable_partials(start, tmp_path, signum, code):
    out = tmp_path / "run"
    process = start("run", SCENES / "horseshoe.toml", out=out)
    wait_for(lambda: stepping(out), "the run stepping", process=process)
    process.send_signal(signum)
    finish(process, code)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["signal"] == signal.Signals(signum).name
    assert not (out / "recording.rrd").exists() and not (out / "recording.mcap").exists()
    assert readers.verify_rrd(out / "recording.rrd.partial", footer=False)[0]
    assert readers.check_mcap(out / "recording.mcap.partial", recover=True)[0]


def caught(pid: int) -> int:
    """The mask of signals process ``pid`` has handlers for (``SigCgt`` in /proc; bit n-1 is signal n)."""
    for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return int(line.split()[1], 16)
    return 0


def handling_signals(pid: int) -> bool:
    """True once falls' own handlers are installed (its entry point's first act): Python alone
    catches SIGINT, never SIGTERM, so a handler for SIGTERM is falls'."""
    try:
        return bool(caught(pid) >> (signal.SIGTERM - 1) & 1)
    except OSError:
        return False


def loaded(pid: int, library: str) -> bool:
    """True once process ``pid`` has mapped a shared library whose path holds ``library`` (an
    extension module being imported, or imported)."""
    try:
        return library in (Path("/proc") / str(pid) / "maps").read_text()
    except OSError:
        return False


#: Moments of a run's start-up, each as the test sees it from outside: falls' handlers are in
#: place (its imports begin), numpy's core is loaded (an extension module's import, early),
#: rerun's bindings are loaded (the recording SDK's Python part, late in the imports), the run
#: has written its manifest (the scene is built next: its kernels loaded or compiled), the
#: sinks are opening (the Rerun file is made; the statistics' sink opened before it). Only the
#: first looks at the handlers: the others are reached whether or not falls has installed any.
START_UP = {
    "handlers": lambda pid, out: handling_signals(pid),
    "numpy": lambda pid, out: loaded(pid, "_multiarray_umath"),
    "rerun": lambda pid, out: loaded(pid, "rerun_bindings"),
    "manifest": lambda pid, out: (out / "manifest.json").exists(),
    "sinks": lambda pid, out: (out / "recording.rrd.partial").exists(),
}


@pytest.mark.parametrize("moment", list(START_UP))
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["int", "term"])
def test_a_signal_during_start_up_is_one_line_and_its_exit_code(start, tmp_path, signum, code, moment):
    # Imports, scene loading and the sinks' opening take about a second: a signal at any of
    # these moments ends the command cleanly; a manifest, if one was written, is not "running".
    # The signal goes once the process has demonstrably reached the moment (before falls'
    # handlers are in place, while Python itself starts, the signal is Python's to answer).
    out = tmp_path / "run"
    process = start("run", SCENES / "fountain.toml", out=out)
    wait_for(lambda: START_UP[moment](process.pid, out), f"start-up moment {moment!r}", process=process)
    process.send_signal(signum)
    finish(process, code)
    if moment in ("manifest", "sinks"):
        assert (out / "manifest.json").exists()
    if (out / "manifest.json").exists():
        assert json.loads((out / "manifest.json").read_text())["status"] in ("interrupted", "completed")


def test_a_second_ctrl_c_while_closing_waits_for_the_files(start, tmp_path):
    out = tmp_path / "run"
    process = start("run", SCENES / "horseshoe.toml", out=out)
    wait_for(lambda: stepping(out), "the run stepping", process=process)
    process.send_signal(signal.SIGINT)
    # More Ctrl-C while the sinks close, each once the closing has demonstrably got that far:
    # the statistics are written (the first to close), then the sound (before the recordings).
    for closed in ("stats.json.partial", "impacts.wav.partial"):
        wait_for(lambda: (out / closed).exists() or process.poll() is not None, f"{closed} written")  # noqa: B023
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
    finish(process, 130)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted"
    assert sorted(p.name for p in out.iterdir() if not p.name.endswith(".partial")) == ["manifest.json"]
    assert readers.verify_rrd(out / "recording.rrd.partial")[0]  # closed cleanly: footer and all
    assert readers.check_mcap(out / "recording.mcap.partial")[0]


class SignalOn:
    """A sink that sends this process ``signum`` when the run opens it, or when it closes."""

    name = "signal"
    draws = False

    def __init__(self, moment: str, signum=signal.SIGINT, repeat: int = 1):
        self.moment, self.signum, self.repeat = moment, signum, repeat

    def _send(self):
        for _ in range(self.repeat):
            # A real signal to this thread (the run's main thread), whose handler Python runs
            # before raise_signal returns: each one is handled before the next is sent. (With
            # a kill() to the process and 10 ms to handle it, one run under load ended before
            # its handler had run.)
            signal.raise_signal(self.signum)

    def open(self, context):
        if self.moment == "open":
            self._send()

    def write(self, frame):
        pass

    def close(self, status):
        if self.moment == "close":
            self._send()


def test_a_signal_while_the_sinks_open_marks_the_run_interrupted(tmp_path):
    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.2",))
    result = runner.run(spec, tmp_path, extra_sinks=[SignalOn("open", signal.SIGTERM)])
    assert result.status == "interrupted" and result.manifest["steps_done"] == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["signal"] == "SIGTERM"
    assert readers.verify_rrd(tmp_path / "recording.rrd.partial")[0]
    # The MCAP too was closed, with its sound of no samples (which once raised and left it open).
    assert readers.check_mcap(tmp_path / "recording.mcap.partial")[0]
    assert not mcap.WRITE_ERRORS.sinks


def test_signals_while_the_files_close_leave_them_closed_and_the_run_interrupted(tmp_path):
    # Every step ran; Ctrl-C (twice) while the files close waits for them: they are closed
    # properly, but a signal came before every file was written, so the run is "interrupted"
    # and they keep their .partial names (it said "completed", and renamed them, before).
    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.2",))
    result = runner.run(spec, tmp_path, extra_sinks=[SignalOn("close", repeat=2)])
    assert result.status == "interrupted" and result.manifest["signal"] == "SIGINT"
    assert result.manifest["steps_done"] == result.manifest["steps"]
    assert json.loads((tmp_path / "manifest.json").read_text())["status"] == "interrupted"
    assert readers.verify_rrd(tmp_path / "recording.rrd.partial")[0]  # footer and all
    assert readers.check_mcap(tmp_path / "recording.mcap.partial")[0]
    assert not {"recording.rrd", "recording.mcap", "impacts.wav", "stats.json"} & {p.name for p in tmp_path.iterdir()}


class SignalInFinalizer:
    """A sink that, at step ``step``, drops an object whose finalizer sends this process
    ``signum``: the handler then runs inside ``__del__``, as it did inside llvmlite's
    ``ObjectRef.__del__`` while numba compiled (1 run in 12 at half its steps)."""

    name = "finalizer"
    draws = False

    def __init__(self, step: int, signum=signal.SIGTERM):
        self.step, self.signum = step, signum

    def open(self, context):
        pass

    def write(self, frame):
        if frame.index == self.step:
            signum = self.signum

            class Doomed:
                def __del__(self):
                    signal.raise_signal(signum)  # its handler runs before this returns: in __del__

            Doomed()  # made and dropped at once: its finalizer runs here

    def close(self, status):
        pass


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["term", "int"])
def test_a_signal_that_arrives_inside_a_finalizer_still_stops_the_run(tmp_path, signum):
    # A handler that raised put the exception into __del__, where Python prints and swallows
    # it: the run went on to the end. The handler only remembers it; the step loop stops.
    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.2",))
    result = runner.run(spec, tmp_path, extra_sinks=[SignalInFinalizer(10, signum)])
    assert result.status == "interrupted" and result.manifest["signal"] == signal.Signals(signum).name
    assert result.manifest["steps_done"] == 11 < result.manifest["steps"]
    assert json.loads((tmp_path / "manifest.json").read_text())["status"] == "interrupted"


def test_a_second_writer_into_the_same_run_folder_is_refused(start, tmp_path):
    out = tmp_path / "run"
    first = start("run", SCENES / "horseshoe.toml", out=out)
    try:
        wait_for(lambda: stepping(out), "the first run stepping", process=first)
        second = subprocess.run(
            [*FALLS, "run", str(SCENES / "fountain.toml"), "--out", str(out)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert second.returncode == 2 and "another run is writing into this folder" in second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=120)
    assert json.loads((out / "manifest.json").read_text())["scene"] == "horseshoe"  # the first run's, untouched


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB file system (tmpfs; needs root), unmounted afterwards."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)]).returncode:
        pytest.skip("needs root to mount a small tmpfs")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.mark.parametrize("duration", ["0.5", "3"])
def test_a_full_disk_fails_the_run_without_hanging_or_renaming(start, small_disk, duration):
    # The 3 MB disk fills near a 0.4 s run's end (while it steps or as its files close); a 3 s
    # run fills it while stepping and stops there, at once (the Rerun and Foxglove SDKs only
    # log their write errors: before, it simulated to its end and printed thousands of them).
    # Either way the run never hangs, says why in one line, no file gets its final name, and
    # the manifest (room for it was kept aside) says failed.
    out = small_disk / "run"
    process = start("run", SCENES / "fountain.toml", "--set", f"duration={duration}", out=out)
    _, stderr = process.communicate(timeout=180)
    assert process.returncode == 1 and "Traceback" not in stderr, stderr
    # Before it starts, the run notes that its recordings may outgrow the disk; then one line.
    note, line = stderr.strip().splitlines()
    assert note.startswith("falls: note: the recordings may reach") and "MB are free where they go" in note, stderr
    assert line.startswith("falls: run failed: the disk filled up"), stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "failed" and "disk filled up" in manifest["error"]
    if duration == "3":  # stopped long before its 750 steps
        assert manifest["steps_done"] < 375, manifest["steps_done"]
    finals = {"recording.rrd", "recording.mcap", "impacts.wav", "stats.json"}
    assert not finals & {p.name for p in out.iterdir()}


def test_an_mcap_writer_that_fails_stops_the_run_with_its_error_and_prints_nothing(small_disk, monkeypatch, capfd):
    # The Foxglove SDK logs each message it could not write, and raises nothing until the file
    # is closed. With the free-space check out of the way, the MCAP writer itself meets the
    # full disk: the sink takes the SDK's first warning as its failure and raises it at the
    # next step, so the run stops there, and not one of the warnings reaches stderr.
    monkeypatch.setattr(runner, "STOP_BYTES", 0)
    spec = scenes.load(SCENES / "fountain.toml", ("duration=3",))
    result = runner.run(spec, small_disk / "run", sinks=("mcap",))
    assert result.status == "failed"
    manifest = json.loads((small_disk / "run" / "manifest.json").read_text())
    assert "MCAP writer failed" in manifest["error"] and "StorageFull" in manifest["error"], manifest["error"]
    assert manifest["steps_done"] < spec.scene.step_count
    assert "error logging message" not in capfd.readouterr().err
    logger = logging.getLogger(mcap.WriteErrors.LOGGER)
    assert mcap.WRITE_ERRORS not in logger.handlers and logger.propagate  # the handler went with the sink


class PeekAt:
    """A sink that reads the MCAP written so far (as a reader would after a kill -9) at a step."""

    name = "peek"
    draws = False

    def __init__(self, step: int):
        self.step, self.messages = step, None

    def open(self, context):
        self.path = context.out_dir / "recording.mcap.partial"

    def write(self, frame):
        if frame.index == self.step:  # the run waits here while the MCAP sink's own thread writes
            self.messages = wait_for(self.read, "an MCAP chunk on disk a few steps in")

    def read(self):
        messages = readers.mcap_messages(self.path, recover=True)
        return messages if messages.get("/solids") and messages.get("/stats") else None

    def close(self, status):
        pass


def test_a_run_cut_short_early_leaves_a_readable_mcap(tmp_path):
    # The MCAP's first chunk is small: a few steps in, the file on disk already holds messages
    # a recovering reader gets (with 1 MB chunks from the start it held none for many steps).
    spec = scenes.load(SCENES / "fountain.toml", ("duration=0.2",))
    peek = PeekAt(5)
    result = runner.run(spec, tmp_path, extra_sinks=[peek])
    assert result.status == "completed", result.error  # the peek's wait for a chunk on disk ended
    assert peek.messages["/solids"] and peek.messages["/stats"]


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["int", "term"])
def test_a_signal_to_a_sweep_stops_its_members_and_never_hangs(start, tmp_path, signum, code):
    # The pool's members get SIGTERM and close their files; the queued ones never start; the
    # sweep exits with the signal's code instead of waiting on its pool (finish() waits 120 s
    # at most; the members it stopped say "interrupted", where waiting would let them complete).
    # The signal goes once two members are stepping (their MCAPs show it; the start-up's
    # moments are the case above).
    out = tmp_path / "sweep"
    process = start("sweep", SCENES / "fountain.toml", "--set", "seed=1,2,3,4,5,6", "--set", "duration=2",
                    "-j", "2", "--sink", "mcap", out=out)  # fmt: skip
    running = wait_for(lambda: members_stepping(out), "two members stepping at once", process=process)
    process.send_signal(signum)
    finish(process, code)
    # Only the members running started (none queued after them), and each says "interrupted".
    assert statuses(out) == dict.fromkeys(running, "interrupted")


def members_stepping(out, count: int = 2) -> list[str] | None:
    """The members of a sweep or batch in ``out`` that are stepping (manifest "running", some
    steps in the MCAP), if ``count`` are (with 2: both pool workers busy)."""
    running = []
    for manifest in out.glob("*/manifest.json"):
        with contextlib.suppress(OSError, ValueError):  # not there yet, or being replaced
            if json.loads(manifest.read_text())["status"] == "running" and stepping(manifest.parent):
                running.append(manifest.parent.name)
    return running if len(running) >= count else None


def statuses(out) -> dict[str, str]:
    """The status in the manifest of every member under ``out`` that wrote one, by folder."""
    found = {}
    for manifest in out.glob("*/manifest.json"):
        with contextlib.suppress(OSError, ValueError):
            found[manifest.parent.name] = json.loads(manifest.read_text())["status"]
    return found


def group_members(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group ``pgid``."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after the command's name
            if int(fields[2]) == pgid and fields[0] != "Z":
                found.append(int(stat.parent.name))
    return found


def test_a_signal_to_a_sequential_sweep_starts_no_further_member(start, tmp_path):
    # With -j 1 the members run one after the other in the sweep's own process: the first,
    # stopped by Ctrl-C, said "interrupted", and the three after it then ran to "completed".
    out = tmp_path / "sweep"
    process = start("sweep", SCENES / "fountain.toml", "--set", "seed=1,2,3,4", "--set", "duration=2",
                    "-j", "1", "--sink", "mcap", out=out)  # fmt: skip
    (first,) = wait_for(lambda: members_stepping(out, 1), "the first member stepping", process=process)
    process.send_signal(signal.SIGINT)
    finish(process, 130)
    assert statuses(out) == {first: "interrupted"}


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["int", "term"])
def test_a_signal_to_a_batch_starts_none_of_its_queued_members(start, tmp_path, signum, code):
    # Four scenes on two workers: the pool hands a worker its next member before the one it
    # runs has ended, and a worker whose run the SIGTERM stopped then ran that one to
    # "completed". A worker told to stop starts nothing more.
    folder = tmp_path / "scenes"
    folder.mkdir()
    for name in "abcd":
        (folder / f"{name}.toml").write_text((SCENES / "fountain.toml").read_text())
    out = tmp_path / "batch"
    process = start("batch", folder, "--set", "duration=2", "-j", "2", "--sink", "mcap", out=out)
    running = wait_for(lambda: members_stepping(out), "two members stepping at once", process=process)
    process.send_signal(signum)
    finish(process, code)
    assert statuses(out) == dict.fromkeys(running, "interrupted")


def test_a_signal_to_a_sweep_on_a_local_dask_cluster_leaves_every_manifest_final(start, tmp_path):
    # The members run on the Dask workers' threads, where no signal handler reaches them: the
    # cluster was closed under them and their manifests stayed "running". The workers are told
    # to stop their runs, which close their files, before the cluster closes.
    out = tmp_path / "sweep"
    process = start("sweep", SCENES / "fountain.toml", "--set", "seed=1,2,3,4", "--set", "duration=2",
                    "-j", "2", "--scheduler", "local", "--sink", "mcap", out=out)  # fmt: skip
    running = wait_for(lambda: members_stepping(out), "two members stepping at once", process=process)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 143 and "Traceback" not in stderr, stderr
    said = [line for line in stderr.splitlines() if line.strip() and "Dask dashboard at" not in line]
    assert said == ["falls: interrupted"], stderr
    assert statuses(out) == dict.fromkeys(running, "interrupted")


def test_two_ctrl_c_at_the_terminal_are_one_line_and_leave_no_process(start, tmp_path):
    # A terminal sends Ctrl-C to the whole foreground process group, the pool's workers too:
    # two of them 0.3 s apart printed 23 lines of KeyboardInterrupt tracebacks from workers
    # that had closed their member's files and sat idle. The workers leave Ctrl-C to the
    # batch, which stops them with SIGTERM.
    out = tmp_path / "sweep"
    process = start("sweep", SCENES / "fountain.toml", "--set", "seed=1,2,3,4,5,6", "--set", "duration=2",
                    "-j", "2", "--sink", "mcap", out=out)  # fmt: skip
    wait_for(lambda: members_stepping(out), "two members stepping at once", process=process)
    os.killpg(process.pid, signal.SIGINT)
    time.sleep(0.3)  # the gap between the two Ctrl-C (the case itself, not a synchronisation)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGINT)
    finish(process, 130)
    assert set(statuses(out).values()) == {"interrupted"}
    wait_for(lambda: not group_members(process.pid), "every process of the sweep gone", timeout=60)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def listens(port: int) -> bool:
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A finished run folder with a short recording (.rrd and .mcap)."""
    folder = tmp_path_factory.mktemp("recorded")
    result = runner.run(scenes.load(SCENES / "obstacle.toml", ("duration=0.2",)), folder, sinks=("rerun", "mcap"))
    assert result.status == "completed", result.error
    return folder


@pytest.mark.parametrize("kind", ["text", "empty", "fifo", "text-mcap"])
def test_view_refuses_what_is_not_a_recording_with_one_line(tmp_path, kind):
    # The viewer, handed a text file, an empty file or a FIFO, served an empty page for as
    # long as one waited; a FIFO is refused without being waited on (opened non-blocking).
    path = tmp_path / ("notes.mcap" if kind == "text-mcap" else "notes.rrd")
    if kind == "fifo":
        os.mkfifo(path)
    else:
        path.write_text("" if kind == "empty" else "not a recording\n")
    args = ["view", str(path), "--web", "--port", str(free_port()), "--grpc-port", str(free_port())]
    result = subprocess.run([*FALLS, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and str(path) in result.stderr, result.stderr
    assert not result.stdout  # no viewer was started (it prints its address first)


def viewers_serving(grpc: int) -> list[int]:
    """The processes whose command line serves the web viewer with its gRPC server on ``grpc``."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        with contextlib.suppress(OSError):
            words = cmdline.read_bytes().split(b"\0")
            if b"--serve-web" in words and str(grpc).encode() in words:
                found.append(int(cmdline.parent.name))
    return found


@pytest.mark.parametrize("signals", [(signal.SIGINT,), (signal.SIGTERM,), (signal.SIGINT, signal.SIGINT)],
                         ids=["int", "term", "int-twice"])  # fmt: skip
@pytest.mark.parametrize("recording", ["recording.rrd", "recording.mcap"])
def test_a_signal_to_view_ends_its_viewer_and_frees_both_ports(start, recorded, recording, signals):
    # The viewer's processes kept running, holding both ports, after Ctrl-C of `falls view`.
    web, grpc = free_port(), free_port()
    process = start("view", recorded / recording, "--web", "--port", web, "--grpc-port", grpc)
    wait_for(lambda: listens(web) and listens(grpc), "the viewer serving both ports", process=process)
    viewers = wait_for(lambda: viewers_serving(grpc), "the viewer's process", process=process)
    for signum in signals:  # a second one while the first is being answered
        process.send_signal(signum)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signals[0] and "Traceback" not in stderr, stderr
    assert [line for line in stderr.splitlines() if line.startswith("falls:")] == ["falls: interrupted"], stderr
    assert not [pid for pid in viewers if Path(f"/proc/{pid}").exists()]  # ended (and reaped) before falls exited
    assert not listens(web) and not listens(grpc)


@pytest.mark.parametrize("peer", ["nothing", "silent"])
def test_connect_to_a_viewer_that_does_not_answer_is_refused_with_one_line(tmp_path, peer):
    # Nothing listening, or a port that accepts and never answers: the run streamed into the
    # void with no word, was still going after 120 s and its manifest said "running". The
    # address is tried first (connect, and an HTTP/2 answer within seconds); exit 2.
    out = tmp_path / "run"
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        if peer == "silent":
            server.listen(8)  # the kernel accepts connections; nothing reads or answers them
        url = f"rerun+http://127.0.0.1:{server.getsockname()[1]}/proxy"
        args = ["run", str(SCENES / "fountain.toml"), "--set", "duration=0.2", "--connect", url, "--out", str(out)]
        result = subprocess.run([*FALLS, *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--connect {url}" in lines[0], result.stderr
    assert not (out / "manifest.json").exists()  # refused before the run began


def test_a_signal_to_export_exports_nothing_and_leaves_no_scratch(start, tmp_path):
    # Export re-runs the scene in a scratch folder; a signal while it builds the scene (numba
    # compiling or loading its kernels, where llvmlite's finalizers run) was swallowed by one
    # and the export completed. Now it stops, writes no cache and removes its scratch folder.
    run = tmp_path / "run"
    assert runner.run(scenes.load(SCENES / "fountain.toml", ("duration=1",)), run, sinks=()).status == "completed"
    process = start("export", run, "--format", "usd")
    wait_for(lambda: list(run.glob(".export-*/manifest.json")), "the export's run begun", process=process)
    process.send_signal(signal.SIGINT)
    finish(process, 130)
    assert not (run / "recording.usdc").exists() and not list(run.glob(".export-*"))
    assert json.loads((run / "manifest.json").read_text())["status"] == "completed"  # the run itself untouched


#: Moments of a run, each a handshake seen from outside (then a random part of a second):
#: falls' handlers installed (imports, loading), the manifest written (the scene built, the
#: sinks opened, the stepping), the statistics closed (the other files closing, renamed).
MOMENTS = {
    "start-up": lambda pid, out: handling_signals(pid),
    "stepping": lambda pid, out: (out / "manifest.json").exists(),
    "closing": lambda pid, out: (out / "stats.json.partial").exists() or (out / "stats.json").exists(),
}


@pytest.mark.slow
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    moment=st.sampled_from(list(MOMENTS)),
    signum=st.sampled_from([signal.SIGINT, signal.SIGTERM]),
    delay=st.floats(0.0, 1.0),
)
def test_a_signal_at_any_moment_ends_the_run_as_the_readme_says(processes, tmp_path_factory, moment, signum, delay):
    out = tmp_path_factory.mktemp("moment") / "run"
    process = processes(
        [*FALLS, "run", str(SCENES / "fountain.toml"), "--set", "duration=0.3", "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    ready = wait_for(lambda: MOMENTS[moment](process.pid, out) or process.poll() is not None, moment)
    if ready and process.poll() is None:
        time.sleep(delay)  # a random moment after the handshake, not a synchronisation
    sent = process.poll() is None
    if sent:
        process.send_signal(signum)
    _, stderr = process.communicate(timeout=120)
    code, name = process.returncode, signal.Signals(signum).name
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    manifest = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").exists() else None
    event(f"{moment}: exit {code}, {manifest['status'] if manifest else 'no manifest'}")
    if code == 0:  # it had finished before the signal came
        assert not lines and manifest["status"] == "completed" and manifest["signal"] is None, stderr
    else:
        # 128 + the signal; or the signal's own death in the last instant of Python's shutdown
        # (after falls' last word: a shell reports it as 128 + the signal too).
        assert sent and code in (128 + signum, -signum), (code, stderr)
        assert len(lines) == (1 if code > 0 else 0) and all("interrupted" in line for line in lines), stderr
        if manifest is not None:
            assert manifest["status"] in ("interrupted", "completed"), manifest["status"]
            finals = {"recording.rrd", "recording.mcap", "impacts.wav", "stats.json"}
            written = finals <= {p.name for p in out.iterdir()}
            # "completed" only if every file was written before the signal came (the manifest
            # may not name it, if it came after the manifest), and then they all were.
            assert (manifest["status"] == "completed") == written, manifest
            if manifest["status"] == "interrupted":
                assert manifest["signal"] == name and not finals & {p.name for p in out.iterdir()}
    wait_for(lambda: not group_members(process.pid), "every process of the run gone", timeout=60)
