"""The kernels: one compiled signature each, compiled ahead by :func:`sim.jit.compile_all`, and
the warm-up that runs it in a second process on a fresh install."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, SCENES

from pipeline import warmup

pytestmark = pytest.mark.slow


def python(code: str, cache, **env) -> subprocess.CompletedProcess:
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(cache), **env}
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=environment, capture_output=True, text=True, timeout=600
    )


#: Prints the kernels' names, how many compiled (not loaded) and numba's cache misses.
COMPILE_ALL = (
    "import json, sys\n"
    "from sim import jit\n"
    "compiled = jit.compile_all(reverse='reverse' in sys.argv)\n"
    "misses = sum(len(k.dispatcher.stats.cache_misses) for k in jit.KERNELS.values())\n"
    "signatures = [len(k.dispatcher.signatures) for k in jit.KERNELS.values()]\n"
    "ahead = [k.name for k in jit.KERNELS.values() if k.ahead]\n"
    "print(json.dumps({'names': list(jit.KERNELS), 'ahead': ahead, 'compiled': compiled, 'misses': misses,\n"
    "                  'signatures': signatures}))"
)


def test_compile_all_fills_the_cache_so_that_a_later_process_compiles_nothing(tmp_path):
    """On an empty cache ``compile_all`` compiles every kernel of every module that defines
    one, each for exactly one signature, except the two only moving solids and large meshes
    use (compiled on their first call, so that other scenes' first run does not wait for
    them); a later process loads all of them from the disk cache (numba counts no cache
    miss), and so does one that starts from the other end."""
    cache = tmp_path / "cache"
    first = python(COMPILE_ALL, cache)
    assert first.returncode == 0, first.stderr
    cold = json.loads(first.stdout)
    assert sorted(set(cold["names"]) - set(cold["ahead"])) == ["balls_near", "sweep_grid"]
    assert len(cold["ahead"]) >= 15 and sorted(cold["compiled"]) == sorted(cold["ahead"])
    assert set(cold["signatures"]) == {1, 0}  # the two left for their first call: none yet
    for code in (COMPILE_ALL, COMPILE_ALL.replace("sys.argv", "['reverse']")):
        again = python(code, cache)
        assert again.returncode == 0, again.stderr
        warm = json.loads(again.stdout)
        assert warm["compiled"] == [] and warm["misses"] == 0 and warm["names"] == cold["names"]


def test_a_first_run_with_the_warm_up_gives_the_results_of_one_without(tmp_path):
    """The warm-up changes where the kernels are compiled, not what they compute: a run on an
    empty cache (warm-up on) and one with the warm-up off give the same statistics, and the
    warm-up process leaves no kernel for a later process to compile."""
    runs = {}
    for name, switch in (("warmed", "1"), ("alone", "0")):
        runs[name] = _fountain(tmp_path / name, tmp_path / f"cache-{name}", switch)
    assert runs["warmed"]["totals"] == runs["alone"]["totals"] and runs["warmed"]["totals"]
    assert runs["warmed"]["series"] == runs["alone"]["series"]
    later = python(COMPILE_ALL, tmp_path / "cache-warmed")
    assert later.returncode == 0, later.stderr
    assert json.loads(later.stdout)["compiled"] == []
    # A run that compiled kernels stamps nothing (the one compiling alone surely did; the warmed
    # one shares the compiling with its warm-up, how much is timing); one that loaded them all
    # stamps the cache warm, and from then on a run starts no warm-up (its results unchanged).
    assert not (tmp_path / "cache-alone" / warmup.STAMP).exists()
    runs["stamped"] = _fountain(tmp_path / "stamped", tmp_path / "cache-warmed", "1")
    assert runs["stamped"]["totals"] == runs["alone"]["totals"]
    stamp = json.loads((tmp_path / "cache-warmed" / warmup.STAMP).read_text())
    assert len(stamp["indexes"]) == len(json.loads(later.stdout)["ahead"])
    assert all(Path(index).is_relative_to(tmp_path / "cache-warmed") for index in stamp["indexes"])
    started = python("from pipeline import warmup\nprint(warmup.start())", tmp_path / "cache-warmed")
    assert started.returncode == 0 and started.stdout.strip() == "None", started.stderr


def _fountain(out: Path, cache: Path, switch: str) -> dict:
    """The statistics of a 0.2 s fountain run through ``falls`` on numba's cache ``cache``."""
    command = ["run", str(SCENES / "fountain.toml"), "--set", "duration=0.2", "--sink", "audio", "--out", str(out)]
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.entry", *command],
        cwd=ROOT,
        env={**os.environ, "NUMBA_CACHE_DIR": str(cache), warmup.SWITCH: switch},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    return json.loads((out / "stats.json").read_text())


def test_a_stamp_goes_stale_with_any_change_to_what_the_cache_depends_on(tmp_path, monkeypatch):
    """The stamp holds while nothing it depends on changes, and a run with a matching stamp
    starts no warm-up process; a changed or deleted index, an edited source, another
    ``NUMBA_*`` setting or a damaged stamp each make it stale (the warm-up runs again)."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    sources = tmp_path / "sim"
    (sources / "solids").mkdir(parents=True)
    (sources / "solids" / "sweep.py").write_text("x = 1\n")
    indexes = [tmp_path / "cache" / f"kernel{k}.nbi" for k in range(3)]
    for index in indexes:
        index.parent.mkdir(exist_ok=True)
        index.write_bytes(b"index")
    stamp = warmup.stamp_path()
    assert stamp == tmp_path / "cache" / warmup.STAMP
    assert not warmup.is_warm(stamp, sources)  # no stamp yet

    def stale_after(change) -> bool:
        assert warmup.write_stamp(stamp, map(str, indexes), sources) and warmup.is_warm(stamp, sources)
        change()
        return not warmup.is_warm(stamp, sources)

    assert stale_after(lambda: indexes[1].write_bytes(b"index, recompiled"))
    assert stale_after(lambda: indexes[2].unlink())
    indexes.pop()
    assert stale_after(lambda: (sources / "solids" / "sweep.py").write_text("x = 2.0\n"))
    assert stale_after(lambda: (sources / "solids" / "new.py").write_text(""))
    assert stale_after(lambda: monkeypatch.setenv("NUMBA_OPT", "0"))
    assert stale_after(lambda: stamp.write_text("{not json"))
    assert not stale_after(lambda: None)
    assert not list(stamp.parent.glob("*.partial"))
    # start() asks the stamp of the real sources: a matching one means no process.
    assert warmup.write_stamp(stamp, map(str, indexes)) and warmup.start() is None
    indexes[0].write_bytes(b"index, recompiled")
    process = warmup.start()
    assert process is not None
    process.terminate()
    process.wait(timeout=30)


def test_the_warm_up_process_ends_with_the_run(tmp_path):
    """A run that ends before the warm-up has compiled everything stops it: no process of the
    run outlives it."""
    code = "import os, sys\nfrom pipeline import warmup\nprocess = warmup.start()\nprint(process.pid, flush=True)\n"
    done = python(code, tmp_path / "cache")
    assert done.returncode == 0, done.stderr
    pid = int(done.stdout.split()[0])
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
