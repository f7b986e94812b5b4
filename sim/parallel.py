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


def run_all(tasks: Sequence[Callable[[], object]]) -> list:
    """Run independent ``tasks`` on two threads (this one and a helper), each thread taking
    the next task not yet started; their results in task order. If any task raises, the
    error of the first such task is re-raised once all have finished."""
    if len(tasks) < 2:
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
