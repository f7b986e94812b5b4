"""Regression of event statistics against stored baselines: measuring, storing, comparing.

A baseline (``<dir>/<scene>.json``) holds, for a few seeds, the event statistics of the scene
plus the platform they were measured on (:func:`platform_fingerprint`). :func:`check` measures
scenes (run with the baseline's seeds, statistics only) or reads finished run folders and
compares (:func:`compare`):

* same platform and seed: every statistic must match exactly (the simulation is
  deterministic; masses to 1e-9 relative, which is rounding);
* otherwise: the mean over the measured seeds must lie within a tolerance band around the
  baseline mean: max(``sigmas`` x standard error, ``relative`` x |mean|, ``absolute``).

:func:`record` makes baselines. The command line (``falls baseline``, ``falls check``) only
parses options, calls these and prints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy

from pipeline import batch, files, scenes, sweep
from pipeline.defaults import MAX_SEEDS
from pipeline.manifest import Manifest

FINALS = ("water_count", "mist_count")
LEDGER = ("water", "mist", "removed", "emitted")


def platform_fingerprint() -> dict[str, str]:
    """What must be equal for same-seed runs to be bit-identical: the machine type, system,
    Python, numpy and scipy; the SIMD code paths numpy takes on this CPU (:func:`numpy_simd`);
    numba and the CPU it compiles the kernels for (:func:`numba_target`). Two CPUs of one
    architecture differ in the last bits of sums, sorts and transcendental functions when
    their vector units differ (AVX2 against AVX-512), so a baseline made on one is compared with
    the other by the band."""
    return {
        "machine": platform.machine(),
        "system": platform.system(),
        "python": ".".join(platform.python_version_tuple()[:2]),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        **numpy_simd(),
        **numba_target(),
    }


def numpy_simd() -> dict[str, str]:
    """numpy's SIMD code paths in this process: ``numpy_baseline``, the instruction sets it
    was built to require, and ``numpy_dispatch``, the optimised targets it chose at import
    for this CPU (less of them where ``NPY_DISABLE_CPU_FEATURES`` turned some off)."""
    try:
        from numpy._core import _multiarray_umath as umath  # type: ignore[attr-defined]  # private, not in the stubs
    except ImportError:  # numpy 1.x
        from numpy.core import _multiarray_umath as umath
    available = umath.__cpu_features__
    return {
        "numpy_baseline": " ".join(umath.__cpu_baseline__),
        "numpy_dispatch": " ".join(target for target in umath.__cpu_dispatch__ if available.get(target)),
    }


def numba_target() -> dict[str, str]:
    """numba's version and the CPU it compiles for: the host's name and the LLVM features it
    enables (or what ``NUMBA_CPU_NAME`` / ``NUMBA_CPU_FEATURES`` ask for instead)."""
    import llvmlite.binding as llvm
    import numba
    from numba.core import config
    from numba.core.codegen import get_host_cpu_features

    # numba.core.config sets its options as module globals at run time (from the environment).
    cpu_features = config.CPU_FEATURES  # type: ignore[attr-defined]
    features = cpu_features if cpu_features is not None else get_host_cpu_features()
    return {
        "numba": numba.__version__,
        "numba_cpu": config.CPU_NAME or llvm.get_host_cpu_name(),  # type: ignore[attr-defined]
        "numba_cpu_features": " ".join(sorted(f[1:] for f in features.split(",") if f.startswith("+"))),
    }


def measurements(stats: dict) -> dict[str, float]:
    """The compared statistics of one run, from its ``stats.json`` content: every count it
    totals (whatever the mechanisms declared; their rates are count / simulated time, so they
    move together), four rates, the final populations and the mass ledger."""
    values: dict[str, float] = dict(stats["totals"])
    values |= {f"rate_{name}": stats["rates"][name] for name in ("impacts", "splits", "coalescences", "bounces")}
    values |= {f"final_{name}": stats["final"][name] for name in FINALS}
    values |= {f"mass_{name}": stats["mass_ledger"][name] for name in LEDGER}
    return values


def make_baseline(
    scene: str, scene_sha256: str, runs: dict[int, dict], duration: float, overrides: tuple[str, ...] = ()
) -> dict:
    """A baseline document from ``runs`` (seed -> measurements) of the scene run with ``overrides``."""
    names = list(next(iter(runs.values())))
    table = np.array([[runs[seed][name] for name in names] for seed in runs], dtype=float)
    return {
        "scene": scene,
        "scene_sha256": scene_sha256,
        "duration": duration,
        "overrides": list(overrides),
        "platform": platform_fingerprint(),
        "seeds": [int(seed) for seed in runs],
        "runs": {str(seed): values for seed, values in runs.items()},
        "aggregate": {
            name: {"mean": float(table[:, k].mean()), "std": float(table[:, k].std(ddof=1)) if len(runs) > 1 else 0.0}
            for k, name in enumerate(names)
        },
    }


def mismatch(baseline: dict, scene_sha256: str, duration: float, overrides: tuple[str, ...]) -> str | None:
    """Why runs of a scene (its hash, simulated ``duration`` s, ``overrides``) cannot be
    compared with ``baseline``, or None if they can."""
    if baseline.get("scene_sha256") != scene_sha256:
        return "the scene file changed since its baseline (sha256 differs); run falls baseline again"
    if not math.isclose(float(baseline.get("duration", duration)), duration, rel_tol=1e-9):
        return f"the baseline covers {baseline['duration']:g} s, these runs {duration:g} s"
    recorded = tuple(baseline.get("overrides", ()))
    if recorded != tuple(overrides):
        return f"the baseline was made with overrides [{' '.join(recorded)}], these runs with [{' '.join(overrides)}]"
    return None


def junit_report(differences: list[Difference], name: str = "falls check") -> str:
    """The comparisons as JUnit XML: one test case per scene and statistic (and seed), a
    failure for each regression; what CI systems show as test results."""
    from xml.etree import ElementTree as ET

    suite = ET.Element("testsuite", name=name, tests=str(len(differences)))
    suite.set("failures", str(sum(d.failed for d in differences)))
    for d in differences:
        case = ET.SubElement(suite, "testcase", classname=f"falls.{d.scene}", name=f"{d.statistic}[{d.mode} {d.seed}]")
        if d.failed:
            failure = ET.SubElement(case, "failure", message=f"{d.statistic}: {d.baseline:.6g} -> {d.measured:.6g}")
            failure.text = f"change {d.change:+.6g}, allowed {d.allowed:.3g} ({d.mode}, seed {d.seed})"
    root = ET.Element("testsuites")
    root.append(suite)
    return ET.tostring(root, encoding="unicode", xml_declaration=True) + "\n"


def json_report(differences: list[Difference]) -> str:
    """The comparisons as JSON: a list of {scene, statistic, mode, seed, baseline, measured,
    change, allowed, failed}, and the regression count."""
    rows = [{**dataclasses.asdict(d), "change": d.change} for d in differences]
    return json.dumps({"regressions": sum(d.failed for d in differences), "comparisons": rows}, indent=2)


class BaselineError(ValueError):
    """A baseline file cannot be used; ``str()`` names the file and what is wrong."""


#: Keys every baseline document has.
BASELINE_KEYS = ("scene", "scene_sha256", "duration", "platform", "seeds", "runs", "aggregate")
#: Largest baseline file read: one of MAX_SEEDS seeds' statistics takes about 2 MB.
MAX_BASELINE_BYTES = 64 * 1024 * 1024


def load_baseline(folder: Path, scene: str) -> dict | None:
    """The baseline of ``scene`` in ``folder``, None if there is none; raises
    :class:`BaselineError` for a file that is damaged (truncated, empty, binary, not an object,
    or missing keys)."""
    path = folder / f"{scene}.json"
    if not path.exists() and not path.is_symlink():
        return None
    try:
        document = files.read_json(path, "baseline", MAX_BASELINE_BYTES)
    except files.FileProblem as error:
        raise BaselineError(str(error)) from None
    if not isinstance(document, dict):
        raise BaselineError(f"{path}: damaged baseline (a {type(document).__name__}, not an object)")
    missing = [key for key in BASELINE_KEYS if key not in document]
    if missing:
        raise BaselineError(f"{path}: damaged baseline (no {', '.join(missing)}); run falls baseline again")
    if not isinstance(document["runs"], dict) or not isinstance(document["seeds"], list):
        raise BaselineError(f"{path}: damaged baseline (runs must be an object, seeds a list)")
    seeds = document["seeds"]
    if len(seeds) > MAX_SEEDS:  # each is a run of the scene: refused before any is prepared
        raise BaselineError(f"{path}: seeds: {len(seeds):,} seeds; a baseline holds at most {MAX_SEEDS:,}")
    if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**64 for s in seeds):
        raise BaselineError(f"{path}: damaged baseline (seeds must be a non-empty list of integers >= 0)")
    duration = document["duration"]
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not 0 < duration < 1e9:
        raise BaselineError(f"{path}: damaged baseline (duration must be a positive number of seconds)")
    if not isinstance(document["scene_sha256"], str) or document["scene"] != scene:
        raise BaselineError(f"{path}: damaged baseline (it is not the baseline of {scene!r})")
    return document


def write_baseline(folder: Path, baseline: dict) -> Path:
    """Write ``baseline`` as ``folder/<scene>.json``, atomically (:func:`pipeline.files.write_atomic`:
    never through a symlink, nor over a folder or FIFO); :class:`BaselineError` if the folder or
    the file cannot be written (one line)."""
    path = folder / f"{baseline['scene']}.json"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        files.write_atomic(path, json.dumps(baseline, indent=2, sort_keys=False) + "\n")
    except files.FileProblem as error:
        raise BaselineError(f"{path}: cannot write the baseline there: {error.problem}") from None
    except OSError as error:
        raise BaselineError(f"{path}: cannot write the baseline there: {error.strerror or error}") from None
    return path


@dataclass(frozen=True)
class Difference:
    """One compared statistic: ``mode`` exact (same seed and platform) or band (mean over seeds)."""

    scene: str
    statistic: str
    mode: str
    seed: str
    baseline: float
    measured: float
    allowed: float
    failed: bool

    @property
    def change(self) -> float:
        return self.measured - self.baseline

    @property
    def relative(self) -> float:
        return self.change / abs(self.baseline) if self.baseline else (math.inf if self.change else 0.0)


def same_platform(recorded: dict) -> bool:
    """Whether the platform ``recorded`` in a baseline is this one in every key that decides
    the bits (:func:`platform_fingerprint`); a baseline missing any of them is another
    platform's, compared by the band."""
    return recorded == platform_fingerprint()


