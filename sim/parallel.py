"""Running independent pieces of work on several threads.

cKDTree's builds and searches release the GIL for their whole length, so threads use the
cores of the machine for them. Chains of short numpy calls do not gain (every call hands the
GIL over), so tasks pair tree searches with other work. Results never depend on how many
threads ran them or which thread ran what: each task computes exactly what it would have
computed alone, and results come back in task order.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

_background: ThreadPoolExecutor | None = None
_background_lock = threading.Lock()


def background(task: Callable[[], Any]) -> Future:
    """Start ``task`` on the one background thread (tasks queue in order behind each other);
    its result, or its error, comes from the returned future. Work that a later step needs,
    started while this step goes on, keeps a second core busy between the step's own tasks."""
    global _background
    with _background_lock:
        if _background is None:
            _background = ThreadPoolExecutor(max_workers=1, thread_name_prefix="falls-background")
        return _background.submit(task)


class Running:
    """Independent tasks being run by helper threads, each thread taking the next task not
    yet started; the thread that started them joins in with :meth:`results`."""

    def __init__(self, tasks: Sequence[Callable[[], Any]], threads: int) -> None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.tasks = tasks
        self._results: list = [None] * len(tasks)
        self._errors: dict[int, BaseException] = {}
        self._claim = threading.Lock()
        self._upcoming = iter(range(len(tasks)))
        helpers = min(threads, len(tasks)) - 1
        self._helpers = [threading.Thread(target=self._work, name=f"falls-helper-{k}") for k in range(helpers)]
        for helper in self._helpers:
            helper.start()

    def _work(self) -> None:
        while True:
            with self._claim:
                index = next(self._upcoming, None)
            if index is None:
                return
            try:
                self._results[index] = self.tasks[index]()
            except BaseException as error:  # re-raised on the calling thread
                self._errors[index] = error

    def results(self) -> list:
        """Run the tasks not yet started on this thread, wait for the helpers, and return the
        results in task order. If any task raised, the error of the first such task is
        re-raised once all have finished."""
        try:
            self._work()
        finally:
            for helper in self._helpers:
                helper.join()
        if self._errors:
            raise self._errors[min(self._errors)]
        return self._results


def start(tasks: Sequence[Callable[[], Any]], threads: int = 1) -> Running:
    """Start independent ``tasks`` on up to ``threads`` - 1 helper threads; the caller goes on
    with other work and collects them with :meth:`Running.results` (with one thread, every
    task runs there, in order)."""
    return Running(tasks, threads)


class Beside:
    """One task run beside the caller's own work: on a helper thread if ``threads`` > 1 (the
    caller collects it with :meth:`result`), else at once on this thread, so that one thread
    runs exactly what it ran before, in the same order. The task must share no data that the
    caller changes meanwhile."""

    def __init__(self, task: Callable[[], Any], threads: int) -> None:
        self._result: Any = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        if threads > 1:
            self._thread = threading.Thread(target=self._run, args=(task,), name="falls-beside")
            self._thread.start()
        else:
            self._result = task()

    def _run(self, task: Callable[[], Any]) -> None:
        try:
            self._result = task()
        except BaseException as error:  # re-raised on the calling thread
            self._error = error

    def wait(self) -> None:
        """Wait for the task to end (its error, if any, is kept for :meth:`result`)."""
        if self._thread is not None:
            self._thread.join()

    def result(self) -> Any:
        """Wait for the task; its result, or its error re-raised."""
        self.wait()
        if self._error is not None:
            raise self._error
        return self._result


def run_all(tasks: Sequence[Callable[[], Any]], threads: int = 1) -> list:
    """Run independent ``tasks`` on up to ``threads`` threads (this one and helpers); their
    results in task order (see :meth:`Running.results`)."""
    return start(tasks, threads).results()
