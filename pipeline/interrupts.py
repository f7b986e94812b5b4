"""Ctrl-C and SIGTERM: a run ends cleanly whenever they arrive.

SIGTERM is what batch schedulers, container runtimes and ``timeout`` send; it is handled like
Ctrl-C (SIGINT). The handlers only remember the signal (:data:`received`); they raise nothing.
An exception raised from a handler lands in whatever Python runs at that instant, a library's
finalizer included (llvmlite's ``ObjectRef.__del__`` while numba compiles), where Python
prints and swallows it and the run goes on as if nothing came. The code asks instead, at
moments chosen for it: a run after each phase of its start and after every step
(:meth:`Guard.check`), a batch before it starts a member and while it waits for them, the
viewer while it waits, a command as it ends; each raises :class:`Interrupted` there. A run's
closing of its files never asks, so another Ctrl-C cannot cut it short and leave files
half-written under their final names, nor turn the exit into a traceback. The command then
exits with 128 + the signal number (130 for SIGINT, 143 for SIGTERM), as shells report a
process a signal ended.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import Any, TypeAlias

#: What ``signal.signal`` installs and returns: a handler, SIG_DFL or SIG_IGN, or None (a
#: handler not installed from Python).
Handler: TypeAlias = Callable[[int, FrameType | None], Any] | int | signal.Handlers | None

#: The signals a run answers.
SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: The first signal received since :func:`install_terminate` (for the whole command), or since
#: the outermost :class:`Guard` that installed the handlers (falls used as a library).
received: int | None = None
#: How many :class:`Guard` scopes (a run, a batch) are open in this process.
_depth = 0
#: Seconds between two looks at :data:`received` while something is waited for.
POLL = 0.1


class Interrupted(BaseException):
    """A run was asked to stop by ``signum``. A BaseException, like KeyboardInterrupt, so that
    ``except Exception`` blocks do not swallow it."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def exit_code(signame: str | None) -> int:
    """The exit code for a run stopped by the signal named ``signame`` (SIGINT if unknown)."""
    try:
        return 128 + signal.Signals[signame or "SIGINT"]
    except KeyError:
        return 128 + signal.SIGINT


def _record(signum: int, _frame) -> None:
    """The handler: remember the first signal, raise nothing (see the module docstring)."""
    global received
    if received is None:
        received = signum


def _record_in_worker(signum: int, frame) -> None:
    """A batch's pool worker's handler: while a run goes, remember the signal (the run then
    closes its files and says "interrupted"); with none going, end the worker at once, as the
    signal's default would."""
    _record(signum, frame)
    if _depth == 0:
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)


_HANDLERS = (_record, _record_in_worker)


def _on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def stop_if_received() -> None:
    """Raise :class:`Interrupted` if a signal came (see :data:`received`)."""
    if received is not None:
        raise Interrupted(received)


def signal_name() -> str | None:
    """The name of the signal received (``"SIGINT"``, ``"SIGTERM"``), or None."""
    return None if received is None else signal.Signals(received).name


def wait(done: Callable[[], object], timeout: float | None = None) -> object:
    """Wait until ``done()`` is true (and return its value), for at most ``timeout`` s (then
    return its last value), looking every :data:`POLL` s; a signal raises :class:`Interrupted`."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        value = done()
        if value:
            return value
        stop_if_received()
        left = POLL if deadline is None else min(POLL, deadline - time.monotonic())
        if left <= 0:
            return value
        time.sleep(left)  # the poll's period, not a synchronisation


class Guard:
    """A scope in which signals stop what runs (a run, a batch): on entry, a signal received
    already raises :class:`Interrupted` (nothing new starts after a signal); within,
    :meth:`check` raises it once a signal came. On the main thread, the handlers that remember
    signals are installed if falls' are not (falls used as a library); the outermost guard that
    installed them restores the previous handlers on exit and forgets the signal (it was this
    run's or batch's), unless ``keep`` and a signal came: then the handlers stay, so that later
    signals are only remembered too (a command that ends with the interrupted run has nothing
    left to stop, and another Ctrl-C must not turn its exit into a traceback or a death by
    signal). A signal the process ignores (a shell's background job ignores SIGINT) stays
    ignored. Elsewhere (a Dask worker's thread) nothing is installed: :func:`stop_runs` asks."""

    def __init__(self, keep: bool = False) -> None:
        self.keep = keep
        self._previous: dict[int, Handler] = {}

    def __enter__(self) -> Guard:
        global _depth
        stop_if_received()
        if _on_main_thread():
            for signum in SIGNALS:
                current = signal.getsignal(signum)
                if current is not signal.SIG_IGN and current not in _HANDLERS:
                    self._previous[signum] = signal.signal(signum, _record)
        _depth += 1
        return self

    def check(self) -> None:
        """Raise :class:`Interrupted` if a signal came."""
        stop_if_received()

    @property
    def signum(self) -> int | None:
        return received

    @property
    def signal_name(self) -> str | None:
        return signal_name()

    def __exit__(self, *_exc) -> None:
        global _depth, received
        _depth -= 1
        if not self._previous or (self.keep and received is not None):
            return
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        received = None


def install_terminate() -> None:
    """Make SIGINT and SIGTERM stop the command (:class:`Interrupted`, which names the signal,
    so that the command exits 130 or 143 with one line) from start-up on, at its next check;
    a signal the process ignores stays ignored."""
    if _on_main_thread():
        for signum in SIGNALS:
            if signal.getsignal(signum) is not signal.SIG_IGN:
                signal.signal(signum, _record)


def ignore_further() -> None:
    """As a command exits after a signal: ignore further ones. Python's shutdown restores the
    default handlers, so another Ctrl-C while the process exits (its pools and threads joined)
    would end it by the signal, not with the exit code it reported."""
    if received is not None and _on_main_thread():
        for signum in SIGNALS:
            signal.signal(signum, signal.SIG_IGN)


def install_worker() -> None:
    """In a batch's pool worker (its initializer): SIGTERM, which the batch sends when it is
    stopped, stops the run going (it closes its files and says "interrupted") and every later
    one before it starts; an idle worker just ends. Ctrl-C is the batch's own to answer."""
    if _on_main_thread():
        signal.signal(signal.SIGTERM, _record_in_worker)
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def stop_runs(signum: int = signal.SIGTERM) -> None:
    """Stop the runs going in this process, and any about to start, as ``signum`` would (a
    batch stopping its members on Dask workers, where no signal handler reaches their threads)."""
    _record(signum, None)


def forget() -> None:
    """Forget a signal remembered (a Dask worker, after its batch stopped, serves the next)."""
    global received
    received = None
