"""Break each mechanism on purpose and check that the fast tests notice.

    python benchmarks/named_mutations.py [NAME ...] [--list] [--tests FILE ...]

Each mutation below is a small, plausible bug in one mechanism of ``sim/`` (a sign, a dropped
factor, a step-size assumption, a mechanism switched off). For each one the script copies the
project into a temporary folder, applies the change, runs ``pytest -m "not slow"`` there and
reports whether the tests failed (killed) or passed (survived). A survivor is a mechanism the
tests do not specify. The full, undirected study is ``mutmut run`` (see the README).

First, as a control, the same fast suite runs on an unmutated copy: if it fails, every mutation
would read "killed" whatever it broke, so the script says so in one line and exits with 2
without trying any. Exit codes: 0 every mutation killed, 1 some survived, 2 no report.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: What each copy of the project holds: everything the tests import or read (the benchmarks
#: too: tests/test_benchmarks.py imports them, and without them its collection fails; the README:
#: its scene example is tested).
COPIED = ("sim", "pipeline", "tests", "scenes", "baselines", "benchmarks", "pyproject.toml", "README.md")

#: name -> (file, original text, mutated text)
MUTATIONS = {
    "shield law exponential": (
        "sim/wind.py",
        "return np.exp(-count / wind.shield_count)",
        "return 1.0 / (1.0 + count / wind.shield_count)",
    ),
    "shield law none": (
        "sim/wind.py",
        "if wind.shield_law is ShieldLaw.NONE or len(positions) == 0:",
        "if len(positions) == 0:",
    ),
    "friction at impacts": (
        "sim/impacts.py",
        "np.minimum(friction * impulse, speed)",
        "np.minimum(0.0 * impulse, speed)",
    ),
    "friction while sliding": (
        "sim/impacts.py",
        "return coulomb(along - normal_part, approach, friction) + normal_part",
        "return along",
    ),
    "lifetime jitter": (
        "sim/shedding.py",
        "jitter = 2.0 * rng.uniform(step, born, purpose(LIFETIME))[:, 0] - 1.0",
        "jitter = rng.uniform(step, born, purpose(LIFETIME))[:, 0]",
    ),
    "puffs born aged (the old head start)": (
        "sim/shedding.py",
        "puffs.age[rows] = 0.0",
        "puffs.age[rows] = spec.lifetime * spec.lifetime_jitter * rng.uniform(step, born, 9)[:, 0]",
    ),
    "holding mist at solids": ("sim/mist.py", "    hold_at_solids(model, puffs)\n", "\n"),
    "entrainment weight": (
        "sim/mist.py",
        "air = air + spec.entrainment * cell_mean(",
        "air = air + 0.5 * spec.entrainment * cell_mean(",
    ),
    "O'Rourke f(gamma)": (
        "sim/pairs.py",
        "f = gamma**3 - 2.4 * gamma**2 + 2.7 * gamma",
        "f = gamma**3 - 2.4 * gamma**2 + 2.7",
    ),
    "O'Rourke on the diameter (the old We)": (
        "sim/pairs.py",
        "weber_number(speed, small, physics)",
        "weber_number(speed, 2.0 * small, physics)",
    ),
    "Weber criterion on the radius": (
        "sim/pairs.py",
        "weber_number(speed, 2.0 * np.minimum(radius_i, radius_j), physics)",
        "weber_number(speed, np.minimum(radius_i, radius_j), physics)",
    ),
    "split children's spread": (
        "sim/impacts.py",
        "np.minimum(spread * vec.norm(rebound), spare)",
        "np.minimum(0.5 * spread * vec.norm(rebound), spare)",
    ),
    "split_min_radius": ("sim/impacts.py", "    split &= radius > materials.split_min_radius[solid]\n", "\n"),
    "sign of buoyancy": ("sim/mist.py", "np.array([0.0, 0.0, spec.buoyancy])", "np.array([0.0, 0.0, -spec.buoyancy])"),
    "velocity mist inherits": (
        "sim/shedding.py",
        "spec.inherit * water.velocity[parents]",
        "0.5 * spec.inherit * water.velocity[parents]",
    ),
    "perturbed-normal guard: tilt": (
        "sim/impacts.py",
        "keep = (vec.dot(tilted, normal) < SMALLEST_TILT_COSINE) | (vec.dot(tilted, velocity) >= 0)",
        "keep = vec.dot(tilted, velocity) >= 0",
    ),
    "perturbed-normal guard: facing": (
        "sim/impacts.py",
        "keep = (vec.dot(tilted, normal) < SMALLEST_TILT_COSINE) | (vec.dot(tilted, velocity) >= 0)",
        "keep = vec.dot(tilted, normal) < SMALLEST_TILT_COSINE",
    ),
    "turbulence decay for a fixed step": (
        "sim/mist.py",
        "decay = np.exp(-dt / spec.turbulence_time)",
        "decay = np.exp(-0.004 / spec.turbulence_time)",
    ),
    "turbulence noise for a fixed step": (
        "sim/mist.py",
        "np.sqrt(-np.expm1(-2.0 * dt / spec.turbulence_time))",
        "np.sqrt(-np.expm1(-2.0 * 0.004 / spec.turbulence_time))",
    ),
    "speed mist capped at one per step (the old cap)": (
        "sim/shedding.py",
        "spec.speed_rate * flown[fast], allowed[fast])",
        "spec.speed_rate * flown[fast], np.minimum(allowed[fast], 1))",
    ),
    "braking mist per braking step (the old count)": (
        "sim/shedding.py",
        "asked = rng.poisson(\n            step, ids[braking], purpose(DECELERATION),"
        " spec.deceleration_per_speed * lost, allowed[braking]\n        )",
        "asked = np.minimum(np.ones(len(lost), dtype=np.int64), allowed[braking])",
    ),
    "drag of a rigid sphere (no deformation)": (
        "sim/drag.py",
        "return np.minimum(1.0 + SHAPE_COEFFICIENT * weber**SHAPE_EXPONENT, DISC_FACTOR)",
        "return 1.0 + 0.0 * weber",
    ),
    "new drops not swept in their first flight": (
        "sim/contacts.py",
        "hits = first_hits(model.solids, start, paths.end[:n] - start, radius[:n], span=(paths.launch[:n], 1.0))",
        "m = paths.launched\n    hits = first_hits(model.solids, start[:m], paths.end[:m] - start[:m], radius[:m],"
        " span=(paths.launch[:m], 1.0))",
    ),
    "one contact round per step": ("sim/contacts.py", "MAX_ROUNDS = 16", "MAX_ROUNDS = 1"),
    "pressed drops bounce": ("sim/pairs.py", "        bounce &= ~pressed\n", "        pass\n"),
    "bounce restitution ignored": (
        "sim/pairs.py",
        "impulse = -(1.0 + restitution) * np.minimum(approach, 0.0)",
        "impulse = -2.0 * np.minimum(approach, 0.0)",
    ),
    "restitution smooth law": ("sim/impacts.py", "* np.cos(angle) ** 2", "* np.cos(angle)"),
    "contacts met with the step's end velocity": (
        "sim/contacts.py",
        "    water.velocity[rows] = start + flown[:, None] * (water.velocity[rows] - start)\n",
        "\n",
    ),
    "no gravity after the last contact": (
        "sim/contacts.py",
        "    _fall_on(model, water, paths, log, np.setdiff1d(moved, stopped), dt)\n",
        "\n",
    ),
    "equal masses keep a row, not an id": (
        "sim/pairs.py",
        "((mass_i == mass_j) & (water.id[ci] < water.id[cj]))",
        "(mass_i == mass_j)",
    ),
    "no pairs after the rounds of pairs, solids only capped there too": (
        "sim/contacts.py",
        "MAX_SOLID_ROUNDS = 256",
        "MAX_SOLID_ROUNDS = 16",
    ),
    "whole puffs on the exact boundary": (
        "sim/shedding.py",
        "return np.floor(share / puff * (1.0 + PUFF_TOLERANCE))",
        "return np.floor(share / puff)",
    ),
    # The splashdown.
    "wave dispersion without capillarity": (
        "sim/waves.py",
        "omega = np.sqrt((g + sigma * k * k / rho) * stiffness)",
        "omega = np.sqrt(g * stiffness)",
    ),
    "wave decay on energy (4 nu k^2)": (
        "sim/waves.py",
        "gamma = 2.0 * spec.viscosity * k * k",
        "gamma = 4.0 * spec.viscosity * k * k",
    ),
    "entries act at the step's end": (
        "sim/waves.py",
        "place = np.clip(moment, 0.0, 1.0) * (MOMENTS - 1)",
        "place = np.ones_like(moment) * (MOMENTS - 1)",
    ),
    "pool takes the ejecta's mass too": (
        "sim/splashdown.py",
        "mass = entries.mass - lost_mass",
        "mass = entries.mass + 0.0 * lost_mass",
    ),
    "Okawa count exponent": (
        "sim/splash.py",
        "COUNT_FACTOR, COUNT_EXPONENT = 7.84e-6, 1.8",
        "COUNT_FACTOR, COUNT_EXPONENT = 7.84e-6, 1.7",
    ),
    "splash on the radius": (
        "sim/splash.py",
        "diameter = 2.0 * entries.radius\n    speed",
        "diameter = entries.radius\n    speed",
    ),
    "rise without the wave analogy": (
        "sim/whitewater.py",
        "return small * large / np.sqrt(small * small + large * large)",
        "return small",
    ),
    "foam half-life as mean life": (
        "sim/whitewater.py",
        "foam.lifetime[at] = -model.foam.half_life / math.log(2.0) * np.log1p(-u)",
        "foam.lifetime[at] = -model.foam.half_life * np.log1p(-u)",
    ),
    "foam walk variance": (
        "sim/whitewater.py",
        "walk = model.foam.spread * math.sqrt(3.0 * dt) * (2.0 * uniform - 1.0)",
        "walk = model.foam.spread * math.sqrt(dt) * (2.0 * uniform - 1.0)",
    ),
    # Speed (issue 26): the compiled integrator and sphere sweep.
    "integrator's series loses its cubic term": (
        "sim/motion.py",
        "            phi2 = 0.5 - z * (1.0 / 6.0 - z / 24.0)",
        "            phi2 = 0.5 - z * (1.0 / 6.0)",
    ),
    "sphere contacts taken at the far side": (
        "sim/solids/sweep.py",
        "        root = (-b - np.sqrt(max(disc, 0.0))) / (a if a > 0 else 1.0)",
        "        root = (-b + np.sqrt(max(disc, 0.0))) / (a if a > 0 else 1.0)",
    ),
    "drops already inside a sphere pass through": (
        "sim/solids/sweep.py",
        "        if not (inside or (a > 0 and b < 0 and disc >= 0 and root <= 1.0)):",
        "        if not (a > 0 and b < 0 and disc >= 0 and root <= 1.0):",
    ),
    "sweep skips the crest": ("sim/solids/pool.py", "np.ceil(4.0 * reach / cell) + 1", "1"),
    # Animation (issue 25): curves and moving solids.
    "moving solids met at rest": (
        "sim/solids/sweep.py",
        "        _moving(solids, start, path, radius, active, tau0, tau1, found)",
        "        pass",
    ),
    "impacts on moving solids answered at rest": (
        "sim/impacts.py",
        "surface = model.solids.surface_velocity(hits.solid, hits.contact, hits.time)",
        "surface = None",
    ),
    "slides on moving solids at rest": (
        "sim/contacts.py",
        "carried = model.solids.surface_velocity(solid, water.position[rows[last]], np.ones(len(last)))",
        "carried = None",
    ),
    "a turn's sense into the solid's frame": (
        "sim/solids/motion.py",
        "return pivot + rotate_rows(points - pivot - shift, self.axis[which], -angle)",
        "return pivot + rotate_rows(points - pivot - shift, self.axis[which], angle)",
    ),
    "rate curve taken at the step's start": (
        "sim/emit.py",
        "return max(rate.integral(begin, end), 0.0)",
        "return max(rate.at(begin) * (end - begin), 0.0)",
    ),
    "launch moments uniform under a rate curve": (
        "sim/emit.py",
        "    return max(rate.at(t), 0.0) if isinstance(rate, Track) else 1.0",
        "    return 1.0",
    ),
    "curved values taken at the step's start": (
        "sim/emit.py",
        "        share = self.share if first.ndim == 1 else self.share[:, None]",
        "        share = 0.0 * (self.share if first.ndim == 1 else self.share[:, None])",
    ),
    "curved nozzles launched together all take the first's values": (
        "sim/emit.py",
        "        return first[self.owner] + share * (last - first)[self.owner]",
        "        return first[0] + share * (last - first)[0]",
    ),
    "a large mesh's grid looks only in each move's last cell": (
        "sim/solids/sweep.py",
        "low_cell[d] = min(max(int(np.floor((box[d] - slack - origin[d]) / size)), 0), cells[d] - 1)",
        "low_cell[d] = min(max(int(np.floor((box[3 + d] + slack - origin[d]) / size)), 0), cells[d] - 1)",
    ),
    "a large mesh's long triangles left out of its grid": (
        "sim/solids/sweep.py",
        "        for t in large:\n            if _boxes_meet(box, low, high, t):",
        "        for t in large[:0]:\n            if _boxes_meet(box, low, high, t):",
    ),
    "the movers' grid looks only in each move's middle cell": (
        "sim/solids/sweep.py",
        "            low[d] = min(max(int((middle[d] - reach - lo[d]) / size), 0), cells[d] - 1)\n"
        "            high[d] = min(max(int((middle[d] + reach - lo[d]) / size), 0), cells[d] - 1)",
        "            low[d] = min(max(int((middle[d] - lo[d]) / size), 0), cells[d] - 1)\n            high[d] = low[d]",
    ),
    "smooth curves as cubic splines": (
        "sim/curves.py",
        "poly: PPoly = PchipInterpolator(times, values, axis=0, extrapolate=False)",
        "poly: PPoly = __import__('scipy.interpolate').interpolate.CubicSpline(times, values, axis=0)",
    ),
    "step curves as linear": (
        "sim/curves.py",
        "poly = PPoly(values[:-1][None], times, extrapolate=False)",
        "poly = PPoly(np.stack([np.diff(values, axis=0) / np.diff(times)[:, None], values[:-1]]), times)",
    ),
    "repeating curves held": ("sim/curves.py", "repeat = curve.ends is Ends.REPEAT", "repeat = False"),
    "mist beside the contacts reads the live water": (
        "sim/stepping.py",
        "        position, velocity = position.copy(), velocity.copy()\n",
        "        pass\n",
    ),
}


def mutate(name: str, folder: Path) -> None:
    path, original, mutated = MUTATIONS[name]
    target = folder / path
    text = target.read_text()
    if text.count(original) != 1:
        raise SystemExit(f"{name}: expected the text once in {path}, found it {text.count(original)} times")
    target.write_text(text.replace(original, mutated))


def fast_suite(mutation: str | None, tests: tuple[str, ...] = ()) -> tuple[subprocess.CompletedProcess, float]:
    """Run ``pytest -m "not slow"`` on a copy of the project with ``mutation`` applied (None: the
    unmodified copy, the control): (pytest's completed process, seconds)."""
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch)
        for part in COPIED:
            source = ROOT / part
            if source.is_dir():
                shutil.copytree(source, folder / part, ignore=shutil.ignore_patterns("__pycache__"))
            else:
                shutil.copy(source, folder / part)
        if mutation is not None:
            mutate(mutation, folder)
        env = dict(os.environ, PYTHONPATH=str(folder))
        began = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-m", "pytest", "-m", "not slow", "-q", "-p", "no:cacheprovider", *tests],
            cwd=folder,
            env=env,
            capture_output=True,
            text=True,
        )
        return done, time.perf_counter() - began


