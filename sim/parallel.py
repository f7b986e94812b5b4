"""Two-way parallelism for the step's independent pieces of work.

cKDTree's builds and searches release the GIL for their whole length, so two threads use both
cores of a small machine. Chains of short numpy calls do not gain (measured: two threads on
halves of the drag integration took as long as one thread on all of it; every call hands the
GIL over), so tasks pair a tree search with other work. Results never depend on which thread
ran what: each task computes exactly what it would have computed alone, and results come back
in task order.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

_threads = 2


def threads() -> int:
    """Threads the step's independent work runs on: 2, or 1 after ``set_threads(1)``."""
    return _threads


def set_threads(count: int) -> None:
    """Run the step's work on ``count`` threads (1 or 2) from now on in this process. One can
    be faster on a machine whose second core is shared or busy elsewhere (the development VM:
    a 100k step's median 60 ms on one thread, 66-72 ms on two, in the same hour). Results do
    not depend on it."""
    global _threads
    if count not in (1, 2):
        raise ValueError(f"threads must be 1 or 2, got {count}")
    _threads = count


def run_all(tasks: Sequence[Callable[[], object]]) -> list:
    """Run independent ``tasks`` on two threads (this one and a helper), each thread taking
    the next task not yet started; their results in task order. If any task raises, the
    error of the first such task is re-raised once all have finished. With one thread (see
    :func:`set_threads`) the tasks run in order on this one."""
    if len(tasks) < 2 or _threads < 2:
        return [task() for task in tasks]
    results: list = [None] * len(tasks)
    errors: dict[int, BaseException] = {}
    claim = threading.Lock()
    upcoming = iter(range(len(tasks)))

    def work() -> None:
        while True:
            with claim:
                index = next(upcoming, None)
            if index is None:
                return
            try:
                results[index] = tasks[index]()
            except BaseException as error:  # re-raised on the calling thread below
                errors[index] = error

    helper = threading.Thread(target=work, name="falls-helper")
    helper.start()
    try:
        work()
    finally:
        helper.join()
    if errors:
        raise errors[min(errors)]
    return results
