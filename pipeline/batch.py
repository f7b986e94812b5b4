"""Many runs at once: a local process pool, or a Dask distributed cluster.

A :class:`Member` names one run (scene file, overrides, seed, folder, sinks); ``run_member``
executes it anywhere (it only needs the package and a shared file system) and returns one
summary row. A member that fails or has a bad scene is reported in its row; it never stops the
others.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import logging
import multiprocessing
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import CancelledError, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import sim
import sim.events
from pipeline import files, interrupts, runner, scenes
from pipeline.defaults import DEFAULT_SINKS
from pipeline.manifest import Manifest

#: Columns of a summary table, in order (swept parameters are inserted after "seed").
SUMMARY_COLUMNS = (
    "label",
    "scene",
    "seed",
    "steps",
    "particles",
    "impacts",
    "splits",
    "bounces",
    "coalescences",
    "mist",
    "removed",
    "final_water",
    "wall_time",
    "status",
    "error",
    "out_dir",
)


@dataclass(frozen=True)
class Member:
    """One run of a batch or sweep; ``params`` are the swept values that define it.

    A member carries its scene's text (``scene_text``, read once where the batch starts) and
    the absolute folder of the scene file (``base``, where terrain files are found), so that a
    worker started in any folder runs the same scene; ``scene`` is the file as the user named
    it, for messages and manifests."""

    label: str
    scene: str
    out_dir: str
    overrides: tuple[str, ...] = ()
    seed: int | None = None
    sinks: tuple[str, ...] = DEFAULT_SINKS
    params: dict[str, object] = field(default_factory=dict)
    threads: int | None = None  # None: chosen by execute() so that members x threads fits the cores
    scene_text: str = ""
    base: str = ""

    @classmethod
    def of(
        cls,
        label: str,
        scene: str | Path,
        out_dir: str | Path,
        overrides: tuple[str, ...] = (),
        seed: int | None = None,
        sinks: tuple[str, ...] = DEFAULT_SINKS,
        params: dict[str, object] | None = None,
        threads: int | None = None,
        *,
        text: str | None = None,
    ) -> Member:
        """A member of the scene file ``scene``, carrying its ``text`` (read from the file if
        not given; see the class docstring); the other fields are the class's."""
        path = Path(scene)
        text = scenes.read_text(path) if text is None else text
        folder = str(Path(out_dir).resolve())  # a worker elsewhere writes where the user asked
        return cls(
            label,
            str(scene),
            folder,
            overrides,
            seed,
            sinks,
            {} if params is None else params,
            threads,
            scene_text=text,
            base=str(path.resolve().parent),
        )

    def spec(self) -> scenes.RunSpec:
        """The member's scene with its overrides (from its text if it carries it); raises SceneError."""
        if not self.scene_text:
            return scenes.load(self.scene, self.overrides)
        return scenes.load_text(self.scene_text, self.scene, self.overrides, base=Path(self.base or "."))


