"""Event rates of the bundled scenes at a time step dt and at dt / 2: do they converge?

    python benchmarks/dt_convergence.py [SCENES...] [--seeds 3] [--factor 2] [-j 2] [--limit 10]

Every scene runs its full duration at its own dt and at dt / factor, for each seed (statistics
only, no recording). For every event rate (impacts, splits, bounces, coalescences, each mist
cause, absorptions) it prints the mean rate over the seeds at both steps, the relative change
and its standard error. Exit code 1 if any rate moves by more than ``--limit`` percent (rates
below ``--floor`` events/s at both steps are shown but not judged: a handful of events is noise).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sim  # noqa: E402
from pipeline.scenes import find_scenes, load  # noqa: E402

#: The rates compared, each a function of one step's events.
RATES = {
    "impacts": lambda e: len(e.impacts),
    "splits": lambda e: len(e.splits),
    "bounces": lambda e: int(np.count_nonzero(e.pairs.outcome == sim.PairOutcome.BOUNCE)),
    "coalescences": lambda e: int(np.count_nonzero(e.pairs.outcome == sim.PairOutcome.COALESCE)),
    **{
        f"mist_{cause.name.lower()}": (lambda e, c=cause: int(np.count_nonzero(e.mist.cause == c)))
        for cause in sim.MistCause
    },
    "absorbed": lambda e: e["removed_absorbed"],
}


def measure(path: str, dt: float, seed: int) -> dict[str, float]:
    """Events per second of simulated time of one run of the scene at ``path`` with ``dt``."""
    spec = load(path, overrides=(f"dt={dt!r}",)).scene
    rng = np.random.default_rng(seed)
    model, state = sim.build(spec, rng=rng)
    totals = dict.fromkeys(RATES, 0)
    for _ in range(spec.step_count):
        result = sim.step(model, state, spec.dt, rng=rng)
        state = result.state
        for name, count in RATES.items():
            totals[name] += count(result.events)
    duration = spec.step_count * spec.dt
    return {name: total / duration for name, total in totals.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenes", nargs="*", default=[str(ROOT / "scenes")])
    parser.add_argument("--seeds", type=int, default=3, help="seeds per scene and step (1, 2, ...)")
    parser.add_argument("--factor", type=float, default=2.0, help="the finer step is dt / factor")
    parser.add_argument("-j", "--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--limit", type=float, default=10.0, help="largest allowed change, percent")
    parser.add_argument("--floor", type=float, default=5.0, help="events/s below which a rate is not judged")
    args = parser.parse_args()

    paths = [str(p) for p in find_scenes([Path(s) for s in args.scenes])]
    seeds = range(1, args.seeds + 1)
    jobs = {}
    began = time.perf_counter()
    with concurrent.futures.ProcessPoolExecutor(args.jobs) as pool:
        for path in paths:
            dt = load(path).scene.dt
            for fine in (False, True):
                for seed in seeds:
                    step = dt / args.factor if fine else dt
                    jobs[path, fine, seed] = pool.submit(measure, path, step, seed)
        results = {key: job.result() for key, job in jobs.items()}
    failed = False
    print(f"| scene | rate (1/s) | dt | dt/{args.factor:g} | change | +- s.e. |")
    print("|---|---|---|---|---|---|")
    for path in paths:
        name = Path(path).stem
        for rate in RATES:
            coarse = np.array([results[path, False, s][rate] for s in seeds])
            fine = np.array([results[path, True, s][rate] for s in seeds])
            if coarse.mean() == 0 and fine.mean() == 0:
                continue
            change = fine.mean() / coarse.mean() - 1 if coarse.mean() else np.inf
            spread = np.sqrt(coarse.var(ddof=1) / len(seeds) + fine.var(ddof=1) / len(seeds)) if len(seeds) > 1 else 0
            error = spread / coarse.mean() if coarse.mean() else np.inf
            judged = max(coarse.mean(), fine.mean()) >= args.floor
            bad = judged and abs(change) * 100 > args.limit
            failed |= bad
            mark = " **over**" if bad else ("" if judged else " (too rare to judge)")
            print(
                f"| {name} | {rate} | {coarse.mean():.1f} | {fine.mean():.1f} | {100 * change:+.1f} % |"
                f" {100 * error:.1f} %{mark} |"
            )
    print(f"\n{len(jobs)} runs in {time.perf_counter() - began:.0f} s; limit {args.limit:g} %")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
