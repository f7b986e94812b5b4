"""Ctrl-C and SIGTERM: a run ends cleanly whenever they arrive.

SIGTERM is what batch schedulers, container runtimes and ``timeout`` send; it is handled like
Ctrl-C (SIGINT). While a run steps, the first signal raises :class:`Interrupted` so that the
step loop stops; from then on (and from the moment the run starts closing its files) signals
are only remembered, so that a second Ctrl-C cannot cut the closing short and leave files
half-written under their final names. The command then exits with 128 + the signal number
(130 for SIGINT, 143 for SIGTERM), as shells report a process a signal ended.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any, TypeAlias

#: What ``signal.signal`` installs and returns: a handler, SIG_DFL or SIG_IGN, or None (a
#: handler not installed from Python).
Handler: TypeAlias = Callable[[int, FrameType | None], Any] | int | signal.Handlers | None

#: The signals a run answers.
SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: The first signal received since :func:`install_terminate`, even if the exception it raised
#: was swallowed (a library's bare ``except:`` while it is imported): checked again later.
received: int | None = None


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


class Guard:
    """Within ``with Guard() as guard:`` (on the main thread; elsewhere it does nothing), the
    first SIGINT or SIGTERM raises :class:`Interrupted`; after :meth:`hold`, and after that
    first signal, signals are recorded in ``signum`` (the first one) and not raised. The
    previous handlers come back on exit, unless ``keep`` and a signal came: then signals are
    ignored after it (a command that ends with the interrupted run has nothing left to stop,
    and another Ctrl-C must not turn its exit into a traceback or a death by signal). A signal
    the process ignores (a shell's background job ignores SIGINT) stays ignored."""

    def __init__(self, keep: bool = False) -> None:
        self.signum: int | None = None
        self.keep = keep
        self._holding = False
        self._previous: dict[int, Handler] = {}

    def __enter__(self) -> Guard:
        if received is not None:  # a signal came while the command started: do not begin
            raise Interrupted(received)
        if threading.current_thread() is threading.main_thread():
            for signum in SIGNALS:
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum: int, _frame) -> None:
        if self.signum is None:
            self.signum = signum
        if not self._holding:
            self._holding = True  # a second signal while unwinding is held, not raised
            raise Interrupted(signum)

    def hold(self) -> None:
        """From now on, record signals without raising them (the files are being closed)."""
        self._holding = True

    @property
    def signal_name(self) -> str | None:
        return None if self.signum is None else signal.Signals(self.signum).name

    def __exit__(self, *_exc) -> None:
        if self.keep and self.signum is not None:
            # Ignored, not held: Python's shutdown restores the default of its own handlers.
            for signum in self._previous:
                signal.signal(signum, signal.SIG_IGN)
            return
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def stop_if_received() -> None:
    """Raise :class:`Interrupted` if a signal came since :func:`install_terminate`."""
    if received is not None:
        raise Interrupted(received)


def install_terminate() -> None:
    """Make SIGINT and SIGTERM stop the command with :class:`Interrupted` (which names the
    signal, so the command exits 130 or 143 with one line), from start-up on; a signal the
    process ignores stays ignored."""
    if threading.current_thread() is threading.main_thread():

        def terminate(signum, _frame):
            global received
            received = received or signum
            raise Interrupted(signum)

        for signum in SIGNALS:
            if signal.getsignal(signum) is not signal.SIG_IGN:
                signal.signal(signum, terminate)