def threads_per_member(workers: int, cores: int | None = None) -> int:
    """Step threads for each of ``workers`` members running at once: the cores shared out
    (at least one each); results do not depend on it."""
    cores = runner.available_cores() if cores is None else cores
    return max(1, cores // max(1, workers))


def summary_row(member: Member, manifest: Manifest | dict, stats: dict | None) -> dict:
    """One row of a summary table from a run's manifest (or what stands in for one when the
    member never ran: its status and error) and stats."""
    row = {"label": member.label, "scene": manifest.get("scene", Path(member.scene).stem), "seed": manifest.get("seed")}
    row |= dict(member.params)
    totals = (stats or {}).get("totals", {})
    row |= {
        "steps": manifest.get("steps_done", 0),
        "particles": int((stats or {}).get("peak", {}).get("water_count", 0)),
        "impacts": totals.get("impacts", 0),
        "splits": totals.get("splits", 0),
        "bounces": totals.get("bounces", 0),
        "coalescences": totals.get("coalescences", 0),
        "mist": sum(totals.get(name, 0) for name in sim.events.names(group="mist")),
        "removed": sum(totals.get(name, 0) for name in sim.events.names(group="removed")),
        "final_water": int((stats or {}).get("final", {}).get("water_count", 0)),
        "wall_time": round(float(manifest.get("wall_time", 0.0)), 3),
        "status": manifest.get("status", "failed"),
        "error": manifest.get("error") or "",
        "out_dir": member.out_dir,
    }
    return row


def run_member(member: Member) -> dict:
    """Run one member and return its summary row (never raises for a bad scene or a failed run).
    A member whose worker was told to stop before it began (:func:`pipeline.interrupts.install_worker`,
    :func:`~pipeline.interrupts.stop_runs`) does not start: its row says so."""
    if interrupts.received is not None:
        return summary_row(member, {"status": "interrupted", "error": "not started: the batch was stopped"}, None)
    try:
        spec = member.spec()
        result = runner.run(
            spec, Path(member.out_dir), seed=member.seed, sinks=member.sinks, threads=member.threads or 1
        )
    except scenes.SceneError as error:  # a bad scene, or more work than the limits (checked before it starts)
        return summary_row(member, {"status": "invalid", "error": str(error)}, None)
    except Exception as error:  # reported in the row, the batch goes on
        return summary_row(member, {"status": "failed", "error": f"{type(error).__name__}: {error}"}, None)
    return summary_row(member, result.manifest, result.stats)


def completed_row(member: Member) -> dict | None:
    """The summary row of a member already completed in its folder with the same inputs
    (scene text, overrides, seed), else None: what a resumed sweep skips."""
    folder = Path(member.out_dir)
    try:
        manifest = Manifest.of_run(folder)  # a damaged one (ManifestError, a ValueError): run it again
        stats = files.read_json(folder / "stats.json")  # a FileProblem (a ValueError) for a FIFO there
        spec = member.spec()
    except (OSError, ValueError):
        return None
    seed = spec.scene.seed if member.seed is None else member.seed
    same = (
        manifest.status == "completed"
        and manifest.scene_sha256 == spec.source_hash
        and manifest.overrides == tuple(member.overrides)
        and manifest.seed == seed
        and set(manifest.sinks) >= set(member.sinks)
    )
    return summary_row(member, manifest, stats) | {"resumed": True} if same else None


def execute(
    members: Sequence[Member],
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    on_done: Callable[[dict], None] | None = None,
    task: Callable[[Member], dict] = run_member,
) -> list[dict]:
    """Run ``members`` with ``task`` (a module-level function, so that workers can import it)
    and return their rows in member order.

    ``scheduler``: None for a local process pool of ``jobs`` workers (1: in this process),
    ``"local"`` for a Dask LocalCluster of ``jobs`` workers, or a Dask scheduler address
    (``tcp://host:port``). A worker process that dies (killed, out of memory) fails only its
    own member: the members it took down with the pool are run again, one per fresh process.
    A signal (Ctrl-C, SIGTERM) starts no further member, stops the members running (they close
    their files, their manifests say "interrupted") and raises
    :class:`~pipeline.interrupts.Interrupted` once they have.
    """
    rows: list[dict | None] = [None] * len(members)
    at_once = 1 if scheduler is None and (jobs <= 1 or len(members) <= 1) else min(jobs, len(members))
    share = 1 if scheduler not in (None, "local") else threads_per_member(at_once)  # remote: one core each
    members = [m if m.threads is not None else dataclasses.replace(m, threads=share) for m in members]

    def finish(index: int, row: dict) -> None:
        rows[index] = row
        if on_done is not None:
            on_done(row)

    with interrupts.Guard() as guard:  # a signal before this: nothing starts
        if scheduler is not None:
            _execute_dask(members, jobs, scheduler, finish, task)
        elif jobs <= 1 or len(members) <= 1:
            for index, member in enumerate(members):
                guard.check()  # the member before ended with the signal: start no more
                finish(index, task(member))
        else:
            lost = _pool(members, range(len(members)), jobs, finish, task)
            for index in lost:  # alone in a fresh process each: a member that kills its worker again fails alone
                guard.check()
                _pool(members, [index], 1, finish, task, last_try=True)
        guard.check()  # a signal the last member ended with: the batch was interrupted
    return [row for row in rows if row is not None]


def _completed(futures) -> Iterator:
    """``futures`` as they finish (concurrent.futures or Dask ones), like ``as_completed``, but
    looking for a signal while it waits (:func:`pipeline.interrupts.stop_if_received`)."""
    finished: queue.SimpleQueue = queue.SimpleQueue()
    for future in futures:
        future.add_done_callback(finished.put)
    for _ in range(len(futures)):
        while True:
            try:
                yield finished.get(timeout=interrupts.POLL)
                break
            except queue.Empty:
                interrupts.stop_if_received()


def _pool(members, indices, jobs: int, finish, task, last_try: bool = False) -> list[int]:
    """Run ``members[indices]`` on a process pool of ``jobs`` workers; the indices of the members
    lost when a worker died (the pool then fails every member it still held), unless
    ``last_try``: those are then reported failed."""
    lost = []
    context = multiprocessing.get_context("spawn")  # no inherited threads or recording streams
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=interrupts.install_worker)
    try:
        futures = {pool.submit(task, members[index]): index for index in indices}
        for future in _completed(list(futures)):
            index = futures[future]
            if isinstance(future.exception(), BrokenProcessPool) and not last_try:
                lost.append(index)
            else:
                finish(index, _row_or_error(future, members[index]))
    except BaseException:  # Ctrl-C, SIGTERM: stop the members, never wait on a stuck pool
        _stop(pool)
        raise
    pool.shutdown()
    return sorted(lost)


