"""Faults during batches and sweeps: dead pool workers, members run from another folder, a
Dask cluster started as separate processes that loses its only worker or never had one."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading

import crashing
import pytest
from conftest import SCENES, kill_group, one_line_error, wait_for
from typer.testing import CliRunner

from pipeline import batch
from pipeline.cli import app

runner = CliRunner()


@pytest.fixture
def tiny(tmp_path):
    scene = tmp_path / "scenes" / "fountain.toml"
    scene.parent.mkdir()
    scene.write_text((SCENES / "fountain.toml").read_text().replace("duration = 3.0", "duration = 0.1"))
    return scene


def members(scene, out, labels, **kwargs):
    return [batch.Member.of(label, scene, out / label, (), None, (), **kwargs) for label in labels]


def test_a_dead_worker_fails_only_its_own_member(tiny, tmp_path):
    # A pool whose worker dies fails every member it still held; those are run again, each
    # alone in a fresh process, so only the member that kills its worker is reported failed.
    labels = ["a", "b", "die", "c", "d", "e"]
    rows = batch.execute(members(tiny, tmp_path / "out", labels), jobs=2, task=crashing.run_or_die)
    status = {row["label"]: row["status"] for row in rows}
    assert status == {"a": "completed", "b": "completed", "die": "failed", "c": "completed", "d": "completed",
                      "e": "completed"}  # fmt: skip
    assert "worker process died" in next(row["error"] for row in rows if row["label"] == "die")


def test_a_member_runs_from_its_scene_text_in_any_folder(tiny, tmp_path, monkeypatch):
    # A worker started elsewhere (another folder, another machine with the same output file
    # system) gets the scene's text, not a path it cannot see.
    [member] = members(tiny, tmp_path / "out", ["m"])
    shutil.rmtree(tiny.parent)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    row = batch.run_member(member)
    assert row["status"] == "completed", row
    assert json.loads((tmp_path / "out" / "m" / "manifest.json").read_text())["scene"] == "fountain"


@pytest.mark.parametrize("command", ["batch", "sweep"])
def test_a_read_only_output_folder_is_one_line(tiny, tmp_path, command):
    if os.geteuid() == 0:  # root writes anywhere: a file where the folder should be stands in
        out = tmp_path / "taken"
        out.write_text("")
    else:
        out = tmp_path / "locked"
        out.mkdir(mode=0o500)
    args = [command, str(tiny), "--out", str(out / "runs")]
    if command == "sweep":
        args += ["--set", "seed=1,2"]
    line = one_line_error(runner.invoke(app, args))
    assert "cannot write" in line


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def listening(port: int) -> bool:
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture
def scheduler(tmp_path, processes):
    """A Dask scheduler as a separate process, once it answers, and a way to start workers for
    it; every process in its own group, killed with its children (a nanny's worker) at the end."""
    distributed = pytest.importorskip("distributed")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = shutil.which("dask", path=os.path.dirname(sys.executable)) or "dask"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    scheduler_ = processes([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], **quiet)
    wait_for(lambda: listening(port), "the Dask scheduler listening", process=scheduler_)
    with distributed.Client(address, timeout=120):  # it answers a client, not only accepts connections
        pass

    def worker():
        folder = tmp_path / "worker_home"  # a folder with no scenes in it
        folder.mkdir(exist_ok=True)
        command = [dask, "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
        process = processes(command, cwd=folder, **quiet)
        with distributed.Client(address, timeout=120) as client:  # ready once the scheduler has it
            client.wait_for_workers(1, timeout=120)
        return process

    yield address, worker


@pytest.mark.slow
def test_a_real_dask_cluster_runs_members_from_their_text_and_never_waits_forever(
    tiny, tmp_path, scheduler, monkeypatch
):
    address, start_worker = scheduler
    monkeypatch.setattr(batch, "NO_WORKER_TIMEOUT", 3.0)
    # No worker yet: refused after the timeout, not a silent wait.
    with pytest.raises(batch.SchedulerError, match="has no workers"):
        batch.execute(members(tiny, tmp_path / "none", ["x"]), scheduler=address)
    # A worker in a folder without the scene runs every member (they carry their text).
    worker = start_worker()
    rows = batch.execute(members(tiny, tmp_path / "out", ["a", "b"]), scheduler=address)
    assert [row["status"] for row in rows] == ["completed", "completed"], rows
    # The only worker dies mid-sweep (once it is demonstrably running a member, it and its
    # nanny are killed): the members still waiting are reported, not waited for.
    long = [batch.Member.of(f"slow{k}", SCENES / "horseshoe.toml", tmp_path / "slow" / str(k), (), None, ())
            for k in range(3)]  # fmt: skip
    outcome = {}
    sweep = threading.Thread(target=lambda: outcome.update(rows=batch.execute(long, scheduler=address)), daemon=True)
    sweep.start()
    wait_for(lambda: any((tmp_path / "slow").glob("*/manifest.json")), "a member running on the worker")
    kill_group(worker)
    sweep.join(timeout=300)  # only the bound on a hang: the watchdog gives up after NO_WORKER_TIMEOUT
    assert not sweep.is_alive(), "the sweep waited for a worker that will never come"
    rows = outcome["rows"]
    assert any(row["status"] == "failed" for row in rows), rows