def failures(done: subprocess.CompletedProcess) -> list[str]:
    """The test ids pytest's short summary (``-ra``, on in pyproject.toml) lists as failed or in error."""
    return [line.split()[1] for line in done.stdout.splitlines() if line.startswith(("FAILED ", "ERROR "))]


def control(tests: tuple[str, ...] = ()) -> tuple[str | None, float]:
    """Run the fast suite unmutated: (None if it passes, else one line saying why there is no
    report; seconds)."""
    done, seconds = fast_suite(None, tests)
    if done.returncode == 0:
        return None, seconds
    failed = failures(done)
    named = f"{len(failed)} failed or in error, e.g. {', '.join(failed[:3])}" if failed else done.stdout.strip()[-300:]
    line = (
        f"named_mutations: no report: the unmutated fast suite is red (pytest exit {done.returncode}; {named}), "
        "so every mutation would read 'killed'; make `pytest -m 'not slow'` pass first"
    )
    return line, seconds


def killed(name: str, tests: tuple[str, ...] = ()) -> tuple[bool, float]:
    """(whether the fast tests fail with the mutation, seconds).

    Only pytest's "tests failed" exit code (1) counts as a kill: a mutation that breaks
    collection (exit code 2, a syntax error) is a broken script, not a caught bug.
    """
    done, seconds = fast_suite(name, tests)
    if done.returncode not in (0, 1):
        raise SystemExit(f"{name}: pytest exited with {done.returncode}\n{done.stdout[-2000:]}")
    return done.returncode == 1, seconds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help="mutations to try (default: all)")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument(
        "--tests", nargs="+", default=(), help="run only these test files (a quick look; the report runs them all)"
    )
    args = parser.parse_args()
    tests = tuple(args.tests)
    if args.list:
        print("\n".join(MUTATIONS))
        return 0
    names = args.names or list(MUTATIONS)
    unknown = [name for name in names if name not in MUTATIONS]
    if unknown:
        raise SystemExit(f"unknown mutation {unknown[0]!r}; see --list")
    refusal, seconds = control(tests)
    if refusal is not None:
        print(refusal, file=sys.stderr)
        return 2
    survivors = 0
    print("| mutation | result | s |\n|---|---|---|")
    print(f"| (none: the control) | passed | {seconds:.0f} |", flush=True)
    for name in names:
        caught, seconds = killed(name, tests)
        survivors += not caught
        print(f"| {name} | {'killed' if caught else '**survived**'} | {seconds:.0f} |", flush=True)
    print(f"\n{len(names) - survivors} of {len(names)} killed")
    return 1 if survivors else 0


if __name__ == "__main__":
    raise SystemExit(main())
