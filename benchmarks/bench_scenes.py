"""Time each bundled scene as ``falls run`` runs it, with and without its recordings.

    python benchmarks/bench_scenes.py [SCENE ...] [--threads N] [--duration S] [--profile N]

For every scene: particle-steps per second (water + mist, summed over the steps, over the wall
time of the step loop) with no recorders (statistics only) and with all of them (.rrd, MCAP,
WAV), the recorded bytes, and the bytes per recorded frame. ``--profile N`` prints the N
functions with the most own time of the recorded run (cProfile), to see where a scene's cost
goes: mist, meshes, statistics or the sinks.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import runner, scenes  # noqa: E402
from pipeline.memory import retain_freed_memory  # noqa: E402


def measure(path: Path, threads: int, duration: float | None, profile: int) -> dict:
    overrides = () if duration is None else (f"duration={duration}",)
    spec = scenes.load(path, overrides)
    row = {"scene": spec.scene.name, "steps": spec.scene.step_count}
    with tempfile.TemporaryDirectory() as scratch:
        bare = runner.run(spec, Path(scratch) / "bare", sinks=(), threads=threads)
        row["bare"] = bare.manifest["particle_steps_per_second"]
        row["live"] = (bare.stats["peak"]["water_count"], bare.stats["peak"]["mist_count"])
        profiler = cProfile.Profile() if profile else None
        if profiler:
            profiler.enable()
        full = runner.run(spec, Path(scratch) / "full", threads=threads)
        if profiler:
            profiler.disable()
            text = io.StringIO()
            pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(profile)
            row["profile"] = text.getvalue()
        row["recorded"] = full.manifest["particle_steps_per_second"]
        row["wall"] = (bare.manifest["wall_time"], full.manifest["wall_time"])
        sizes = {name: (full.out_dir / name).stat().st_size for name in ("recording.rrd", "recording.mcap")}
        row["mb"] = sum(sizes.values()) / 1e6
        row["kb_frame"] = sum(sizes.values()) / max(full.manifest["frames_done"], 1) / 1e3
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenes", nargs="*", type=Path, default=sorted((ROOT / "scenes").glob("*.toml")))
    parser.add_argument("--threads", type=int, default=runner.available_cores())
    parser.add_argument("--duration", type=float, default=None, help="s simulated (default: the scene's)")
    parser.add_argument("--profile", type=int, default=0, metavar="N", help="print the N costliest functions")
    args = parser.parse_args()
    retain_freed_memory()
    print(f"threads {args.threads}")
    print("| scene | steps | peak water / mist | M p-steps/s bare | M p-steps/s recorded | wall s bare / recorded "
          "| recorded MB | kB a frame |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for path in args.scenes:
        row = measure(path, args.threads, args.duration, args.profile)
        print(
            f"| {row['scene']} | {row['steps']} | {row['live'][0]:.0f} / {row['live'][1]:.0f} "
            f"| {row['bare'] / 1e6:.2f} | {row['recorded'] / 1e6:.2f} | {row['wall'][0]:.1f} / {row['wall'][1]:.1f} "
            f"| {row['mb']:.1f} | {row['kb_frame']:.0f} |",
            flush=True,
        )
        if "profile" in row:
            print(row["profile"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