def compare(
    baseline: dict,
    measured: dict[int, dict],
    *,
    sigmas: float = 4.0,
    relative: float = 0.05,
    absolute: float = 3.0,
) -> list[Difference]:
    """Differences of ``measured`` (seed -> measurements) from ``baseline``: exact where the
    platform and seed match, else the band test on the mean over seeds."""
    return _compare(baseline, measured, same_platform(baseline["platform"]), sigmas, relative, absolute)


def _compare(
    baseline: dict, measured: dict[int, dict], same_platform: bool, sigmas: float, relative: float, absolute: float
) -> list[Difference]:
    scene = baseline["scene"]
    out: list[Difference] = []
    exact_seeds = [seed for seed in measured if same_platform and str(seed) in baseline["runs"]]
    for seed in exact_seeds:
        reference = baseline["runs"][str(seed)]
        for name, value in measured[seed].items():
            expected = reference.get(name)
            if expected is None:
                continue
            tolerance = 1e-9 * abs(expected) if name.startswith(("mass_", "rate_")) else 0.0
            out.append(
                Difference(
                    scene, name, "exact", str(seed), expected, value, tolerance, abs(value - expected) > tolerance
                )
            )
    banded = [seed for seed in measured if seed not in exact_seeds]
    if banded:
        names = measured[banded[0]].keys()
        for name in names:
            if name not in baseline["aggregate"]:
                continue
            mean, std = baseline["aggregate"][name]["mean"], baseline["aggregate"][name]["std"]
            now = float(np.mean([measured[seed][name] for seed in banded]))
            n_base, n_now = len(baseline["seeds"]), len(banded)
            error = std * math.sqrt(1 / n_base + 1 / n_now)
            floor = (
                0.0
                if name.startswith("mass_") and abs(mean) < 1e-30
                else (absolute if not name.startswith(("mass_", "rate_")) else 0.0)
            )
            allowed = max(sigmas * error, relative * abs(mean), floor)
            out.append(
                Difference(
                    scene, name, "band", ",".join(map(str, banded)), mean, now, allowed, abs(now - mean) > allowed
                )
            )
    return out


