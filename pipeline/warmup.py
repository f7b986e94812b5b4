"""Compiling the numba kernels ahead of a run, in a second process, on a fresh install.

numba compiles a kernel on its first call and keeps the result in its disk cache, so only the
first run after an install compiles (about 5 s for the quick start's kernels), mostly in
Python (type inference and lowering): a thread would hold the interpreter's lock that the run
needs. ``falls run`` therefore starts this module as a process before it imports anything
heavy; it compiles the kernels from the last (:func:`sim.jit.compile_all` with ``reverse``)
while the run imports its libraries, builds its scene and opens its recordings, and the run's
own :func:`~sim.jit.compile_all` then compiles from the first: each loads from the disk cache
what the other has compiled, and they meet half way. On a warm cache both only load. The
machine code is the same either way, so nothing a run computes depends on the warm-up.
``FALLS_WARM_UP=0`` turns it off.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys

#: Environment variable that turns the warm-up off when set to 0 (to time a run without it).
SWITCH = "FALLS_WARM_UP"


def start() -> subprocess.Popen | None:
    """Start the warm-up process (None if it is switched off or cannot be started); it is
    stopped when this process exits, if it is still going."""
    if os.environ.get(SWITCH) == "0":
        return None
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", "pipeline.warmup"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    except OSError:
        return None
    atexit.register(_stop, process)
    return process


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            process.kill()


def main() -> None:
    """Compile (or load) every kernel, from the last."""
    from sim import jit

    try:
        jit.compile_all(reverse=True)
    except KeyboardInterrupt:  # the run ended first: the cache keeps what is done
        pass


if __name__ == "__main__":
    main()
