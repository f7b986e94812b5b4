"""Time ``falls run``'s start on an empty numba cache (a fresh install) and on a warm one.

    python benchmarks/bench_cold_start.py [SCENE] [--repeat N] [--steps K] [--compile] [--no-warm-up]

Each repeat runs ``falls run SCENE`` for ``--steps`` steps (default 1) as a new process twice:
first with ``NUMBA_CACHE_DIR`` pointing at an empty folder, so every kernel the steps use is
compiled, then again on the cache that run filled. The wall times are of the whole command:
interpreter start, imports, scene set-up, the steps, the recordings closed. On an empty cache
``falls run`` compiles the kernels in a second process beside its imports
(:mod:`pipeline.warmup`); ``--no-warm-up`` times it without (``FALLS_WARM_UP=0``). ``--compile``
also runs the scene's whole duration once on an empty cache, with the warm-up off, and sums
numba's compile events (top-level compilations only): the compiling a first run after an
install needs in all.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Sums the top-level compile events of a ``falls run`` in this process (``--compile``).
COMPILE_PROBE = """
import sys, time
from numba.core import event
spent, depth, started = [0.0, 0], [0], [0.0]
class Listener(event.Listener):
    def on_start(self, e):
        if depth[0] == 0:
            started[0] = time.perf_counter()
        depth[0] += 1
    def on_end(self, e):
        depth[0] -= 1
        if depth[0] == 0:
            spent[0] += time.perf_counter() - started[0]
            spent[1] += 1
event.register("numba:compile", Listener())
sys.argv = ["falls", "run", *sys.argv[1:]]
from pipeline.entry import main
try:
    main()
finally:
    print(f"COMPILED {spent[0]:.3f} {spent[1]}", file=sys.stderr)
"""


def falls_run(
    scene: Path, cache: Path, out: Path, overrides: list[str], probe: bool = False, warm_up: bool = True
) -> tuple[float, str]:
    """Wall time (s) and stderr of one ``falls run`` in a new process with numba's ``cache``
    (the ``probe`` counts the compiling in that process, with the warm-up off)."""
    sets = [arg for value in overrides for arg in ("--set", value)]
    command = [sys.executable, "-c", COMPILE_PROBE] if probe else [sys.executable, "-m", "pipeline.entry", "run"]
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    if probe or not warm_up:
        environment["FALLS_WARM_UP"] = "0"
    started = time.perf_counter()
    done = subprocess.run(
        [*command, str(scene), *sets, "--out", str(out)], cwd=ROOT, env=environment, capture_output=True, text=True
    )
    elapsed = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"falls run failed:\n{done.stderr}")
    return elapsed, done.stderr


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scene", nargs="?", type=Path, default=ROOT / "scenes" / "horseshoe.toml")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--steps", type=int, default=1, help="steps of each timed run")
    parser.add_argument("--compile", action="store_true", help="also sum the compiling of a whole run")
    parser.add_argument("--no-warm-up", action="store_true", help="compile in the run's own process only")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    from pipeline import scenes

    dt = scenes.load(args.scene).scene.dt
    short = [f"duration={args.steps * dt!r}"]
    print(f"{'run':>4s} {'empty cache s':>14s} {'warm cache s':>13s}   ({args.steps} step(s) of {args.scene.name})")
    with tempfile.TemporaryDirectory() as scratch:
        for k in range(args.repeat):
            cache = Path(scratch) / f"cache{k}"
            runs = {"warm_up": not args.no_warm_up}
            cold, _ = falls_run(args.scene, cache, Path(scratch) / f"cold{k}", short, **runs)
            warm, _ = falls_run(args.scene, cache, Path(scratch) / f"warm{k}", short, **runs)
            print(f"{k + 1:4d} {cold:14.2f} {warm:13.2f}", flush=True)
        if args.compile:
            whole, log = falls_run(args.scene, Path(scratch) / "whole", Path(scratch) / "whole-run", [], probe=True)
            seconds, count = next(line.split()[1:] for line in log.splitlines() if line.startswith("COMPILED"))
            print(f"whole run on an empty cache: {whole:.1f} s, {float(seconds):.1f} s of it compiling {count} kernels")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
