"""Compiling the numba kernels ahead of a run, in a second process, on a fresh install.

numba compiles a kernel on its first call and keeps the result in its disk cache, so only the
first run after an install compiles, mostly in Python (type inference and lowering): a thread
would hold the interpreter's lock that the run needs. ``falls run`` therefore starts this
module as a process before it imports anything heavy; it compiles the kernels from the last
(:func:`sim.jit.compile_all` with ``reverse``) while the run imports its libraries, builds its
scene and opens its recordings, and the run's own :func:`~sim.jit.compile_all` then compiles
from the first: each loads from the disk cache what the other has compiled, and they meet half
way. The machine code is the same either way, so nothing a run computes depends on the warm-up.
``FALLS_WARM_UP=0`` turns it off.

On a warm cache the warm-up would only load what the run loads too: a second interpreter, its
imports and numba's start-up, CPU taken from the run (and from the other jobs of a busy
machine) for nothing. So a run that found every kernel in the cache leaves a *stamp* beside
it (:func:`note_warm`): the state of numba's index files of those kernels, of the package's
sources, of numba itself and of the settings numba compiles by. A later run starts no warm-up
while the stamp still matches (:func:`is_warm`, a few dozen ``stat`` calls); an edited source, a
recompiled or deleted index, another numba or another ``NUMBA_*`` setting makes it stale, and
the warm-up runs again. A stale stamp that still matched would only cost the speed of one first
run, never a result.
"""

from __future__ import annotations

import atexit
import importlib.util
import json
import os
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

#: Environment variable that turns the warm-up off when set to 0 (to time a run without it).
SWITCH = "FALLS_WARM_UP"

#: The stamp's file name, in ``NUMBA_CACHE_DIR`` if set, else in the package's ``__pycache__``.
STAMP = "falls-kernels.json"


def start() -> subprocess.Popen | None:
    """Start the warm-up process (None if it is switched off, the cache is warm or it cannot be
    started); it is stopped when this process exits, if it is still going."""
    if os.environ.get(SWITCH) == "0" or is_warm():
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


def _sources() -> Path | None:
    """The kernels' package folder (``sim``), found without importing it."""
    found = importlib.util.find_spec("sim")
    if found is None or not found.submodule_search_locations:
        return None
    return Path(next(iter(found.submodule_search_locations)))


def stamp_path() -> Path | None:
    """Where the stamp goes: beside numba's cache of the kernels (None if ``sim`` is not found)."""
    if folder := os.environ.get("NUMBA_CACHE_DIR"):
        return Path(folder) / STAMP
    sources = _sources()
    return None if sources is None else sources / "__pycache__" / STAMP


def _stat(path: Path) -> list[int] | None:
    try:
        status = path.stat()
    except OSError:
        return None
    return [status.st_mtime_ns, status.st_size]


def fingerprint(indexes: Iterable[str], sources: Path) -> dict:
    """What the kernels' cache depends on: numba's ``indexes`` (paths of its ``.nbi`` files)
    and the ``.py`` files under ``sources`` (mtime and size, None where missing), numba's own
    package file, the interpreter and the ``NUMBA_*`` settings."""
    numba = importlib.util.find_spec("numba")
    origin = Path(numba.origin) if numba is not None and numba.origin else None
    return {
        "python": sys.version,
        "numba": [str(origin), _stat(origin) if origin else None],
        "settings": {key: value for key, value in sorted(os.environ.items()) if key.startswith("NUMBA_")},
        "indexes": {path: _stat(Path(path)) for path in sorted(indexes)},
        "sources": {str(path): _stat(path) for path in sorted(sources.rglob("*.py"))},
    }


def is_warm(stamp: Path | None = None, sources: Path | None = None) -> bool:
    """True if the ``stamp`` (default :func:`stamp_path`) matches the cache as it is now."""
    stamp, sources = stamp or stamp_path(), sources or _sources()
    if stamp is None or sources is None:
        return False
    try:
        written = json.loads(stamp.read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(written, dict) or not isinstance(written.get("indexes"), dict) or not written["indexes"]:
        return False
    return written == fingerprint(written["indexes"], sources)


def write_stamp(stamp: Path, indexes: Iterable[str], sources: Path | None = None) -> bool:
    """Write the stamp of the cache whose index files are ``indexes`` (whole or not at all:
    a temporary file renamed); False if it cannot be written (a read-only tree)."""
    sources = sources or _sources()
    if sources is None:
        return False
    partial = stamp.with_name(f"{stamp.name}.{os.getpid()}.partial")
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        partial.write_text(json.dumps(fingerprint(indexes, sources)))
        os.replace(partial, stamp)
    except OSError:
        partial.unlink(missing_ok=True)
        return False
    return True


def note_warm() -> bool:
    """After this process's :func:`sim.jit.compile_all`: if it loaded every kernel from the
    disk cache (numba missed none), stamp the cache as warm, unless a matching stamp is there.
    True if the cache is stamped warm afterwards."""
    from sim import jit

    kernels = [kernel for kernel in jit.KERNELS.values() if kernel.ahead]
    stamp = stamp_path()
    if stamp is None or not kernels:
        return False
    try:
        stats = [kernel.dispatcher.stats for kernel in kernels]
        indexes = [kernel.dispatcher._cache._cache_file._index_path for kernel in kernels]  # type: ignore[attr-defined]
    except AttributeError:  # another numba's internals: no stamp, the warm-up runs as before
        return False
    if not all(each.cache_hits and not each.cache_misses for each in stats):
        return False
    return is_warm(stamp) or write_stamp(stamp, indexes)


def main() -> None:
    """Compile (or load) every kernel, from the last."""
    from sim import jit

    try:
        jit.compile_all(reverse=True)
    except KeyboardInterrupt:  # the run ended first: the cache keeps what is done
        pass


if __name__ == "__main__":
    main()