#: Seconds the members running when a batch is interrupted get to close their files.
STOP_GRACE = 30.0


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel the members not started; send SIGTERM to the workers, whose runs then close
    their files and say "interrupted" (an idle worker ends; a worker that got it starts no
    member it had already taken from the queue); kill those still alive after
    :data:`STOP_GRACE` s."""
    workers = list(getattr(pool, "_processes", {}).values())  # no public handle before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for worker in workers:
        if worker.is_alive():
            worker.terminate()  # SIGTERM
    deadline = time.monotonic() + STOP_GRACE
    for worker in workers:
        worker.join(max(0.0, deadline - time.monotonic()))
        if worker.is_alive():
            worker.kill()


def _row_or_error(future, member: Member) -> dict:
    try:
        return future.result()
    except BrokenProcessPool:
        error = "its worker process died (killed, or out of memory), twice"
        return summary_row(member, {"status": "failed", "error": error}, None)
    except (Exception, CancelledError) as error:  # a worker died or was lost: report it in the row
        return summary_row(member, {"status": "failed", "error": f"{type(error).__name__}: {error}"}, None)


class SchedulerError(RuntimeError):
    """The Dask scheduler cannot be reached or Dask is not installed."""


#: Seconds a Dask cluster may have no worker (at the start, or after its workers died) before
#: the members still waiting are reported failed instead of waiting forever.
NO_WORKER_TIMEOUT = 60.0


def _execute_dask(members: Sequence[Member], jobs: int, scheduler: str, finish, task) -> None:
    """Members on Dask. Each carries its scene's text, so workers need only the package and
    the output folder's file system; a member whose worker died is retried once on another;
    a cluster with no worker for :data:`NO_WORKER_TIMEOUT` s fails the members still waiting.
    A signal stops the members as :func:`_stop_dask` says, before the cluster is left."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise SchedulerError("--scheduler needs Dask: pip install 'falls[dask]'") from None
    cluster = None
    try:
        if scheduler == "local":
            cluster = LocalCluster(
                n_workers=max(1, jobs), threads_per_worker=1, processes=True, dashboard_address=":0", host="127.0.0.1",
                preload=[__name__],  # dask_setup below
            )  # fmt: skip
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout="5s")
            except (OSError, TimeoutError, ValueError) as error:
                raise SchedulerError(f"cannot reach the Dask scheduler at {scheduler}: {error}") from None
        with client:
            if client.dashboard_link:
                print(f"falls: Dask dashboard at {client.dashboard_link}", file=sys.stderr, flush=True)
            if not interrupts.wait(lambda: _has_workers(client), NO_WORKER_TIMEOUT):
                raise SchedulerError(f"the Dask cluster at {scheduler} has no workers (waited {NO_WORKER_TIMEOUT:g} s)")
            futures = client.map(task, list(members), pure=False, retries=1)
            index = {future.key: k for k, future in enumerate(futures)}
            stop = threading.Event()
            watchdog = threading.Thread(target=_watch_workers, args=(client, futures, stop), daemon=True)
            watchdog.start()
            try:
                for future in _completed(futures):
                    finish(index[future.key], _row_or_error(future, members[index[future.key]]))
            except interrupts.Interrupted:
                _stop_dask(client, futures)
                raise
            finally:
                stop.set()
                if cluster is not None:
                    _hush_cluster(client)
    finally:
        if cluster is not None:
            cluster.close()


def _hush() -> None:
    """Quiet Dask's own logging in this process (a worker's or a nanny's, through ``client.run``)."""
    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def _hush_cluster(client) -> None:
    """Quiet the workers and nannies of a cluster of one's own before it is torn down: their
    processes share the command's stderr, and a worker whose heartbeat meets the closed
    scheduler logs a traceback there (a stopped sweep, seen in CI). A cluster
    at an address is not one's own: its logs are its owner's, and it is left alone."""
    for nanny in (False, True):
        with contextlib.suppress(Exception):  # a cluster already gone has nothing to say
            client.run(_hush, nanny=nanny)


