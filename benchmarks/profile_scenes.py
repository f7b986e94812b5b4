"""Where a run's time goes, by mechanism: each scene as ``falls run`` runs it (recorders on),
on one thread, under cProfile, its time split into the step's mechanisms and the recording.

    python benchmarks/profile_scenes.py [SCENE ...] [--duration S] [--threads N] [--cold]

Each scene runs once unprofiled (the kernels load, the caches fill) and then once profiled
(``--cold``: only the profiled run, for long scenes; the kernels' loading is a second of it).
Prints, per scene, the share of the run's time in each part: the mechanisms of
:func:`sim.stepping.step` in its order, the parts of the contact rounds (the solids' sweeps,
the pair search's candidates, the drops' touches, impacts, pairs, the rounds' bookkeeping),
and what the recorders and the runner take around the step. cProfile charges every Python
call (a run of many small numpy calls reads slower than it runs), so the shares say where to
look, and timings without it say what a change bought. ``--threads 2`` profiles only the main
thread (the pair search's second thread is not seen).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import runner, scenes  # noqa: E402

#: (label, module file tail, function names): the summed cumulative time of the functions, in
#: the step's order. The contact rounds' parts (indented) are the contacts' own helpers, each
#: called only there (the solids' sweep is also the mist's and the pools', outside them).
PARTS = (
    ("step", "sim/stepping.py", ("step",)),
    ("pool surfaces at the step's start", "sim/splashdown.py", ("standing",)),
    ("emission", "sim/emit.py", ("launch",)),
    ("search start", "sim/search/neighbors.py", ("start",)),
    ("water motion", "sim/motion.py", ("move_water",)),
    ("mist motion", "sim/mist.py", ("move",)),
    ("contacts", "sim/contacts.py", ("resolve",)),
    ("  solid sweeps", "sim/contacts.py", ("_first_solid_hits", "_solid_hits")),
    ("  pair candidates", "sim/search/neighbors.py", ("candidates",)),
    ("  candidates near moved drops", "sim/contacts.py", ("_candidates_near",)),
    ("  touches", "sim/contacts.py", ("_touches",)),
    ("  impacts", "sim/impacts.py", ("strike",)),
    ("  pairs met", "sim/pairs.py", ("meet",)),
    ("  which contact is first", "sim/contacts.py", ("earliest",)),
    ("  fall after contacts", "sim/contacts.py", ("_fall_on",)),
    ("shedding", "sim/shedding.py", ("shed_mist",)),
    ("splashdown", "sim/splashdown.py", ("splashdown",)),
    ("removal", "sim/removal.py", ("remove",)),
)


def cumulative(stats: pstats.Stats, tail: str, names: tuple[str, ...]) -> float:
    """Summed cumulative seconds of the functions ``names`` defined in a file ending with ``tail``."""
    total = 0.0
    for (file, _, function), (_, _, _, cum, _) in stats.stats.items():  # type: ignore[attr-defined]
        if function in names and file.replace("\\", "/").endswith(tail):
            total += cum
    return total


def profile(path: Path, duration: float | None, threads: int, warm: bool = True) -> dict[str, float]:
    overrides = () if duration is None else (f"duration={duration}",)
    spec = scenes.load(path, overrides)
    with tempfile.TemporaryDirectory() as scratch:
        if warm:
            runner.run(spec, Path(scratch) / "warm", threads=threads)
        profiler = cProfile.Profile()
        start = time.perf_counter()
        profiler.enable()
        result = runner.run(spec, Path(scratch) / "profiled", threads=threads)
        profiler.disable()
        wall = time.perf_counter() - start
    if result.status != "completed":
        raise SystemExit(f"{path}: the profiled run {result.status}: {result.error}")
    stats = pstats.Stats(profiler)
    seconds = {label: cumulative(stats, tail, names) for label, tail, names in PARTS}
    seconds["run"] = wall
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="*", type=Path)
    parser.add_argument("--duration", type=float, default=None, help="s of simulated time (default: the scene's)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cold", action="store_true", help="no unprofiled run first")
    args = parser.parse_args()
    paths = args.scenes or sorted((ROOT / "scenes").glob("*.toml"))
    results = {path.stem: profile(path, args.duration, args.threads, not args.cold) for path in paths}
    names = list(results)
    print("| part | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    print("| run, s (profiled) | " + " | ".join(f"{results[n]['run']:.1f}" for n in names) + " |")
    for label, _, _ in PARTS:
        cells = [f"{100 * results[n][label] / results[n]['run']:.0f} %" for n in names]
        name = "- " + label.strip() if label.startswith("  ") else label
        print(f"| {name} | " + " | ".join(cells) + " |")
    recording = [100 * (1 - results[n]["step"] / results[n]["run"]) for n in names]
    print("| recording, set-up and closing | " + " | ".join(f"{r:.0f} %" for r in recording) + " |")


if __name__ == "__main__":
    main()