# --- measuring ---------------------------------------------------------------------------------


class CheckError(ValueError):
    """A check or a baseline cannot go on; ``str()`` is one line naming the file or scene,
    ``code`` the command's exit code (2: bad input; 1: a run failed)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


#: What a set of runs of a scene was: (scene sha256, simulated duration s, overrides).
Identity = tuple[str, float, tuple[str, ...]]
#: Runs members of a check (:class:`pipeline.batch.Member`) and returns their summary rows in
#: order; the command line passes one that shows progress.
RunMembers = Callable[[list[batch.Member]], list[dict]]


def measure(
    paths: list[Path],
    overrides: list[str] | None,
    seeds_of: Callable[[scenes.RunSpec], list[int]],
    run_members: RunMembers,
) -> dict[str, tuple[scenes.RunSpec | None, dict, Identity]]:
    """scene name -> (run spec or None, {seed: measurements}, identity), running scene files
    (with ``seeds_of`` their spec, stats only, in a temporary folder) and reading run folders
    (their stats.json). Raises :class:`CheckError`, :class:`~pipeline.manifest.ManifestError`
    or :class:`~pipeline.scenes.SceneError`."""
    with tempfile.TemporaryDirectory(prefix="falls-check-") as folder:
        return _measure(paths, overrides, seeds_of, run_members, Path(folder))


def _measure(paths, overrides, seeds_of, run_members: RunMembers, scratch: Path) -> dict:
    results: dict[str, tuple[scenes.RunSpec | None, dict, Identity]] = {}
    members, specs = [], {}
    for path in paths:
        if path.is_dir() and (path / "manifest.json").exists():
            manifest = Manifest.of_run(path)
            stats_path = path / "stats.json"
            if manifest.status != "completed":
                raise CheckError(f"{path}: run is {manifest.status}, not completed")
            if not stats_path.exists():
                raise CheckError(f"{path}: damaged run folder (completed, but no stats.json)")
            try:
                measured = measurements(files.read_json(stats_path))
            except files.FileProblem as error:
                raise CheckError(str(error)) from None
            except (ValueError, KeyError, TypeError) as error:
                raise CheckError(f"{stats_path}: damaged ({type(error).__name__}: {error})") from None
            identity = (manifest.scene_sha256, float(manifest.steps) * float(manifest.dt), manifest.overrides)
            entry = results.setdefault(manifest.scene, (None, {}, identity))
            if entry[2] != identity:
                raise CheckError(f"{path}: runs of {manifest.scene!r} differ in scene, duration or overrides")
            entry[1][int(manifest.seed)] = measured
            continue
        for scene_path in scenes.find_scenes([path]):
            spec = scenes.load(scene_path, tuple(overrides or ()))
            specs[spec.scene.name] = spec
            for seed in seeds_of(spec):
                label = f"{spec.scene.name}_seed{seed}"
                members.append(batch.Member.of(label, scene_path, scratch / label, tuple(overrides or ()), seed, ()))
    for member, row in zip(members, run_members(members) if members else []):
        if row["status"] != "completed":
            raise CheckError(f"{member.scene}: run {row['status']}: {row['error']}", 1)
        stats = json.loads((Path(member.out_dir) / "stats.json").read_text())
        name = row["scene"]
        spec = specs[name]
        identity = (spec.source_hash, spec.scene.step_count * spec.scene.dt, tuple(overrides or ()))
        assert member.seed is not None  # every member above has its seed
        results.setdefault(name, (spec, {}, identity))[1][int(member.seed)] = measurements(stats)
    return results


def record(
    paths: list[Path], folder: Path, seeds: int, overrides: list[str] | None, run_members: RunMembers
) -> Iterator[tuple[Path, int]]:
    """Make and write the baselines of the scenes in ``paths`` into ``folder``: each run with
    ``seeds`` seeds (its own, then spawned ones) and ``overrides``; yields (file written,
    seeds) as each is written. Raises :class:`CheckError` and :class:`BaselineError`."""
    if not 1 <= seeds <= MAX_SEEDS:
        raise CheckError(f"--seeds {seeds}: a baseline holds 1 to {MAX_SEEDS:,} seeds")

    def seeds_of(spec: scenes.RunSpec) -> list[int]:
        base = spec.scene.seed
        return [base, *sweep.member_seeds(base, seeds - 1)] if seeds > 1 else [base]

    for name, (spec, runs, _) in measure(paths, overrides, seeds_of, run_members).items():
        if spec is None:
            raise CheckError(f"{name}: baselines are made from scene files, not run folders")
        duration = spec.scene.step_count * spec.scene.dt
        document = make_baseline(name, spec.source_hash, runs, duration, tuple(overrides or ()))
        yield write_baseline(folder, document), len(runs)


def check(
    paths: list[Path], folder: Path, overrides: list[str] | None, run_members: RunMembers, *, force: bool = False
) -> tuple[list[Difference], int]:
    """Compare the scenes and run folders in ``paths`` with their baselines in ``folder``:
    (every comparison, the number of scenes). Runs whose scene, duration or overrides differ
    from their baseline's are refused (:class:`CheckError`) unless ``force``."""
    documents: dict[str, dict] = {}

    def required(name: str, what: str) -> dict:
        document = documents.get(name) or load_baseline(folder, name)
        if document is None:
            raise CheckError(f"{folder / (name + '.json')}: no baseline for {what}{name!r}; run falls baseline")
        documents[name] = document
        return document

    def comparable(name: str, identity: Identity, what: str) -> dict:
        document = required(name, what)
        refused = mismatch(document, *identity)
        if refused and not force:
            where = folder / (name + ".json")
            raise CheckError(f"{where}: cannot compare {name!r}: {refused} (--force compares anyway)")
        return document

    def seeds_of(spec: scenes.RunSpec) -> list[int]:
        # Refused before anything runs: the scene's hash, duration and overrides are known now.
        identity = (spec.source_hash, spec.scene.step_count * spec.scene.dt, tuple(overrides or ()))
        return comparable(spec.scene.name, identity, "")["seeds"]

    measured = measure(paths, overrides, seeds_of, run_members)
    differences = []
    for name, (_, runs, identity) in measured.items():
        differences.extend(compare(comparable(name, identity, "scene "), runs))
    return differences, len(measured)
