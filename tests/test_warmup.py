"""The warm-up that compiles the numba kernels in a second process on a fresh install."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
import time

import pytest
from conftest import ROOT, SCENES

from pipeline import warmup

pytestmark = pytest.mark.slow


def python(code: str, cache, **env) -> subprocess.CompletedProcess:
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(cache), **env}
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=environment, capture_output=True, text=True, timeout=300
    )


def test_the_warm_up_fills_the_cache_so_that_a_run_compiles_no_kernel(tmp_path, monkeypatch):
    """On an empty cache the warm-up compiles every kernel, the quick start's in their order
    of first use, and reports each; a later process then loads all of them from the disk
    cache (numba counts no cache miss) and the check for a warm cache sees it."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))
    assert not warmup.cached()
    done = python("from pipeline.warmup import main; main()", cache)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.split()
    finished = lines[3::4]  # "start NAME done NAME" for each kernel
    assert finished[: len(warmup.ORDER)] == list(warmup.ORDER)
    assert warmup.cached()
    loaded = python(
        "from sim import kernels\n"
        "for call in kernels.KERNELS.values(): call.compile()\n"
        "print(sum(len(c.dispatcher.stats.cache_misses) for c in kernels.KERNELS.values()),"
        " len(kernels.KERNELS), sorted(kernels.KERNELS) == sorted(set(kernels.KERNELS)))",
        cache,
    )
    misses, count, _ = loaded.stdout.split()
    assert loaded.returncode == 0, loaded.stderr
    assert misses == "0" and int(count) == len(set(finished)) >= len(warmup.ORDER)


def test_a_first_run_with_the_warm_up_gives_the_results_of_one_without(tmp_path):
    """The warm-up changes where the kernels are compiled, not what they compute: a run on an
    empty cache (warm-up on) and one with the warm-up off give the same statistics; the
    first leaves the cache warm."""
    runs = {}
    for name, switch in (("warmed", "1"), ("alone", "0")):
        command = ["run", str(SCENES / "fountain.toml"), "--set", "duration=0.2", "--sink", "audio"]
        done = subprocess.run(
            [sys.executable, "-m", "pipeline.entry", *command, "--out", str(tmp_path / name)],
            cwd=ROOT,
            env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / f"cache-{name}"), warmup.SWITCH: switch},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr
        runs[name] = json.loads((tmp_path / name / "stats.json").read_text())
    assert runs["warmed"]["totals"] == runs["alone"]["totals"] and runs["warmed"]["totals"]
    assert runs["warmed"]["series"] == runs["alone"]["series"]
    # Only the warmed run's cache was filled by the warm-up (the other's by the run alone).
    assert any((tmp_path / "cache-warmed").rglob("kernels.along-*.nbi"))


@contextlib.contextmanager
def compiling_slowly(seconds: float):
    """A stand-in warm-up process (a real child) that reports compiling a kernel "slow" for
    ``seconds``, followed by the run's :class:`warmup.WarmUp`, once it has seen the start."""
    script = (
        f"import time\nprint('start slow', flush=True)\ntime.sleep({seconds})\n"
        "print('done slow', flush=True)\ntime.sleep(5)"
    )
    process = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        warm = warmup.WarmUp(process)
        deadline = time.monotonic() + 10
        while warm.current != "slow" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert warm.current == "slow"
        yield warm
    finally:
        process.kill()
        process.wait()


def test_a_run_waits_for_the_kernel_the_warm_up_is_compiling_and_for_no_other():
    """The run follows the warm-up's reports: asking for the kernel being compiled waits until
    it is done; asking for any other returns at once (the run compiles or loads it itself)."""
    with compiling_slowly(1.5) as warm:
        begin = time.perf_counter()
        warm.wait("other")
        assert time.perf_counter() - begin < 0.2
        waited = threading.Thread(target=warm.wait, args=("slow",))
        begin = time.perf_counter()
        waited.start()
        waited.join(timeout=10)
        assert not waited.is_alive() and time.perf_counter() - begin > 0.5 and "slow" in warm.done


def test_the_run_imports_its_late_modules_while_it_first_waits_for_a_kernel(tmp_path, monkeypatch):
    """The modules a run needs only at its end are imported on a thread when the run first has
    to wait for the kernel the warm-up is compiling (time it would spend idle), and not when
    it asks for a kernel it need not wait for."""
    (tmp_path / "falls_late_probe.py").write_text("IMPORTED = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(warmup, "LATE_IMPORTS", ("falls_late_probe",))
    monkeypatch.delitem(sys.modules, "falls_late_probe", raising=False)
    with compiling_slowly(1.0) as warm:
        warm.wait("other")  # no wait, so no idle time to fill
        time.sleep(0.3)
        assert "falls_late_probe" not in sys.modules
        warm.wait("slow")
        deadline = time.monotonic() + 5
        while "falls_late_probe" not in sys.modules and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sys.modules["falls_late_probe"].IMPORTED
