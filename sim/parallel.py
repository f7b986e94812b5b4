"""Running the step's independent pieces of work on several threads.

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

_background: ThreadPoolExecutor | None = None
_background_lock = threading.Lock()


def background(task: Callable[[], object]) -> Future:
    """Start ``task`` on the one background thread (tasks queue in order behind each other);
    its result, or its error, comes from the returned future. Work that a later step needs,
    started while this step goes on, keeps a second core busy between the step's own tasks."""
    global _background
    with _background_lock:
        if _background is None:
            _background = ThreadPoolExecutor(max_workers=1, thread_name_prefix="falls-background")
        return _background.submit(task)


def run_all(tasks: Sequence[Callable[[], object]], threads: int = 1) -> list:
    """Run independent ``tasks`` on up to ``threads`` threads (this one and helpers), each
    thread taking the next task not yet started; their results in task order. If any task
    raises, the error of the first such task is re-raised once all have finished. With one
    thread the tasks run in order on this one."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    workers = min(threads, len(tasks))
    if workers < 2:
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

    helpers = [threading.Thread(target=work, name=f"falls-helper-{k}") for k in range(workers - 1)]
    for helper in helpers:
        helper.start()
    try:
        work()
    finally:
        for helper in helpers:
            helper.join()
    if errors:
        raise errors[min(errors)]
    return results
