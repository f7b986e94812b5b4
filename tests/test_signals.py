"""Real signals at every moment of a run: exit 130 (SIGINT) or 143 (SIGTERM), a manifest
that says "interrupted" (or "completed" only if every file was written), partial files that
Rerun's and MCAP's own checkers read, and one line on stderr, never a traceback."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, SCENES, wait_for

from pipeline import readers, runner, scenes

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


def test_signals_while_a_completed_run_closes_leave_it_complete(tmp_path):
    # Every step ran; Ctrl-C (twice) while the files close waits for them: they are complete
    # and renamed, and the manifest says so (the CLI then exits 130, naming the signal).
    spec = scenes.load(SCENES / "obstacle.toml", ("duration=0.2",))
    result = runner.run(spec, tmp_path, extra_sinks=[SignalOn("close", repeat=2)])
    assert result.status == "completed" and result.manifest["signal"] == "SIGINT"
    assert readers.verify_rrd(tmp_path / "recording.rrd")[0] and readers.check_mcap(tmp_path / "recording.mcap")[0]
    assert not list(tmp_path.glob("*.partial"))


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


@pytest.mark.parametrize("duration", ["0.5", "1", "3"])
def test_a_full_disk_fails_the_run_without_hanging_or_renaming(start, small_disk, duration):
    # The writers hit ENOSPC at different moments (stepping, closing): the run never hangs,
    # no file gets its final name, and the manifest (room for it was kept aside) says failed.
    out = small_disk / "run"
    process = start("run", SCENES / "fountain.toml", "--set", f"duration={duration}", out=out)
    _, stderr = process.communicate(timeout=180)
    assert process.returncode == 1 and "Traceback" not in stderr, stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "failed" and ("space" in manifest["error"] or "disk" in manifest["error"])
    finals = {"recording.rrd", "recording.mcap", "impacts.wav", "stats.json"}
    assert not finals & {p.name for p in out.iterdir()}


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
    statuses = {p.parent.name: json.loads(p.read_text())["status"] for p in out.glob("*/manifest.json")}
    assert statuses and "running" not in statuses.values() and len(statuses) < 6, statuses
    assert all(statuses[member] == "interrupted" for member in running), statuses


def members_stepping(out) -> list[str] | None:
    """The sweep members in ``out`` that are stepping (manifest "running", some steps in the
    MCAP), if two are (both pool workers busy)."""
    running = []
    for manifest in out.glob("*/manifest.json"):
        with contextlib.suppress(OSError, ValueError):  # not there yet, or being replaced
            if json.loads(manifest.read_text())["status"] == "running" and stepping(manifest.parent):
                running.append(manifest.parent.name)
    return running if len(running) >= 2 else None
