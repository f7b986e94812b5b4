"""Compiling the numba kernels ahead of a run, in a second process, on a fresh install.

numba compiles a kernel on its first call and keeps the result in its disk cache, so only the
first run after an install compiles: about 5 s for the quick start's 15 kernels, mostly in
Python (type inference and lowering), so a thread would hold the interpreter's lock that the
run needs. ``falls run`` therefore starts this module as a process before it imports anything
heavy: the process compiles the kernels into the same cache, in the order a run first calls
them, while the run imports its libraries, builds its scene and opens its recordings. When the
run first calls a kernel, it loads it from the cache if the warm-up has compiled it, waits for
it if the warm-up is compiling it at that moment, or else compiles it itself. On a warm cache
the process only loads the kernels and exits; the results are the same machine code either
way, so nothing a run computes depends on the warm-up. While the run first waits for a
kernel, a thread imports the modules it needs only at its end (:data:`LATE_IMPORTS`).
``FALLS_WARM_UP=0`` turns it off.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import subprocess
import sys
import threading
import types
from pathlib import Path

#: The order in which the quick start (scenes/horseshoe.toml) first calls the kernels; the
#: rest follow in the order of :mod:`sim.kernels`.
ORDER = (
    "along",
    "_counted_in_a_table",
    "add_wind",
    "near_sphere",
    "plane_hits",
    "near_box",
    "search_points",
    "settle",
    "listed_within",
    "keep_pairs",
    "sweep_boxes",
    "near_faces",
    "drift_at",
    "cell_means",
    "_counted_in_a_hash",
)
#: Environment variable that turns the warm-up off when set to 0 (to time a run without it).
SWITCH = "FALLS_WARM_UP"
#: Longest wait (s) for the kernel the warm-up is compiling before compiling it here anyway.
PATIENCE = 30.0
#: Modules a run imports only at its end (the audio sink's filters: over half a second),
#: imported on a thread from the run's first wait for a kernel, in time it would spend idle.
LATE_IMPORTS = ("scipy.signal",)


class WarmUp:
    """The warm-up process, as the run sees it: which kernels it has compiled (``done``) and
    which one it is compiling (``current``), from the lines it prints."""

    def __init__(self, process: subprocess.Popen):
        self.process = process
        self.done: set[str] = set()
        self.current: str | None = None
        self._changed = threading.Condition()
        self._idle_used = False
        threading.Thread(target=self._follow, name="falls-warm-up", daemon=True).start()

    def _follow(self) -> None:
        for line in self.process.stdout:
            word, _, name = line.strip().partition(" ")
            with self._changed:
                if word == "start":
                    self.current = name
                elif word == "done":
                    self.done.add(name)
                    self.current = None
                self._changed.notify_all()
        with self._changed:  # the process ended (finished, or failed): wait for it no more
            self.current = None
            self._changed.notify_all()

    def wait(self, name: str) -> None:
        """Return once the kernel ``name`` can be compiled here without compiling it twice:
        the warm-up compiled it, is not compiling it, or has taken too long over it."""
        with self._changed:
            if self.current == name and not self._idle_used:  # the run is about to wait: use the time
                self._idle_used = True
                threading.Thread(target=_import_late, name="falls-late-imports", daemon=True).start()
            self._changed.wait_for(lambda: self.current != name, timeout=PATIENCE)


def _import_late() -> None:
    """Import :data:`LATE_IMPORTS` (one missing is the run's to report, when it needs it)."""
    for module in LATE_IMPORTS:
        try:
            importlib.import_module(module)
        except ImportError:
            pass


def cached() -> bool:
    """Whether numba's disk cache holds the kernels of this source of :mod:`sim.kernels`: the
    index of its first kernel, where numba keeps it (under ``NUMBA_CACHE_DIR`` if set, else
    beside the source or in the user's cache folder), carries the source's stamp (numba's: the SHA-256
    of the file). A check of a few files, without importing numba."""
    source = Path(importlib.util.find_spec("sim").submodule_search_locations[0]) / "kernels.py"
    folder = source.parent
    # numba's folder name for a source folder in a cache root: its name and a hash of its path.
    beside = f"{folder.name}_{hashlib.sha1(str(folder).encode()).hexdigest()}"
    user = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "numba" / beside
    chosen = os.environ.get("NUMBA_CACHE_DIR")  # numba then caches there only
    roots = [Path(chosen) / beside] if chosen else [folder / "__pycache__", user]
    stamp = hashlib.sha256(source.read_bytes()).digest()
    return any(stamp in index.read_bytes() for root in roots for index in root.glob(f"kernels.{ORDER[0]}-*.nbi"))


def start() -> WarmUp | None:
    """Start the warm-up process, if the kernels are not cached yet, and have this process's
    kernels wait for it (None if it is not needed or cannot be started: the run then loads or
    compiles its kernels itself)."""
    if os.environ.get(SWITCH) == "0" or cached():
        return None
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", "pipeline.warmup"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
    except OSError:
        return None
    warm = WarmUp(process)
    from sim import kernels

    kernels.before_compile = warm.wait
    return warm


def main() -> None:
    """Compile (or load) every kernel, in :data:`ORDER` first, printing ``start NAME`` and
    ``done NAME`` around each; stop when the run that started this process is gone."""
    # The kernels need numba and numpy only: the package's other modules (scipy, the model)
    # are left out by standing in for its __init__ (the module keeps its name, sim.kernels,
    # and so its cache files).
    if "sim" not in sys.modules:
        package = types.ModuleType("sim")
        package.__path__ = importlib.util.find_spec("sim").submodule_search_locations
        sys.modules["sim"] = package
    from sim import kernels

    names = [*ORDER, *(name for name in kernels.KERNELS if name not in ORDER)]
    try:
        for name in names:
            print("start", name, flush=True)
            kernels.KERNELS[name].compile()
            print("done", name, flush=True)
    except (BrokenPipeError, KeyboardInterrupt):  # the run ended first: the cache keeps what is done
        pass


if __name__ == "__main__":
    main()