def dask_setup(worker) -> None:
    """Dask's preload hook, run in each worker of a local cluster as it starts: Ctrl-C, which a
    terminal sends to the whole process group, is ignored there (it is the batch's to answer:
    it stops the members, :func:`_stop_dask`), as in a pool's workers
    (:func:`pipeline.interrupts.install_worker`)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _has_workers(client) -> bool:
    try:
        return bool(client.scheduler_info().get("workers"))
    except Exception:  # the scheduler is gone, or not answering yet: as if no worker
        return False


def _stop_dask(client, futures) -> None:
    """Stop a batch's members on Dask: every worker is told to (its runs see it at their next
    step, close their files and say "interrupted"; a member that had not begun does not), the
    batch waits up to :data:`STOP_GRACE` s for them, cancels what is left, and the workers
    forget it (a cluster of one's own serves the next batch). There is no signal to send: the
    runs go on the workers' threads."""
    from distributed import wait

    with contextlib.suppress(Exception):  # a cluster that is gone has nothing left to stop
        client.run(interrupts.stop_runs)
        with contextlib.suppress(TimeoutError):
            wait(futures, timeout=STOP_GRACE)
        client.cancel([future for future in futures if not future.done()])
        client.run(interrupts.forget)
    # The cluster, torn down early, complains as it goes (workers killed, broadcasts failed):
    # expected now, and not what the command has to say.
    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def _watch_workers(client, futures, stop: threading.Event, poll: float = 1.0) -> None:
    """Cancel the unfinished ``futures`` once the cluster has had no worker for
    :data:`NO_WORKER_TIMEOUT` s (they then come out of :func:`_completed` as cancelled)."""
    alone_since = None
    while not stop.wait(poll):
        try:
            workers = len(client.scheduler_info().get("workers", {}))
        except Exception:  # the scheduler itself is gone: as if no worker
            workers = 0
        if workers:
            alone_since = None
            continue
        alone_since = alone_since or time.monotonic()
        if time.monotonic() - alone_since >= NO_WORKER_TIMEOUT:
            client.cancel([future for future in futures if not future.done()])
            return


#: Seconds a summary waits for another writer of its folder (another sweep writing its summary:
#: a moment) before it is refused.
SUMMARY_WAIT = 30.0


def write_summary(rows: list[dict], folder: Path, name: str = "summary") -> tuple[Path, Path]:
    """``<name>.csv`` and ``<name>.json`` of the rows in ``folder``, merged with the summary
    already there: another batch or sweep into the same folder keeps its rows (a member's row,
    by its label, which names its folder, is this one's), so the summary is every member the
    folder holds, not the last writer's view. Written under the folder's lock (waiting up to
    :data:`SUMMARY_WAIT` s for another writer; then :class:`~pipeline.files.FolderBusy`),
    atomically; an earlier summary that is no list of rows is a
    :class:`~pipeline.files.FileProblem` (refused, not overwritten)."""
    folder.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = folder / f"{name}.csv", folder / f"{name}.json"
    with files.locked(folder, wait=SUMMARY_WAIT):
        merged = {row["label"]: row for row in _earlier_rows(json_path)}
        merged |= {row["label"]: row for row in rows}
        every = list(merged.values())
        files.refuse_unless_file(csv_path)
        columns = list(dict.fromkeys(key for row in every for key in _ordered(row)))
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(every)
        files.write_atomic(json_path, json.dumps(every, indent=2, default=_plain))
        files.write_atomic(csv_path, text.getvalue())
    return csv_path, json_path


def _earlier_rows(path: Path) -> list[dict]:
    """The rows of the summary ``path`` written before (none if there is none)."""
    found = files.kind(path)
    if found is None:
        return []
    if found != "file":  # a symlink, a FIFO: neither read nor replaced
        raise files.FileProblem(path, files.in_the_way(found))
    document = files.read_json(path, "summary")
    rows = document if isinstance(document, list) else None
    if rows is None or not all(isinstance(row, dict) and isinstance(row.get("label"), str) for row in rows):
        raise files.FileProblem(path, "damaged summary (not a list of rows with labels); move it to write a new one")
    return document


def _ordered(row: dict) -> list[str]:
    base = [c for c in SUMMARY_COLUMNS if c in row]
    extra = [c for c in row if c not in SUMMARY_COLUMNS]
    where = base.index("seed") + 1 if "seed" in base else 0
    return base[:where] + extra + base[where:]


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
