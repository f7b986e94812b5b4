"""Scene files (TOML) -> validated specs, with ``path=value`` overrides.

A scene file holds the simulation (:class:`sim.SceneSpec`) plus two optional tables the
pipeline owns: ``[recording]`` and ``[audio]``.
"""

from __future__ import annotations

import copy
import enum
import hashlib
import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline import files, terrain
from pipeline.defaults import DEFAULT_SINKS, MAX_STEPS, SinkName
from pipeline.memory import total_memory
from sim.curves import integral_of
from sim.spec import RENAMED, SceneSpec, SpecError, Vec3, param, parse


class SceneError(ValueError):
    """A scene file cannot be used; ``str()`` is the one line shown to the user."""

    def __init__(self, source: str, path: str, message: str):
        self.source, self.path, self.message = source, path, message
        where = f"{source}: {path}" if path else source
        super().__init__(f"{where}: {message}")


class Compression(enum.StrEnum):
    """Chunk compression of the MCAP file."""

    LZ4 = "lz4"
    ZSTD = "zstd"
    NONE = "none"


class ArrowSpan(enum.StrEnum):
    """What a water arrow spans: the step's displacement (Howes & Forrest's picture) or the
    path since the previous recorded frame (streaks)."""

    STEP = "step"
    FRAME = "frame"


@dataclass(frozen=True)
class RecordingSpec:
    """What the sinks log. Water is recorded ``fps`` and mist ``mist_fps`` frames per second of
    simulated time (every step when the rate is >= 1 / dt; statistics, events and sound every
    step), optionally only a subset: ids divisible by ``stride``, a fixed random ``fraction`` of ids, those inside
    ``region_min``..``region_max``. Water arrows span ``arrows``; mist puffs are drawn
    ``mist_display_radius`` m wide (the physical puffs are tens of microns); arrows
    ``arrow_radius`` thick (m, or screen points if negative); MCAP chunks are compressed with
    ``mcap_compression``."""

    fps: float = param(60.0, gt=0, doc="water frames per second of simulated time")
    mist_fps: float = param(30.0, gt=0, doc="mist frames per second of simulated time")
    arrows: ArrowSpan = ArrowSpan.STEP
    stride: int = param(1, ge=1, doc="record particles whose id is a multiple of stride")
    fraction: float = param(1.0, gt=0, le=1, doc="record this fixed random fraction of particle ids")
    region_min: Vec3 = (-math.inf, -math.inf, -math.inf)
    region_max: Vec3 = (math.inf, math.inf, math.inf)
    mcap_compression: Compression = Compression.ZSTD
    mist_display_radius: float = param(0.006, gt=0, doc="m")
    arrow_radius: float = param(-1.0, doc="m; negative: screen points, visible at any zoom")


RENAMED[(RecordingSpec, "every")] = (
    "was replaced by fps (recorded frames per second of simulated time; fps >= 1/dt records every step)"
)


@dataclass(frozen=True)
class AudioSpec:
    """Impact sound: a noise burst per impact of ``burst_duration`` s, amplitude ~ impact
    energy^``loudness_exponent`` x ``gain``, band-passed around the drop's Minnaert pitch."""

    sample_rate: int = param(48_000, ge=8_000, le=192_000)
    burst_duration: float = param(0.012, gt=0, le=0.5, doc="s")
    loudness_exponent: float = param(0.5, gt=0, le=2)
    gain: float = param(1.0, gt=0, le=1e6)


@dataclass(frozen=True)
class RunSpec:
    """A loaded scene file: the simulation, recording and audio settings, where it came from."""

    scene: SceneSpec
    recording: RecordingSpec
    audio: AudioSpec
    source: str
    source_text: str
    overrides: tuple[str, ...] = ()
    #: (file as written, SHA-256) of the terrain files the scene reads.
    assets: tuple[tuple[str, str], ...] = ()

    @property
    def source_hash(self) -> str:
        """SHA-256 of the scene text, and of the terrain files it reads, if any."""
        text = self.source_text
        if self.assets:
            text += "".join(f"\0{name}\0{digest}" for name, digest in self.assets)
        return hashlib.sha256(text.encode()).hexdigest()


#: Most parts one key may join: a dotted key or table header (``a.b.c``: 3) or a ``--set``
#: path. Scenes use up to 4 (``emitters.0.drops.radius``); tomllib's work grows with the square
#: of a key's parts (a 40 kB key of 20 000 parts took 77 s and 1.7 GB before it was refused),
#: so a longer key is refused before the text is parsed.
MAX_KEY_PARTS = 32
#: A bare or quoted key part, and a key of more than MAX_KEY_PARTS of them joined by dots; or a
#: string or comment, matched from its start as TOML reads it, so that no dot inside one counts.
_PART = r"""(?:[A-Za-z0-9_-]++|"(?:[^"\\\n]|\\.)*+"|'[^'\n]*+')"""
_TOML_SCAN = re.compile(
    rf"""
      (?P<key>(?<![A-Za-z0-9_-]){_PART}(?:[ \t]*+\.[ \t]*+{_PART}){{{MAX_KEY_PARTS},}}+)
    | "{{3}}(?:[^\\]|\\[\s\S])*?"{{3}}  # a multi-line basic string (its escapes skipped)
    | '{{3}}[\s\S]*?'{{3}}            # a multi-line literal string
    | "(?:[^"\\\n]|\\.)*+"         # a basic string
    | '[^'\n]*+'                   # a literal string
    | \#[^\n]*+                    # a comment
    """,
    re.VERBOSE,
)


def check_nesting(text: str, source: str) -> None:
    """Refuse (:class:`SceneError`) TOML ``text`` holding a key of more than
    :data:`MAX_KEY_PARTS` parts, before tomllib is given it (one pass of a regular expression,
    linear in the text); arrays and inline tables nested too deeply end tomllib's recursion at
    once and are refused where it is called."""
    for found in _TOML_SCAN.finditer(text):
        if found.group("key") is None:
            continue
        key = found.group("key")
        parts = len(re.findall(_PART, key))
        line = text.count("\n", 0, found.start()) + 1
        raise SceneError(
            source,
            key[:24] + "...",
            f"nested too deeply: a key of {parts:,} parts (line {line}); at most {MAX_KEY_PARTS}",
        )


def parse_value(text: str) -> Any:
    """A TOML literal (``12``, ``1.5e-3``, ``true``, ``[0, 0, 1]``, ``"x"``) or a bare string."""
    check_nesting(f"value = {text}", "--set")
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text
    except (RecursionError, MemoryError):
        raise SceneError("--set", text[:40], "the value is nested too deeply") from None


def split_override(item: str) -> tuple[str, str]:
    """``"winds.0.speed=12"`` -> ``("winds.0.speed", "12")``."""
    path, sep, value = item.partition("=")
    if not sep or not path.strip():
        raise SceneError("--set", item, "expected PATH=VALUE, e.g. winds.0.speed=12")
    return path.strip(), value.strip()


def apply_override(data: dict, path: str, value: Any, source: str) -> None:
    """Set ``path`` (dotted, list indices as numbers) in ``data`` to ``value``, in place.

    The parent of the last key must exist; the last key may be new (validation then decides
    whether it is allowed).
    """
    keys = path.split(".")
    if len(keys) > MAX_KEY_PARTS:
        raise SceneError(
            source, path[:24] + "...", f"nested too deeply: a path of {len(keys):,} parts; at most {MAX_KEY_PARTS}"
        )
    node: Any = data
    for depth, key in enumerate(keys[:-1]):
        node = _child(node, key, ".".join(keys[: depth + 1]), source)
    last = keys[-1]
    if isinstance(node, list):
        index = _index(node, last, path, source)
        node[index] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise SceneError(source, path, f"cannot set a field inside {type(node).__name__}")


def _index(node: list, key: str, path: str, source: str) -> int:
    if not key.lstrip("-").isdigit() or not -len(node) <= int(key) < len(node):
        raise SceneError(source, path, f"no item {key!r}: the list has {len(node)} items (0..{len(node) - 1})")
    return int(key)


def _child(node: Any, key: str, path: str, source: str) -> Any:
    if isinstance(node, list):
        return node[_index(node, key, path, source)]
    if isinstance(node, dict):
        if key not in node:
            node[key] = {}
        return node[key]
    raise SceneError(source, path, f"cannot descend into a {type(node).__name__}")


def _parse_table(cls, data: dict, key: str, source: str):
    try:
        return parse(cls, data.pop(key, {}), key)
    except SpecError as error:
        raise SceneError(source, error.path, error.message) from None


def load_text(
    text: str,
    source: str = "<scene>",
    overrides: tuple[str, ...] = (),
    base: Path | None = None,
    limits: Limits | None = None,
) -> RunSpec:
    """Parse and validate scene TOML ``text``; terrain files it names are read relative to the
    folder ``base`` (the working folder if None), and only if decoding them fits in the memory
    of ``limits`` (default :class:`Limits`); raises :class:`SceneError`."""
    check_nesting(text, source)
    try:
        data = tomllib.loads(text)
        raw = copy.deepcopy(data)
    except tomllib.TOMLDecodeError as error:
        raise SceneError(source, "", f"not valid TOML: {error}") from None
    except (RecursionError, MemoryError):
        raise SceneError(source, "", "nested too deeply (arrays, tables or dotted keys) to read") from None
    set_paths = {}
    for item in overrides:
        path, value = split_override(item)
        shown = item if len(item) <= 80 else item[:60] + "..."
        apply_override(raw, path, parse_value(value), f"--set {shown}")
        set_paths[path] = shown
    try:
        try:
            memory = (limits or Limits()).memory_bytes() - PROCESS_BYTES
            assets = terrain.resolve(raw, Path.cwd() if base is None else base, memory)
        except terrain.TerrainError as error:
            raise SceneError(source, error.path, error.message) from None
        recording = _parse_table(RecordingSpec, raw, "recording", source)
        audio = _parse_table(AudioSpec, raw, "audio", source)
        try:
            scene = SceneSpec.from_dict(raw)
        except SpecError as error:
            raise SceneError(source, error.path, error.message) from None
    except SceneError as error:
        # Blame the --set that introduced the bad field, if one did.
        for path, item in set_paths.items():
            if error.path == path or error.path.startswith(path + ".") or path.startswith(error.path + "."):
                raise SceneError(f"--set {item}", error.path, error.message) from None
        raise
    if any(low >= high for low, high in zip(recording.region_min, recording.region_max)):
        raise SceneError(source, "recording.region_max", "must be above region_min in x, y and z")
    return RunSpec(scene, recording, audio, source, text, tuple(overrides), assets)


#: Largest scene file read, bytes (meshes and grids belong in their own files).
MAX_SCENE_BYTES = 4 * 1024 * 1024


def load(path: str | Path, overrides: tuple[str, ...] = (), limits: Limits | None = None) -> RunSpec:
    """Read and validate the scene file at ``path`` (its terrain files within the memory of
    ``limits``, see :func:`load_text`); raises :class:`SceneError`."""
    return load_text(read_text(path), str(path), overrides, base=Path(path).parent, limits=limits)


def read_text(path: str | Path) -> str:
    """The text of the scene file at ``path``: a regular file of at most
    :data:`MAX_SCENE_BYTES` (a FIFO or a device is refused before it is opened); raises
    :class:`SceneError`."""
    path = Path(path)
    try:
        return files.read_regular(path, MAX_SCENE_BYTES).decode("utf-8")
    except files.FileProblem as error:
        raise SceneError(str(path), "", error.problem) from None
    except UnicodeDecodeError as error:
        raise SceneError(str(path), "", f"cannot read: {error}") from None


#: Bytes a live water drop and a live mist puff cost over a step (their arrays, the step's
#: temporaries and the pair list; ~600 B measured by benchmarks/bench_step.py at 100k drops).
WATER_BYTES = 700
MIST_BYTES = 300
#: Bytes a bubble or foam slot costs (arrays as the mist's, fewer temporaries).
WHITEWATER_BYTES = 300
#: Bytes a pool's wave cell costs: its modes' heights and rates, their constants, the cached
#: propagators of the sub-step moments (up to 16 x 4 arrays), the transforms' temporaries.
POOL_CELL_BYTES = 800
#: Bytes the run's process takes before its first particle: the interpreter, numpy, scipy,
#: numba and its compiled kernels, the recorders' libraries (350-390 MB measured at the end of
#: a 5-step fountain run, with the default recorders or only the sound).
PROCESS_BYTES = 450e6
#: Bytes each step costs for the rest of the run: its row of statistics, kept for stats.json
#: (a list of floats, then the table and the JSON text made from it at the end: 3.2 kB
#: measured with 28 statistics, so ~115 B each; 44 are declared now), and its place in the
#: frame schedules.
STEP_BYTES = 5_500
#: Bytes a recorder costs per particle drawn in a frame: the frame's arrays and what the
#: recorder converts and buffers (measured with 100k and 300k drops recorded every step: rerun
#: ~200, mcap ~150, ply ~340, the arrays they share ~50).
DRAWN_BYTES: dict[str, int] = {SinkName.RERUN: 250, SinkName.MCAP: 200, SinkName.USD: 100, SinkName.PLY: 350}
#: Bytes the USD stage holds per particle per frame until it is saved at the end (~57 B measured).
USD_SAMPLE_BYTES = 64
#: Bytes of sound per second per sample of the rate: the stereo mix, its channels and a copy.
SOUND_BYTES = 3 * 8.0


class Need(enum.StrEnum):
    """What a run's memory goes to (:func:`work`), as the refusal names it."""

    PROCESS = "the program"
    PARTICLES = "the particles"
    STEPS = "per-step statistics"
    FRAMES = "drawing the frames"
    STAGE = "the USD stage"
    SOUND = "the sound"
    TERRAIN = "terrain"
    POOLS = "the pools' waves"


@dataclass(frozen=True)
class Limits:
    """The work one run may ask for, checked before it starts (``falls run --max-steps`` and
    ``--max-memory`` raise them): its steps, and its memory at its most (:func:`work`), which
    also bounds the terrain files read before the scene is checked. Default memory: 80 % of the
    RAM."""

    steps: int = MAX_STEPS
    memory: float = 0.0

    def memory_bytes(self) -> float:
        return self.memory or 0.8 * total_memory()


def frames_at_most(steps: int, dt: float, fps: float) -> int:
    """The most frames :func:`pipeline.frames.frame_steps` can choose among ``steps`` steps at
    ``fps`` (a frame per frame time reached, plus the first and the last), without building
    the schedule."""
    return min(steps, math.floor(steps * dt * fps * (1 + 1e-12)) + 2)


def pool_cells(pool) -> int:
    """Wave cells of a pool spec's grid."""
    from sim import waves

    low, high, _ = waves.region(pool)
    ny, nx = waves.grid_shape((float(high[0] - low[0]), float(high[1] - low[1])), pool.cell)
    return ny * nx


def work(run_spec: RunSpec, sinks: Sequence[str] = DEFAULT_SINKS) -> dict[str, Any]:
    """What ``run_spec`` asks for, recorded by ``sinks`` (stats.json always): ``steps``;
    ``water``, the most live drops (its capacity, or all its emitters launch over the run if
    fewer); ``mist``, the most live puffs (the mist capacity); ``memory`` in bytes at most, and
    ``needs``, that memory by :class:`Need`: the program, the live particles, each step's
    statistics, the recorders' frames (the particles drawn in one), the USD stage (every frame,
    until it is saved), the impact sound (kept whole) and the terrain. Computed from the spec
    alone: nothing sized by the steps or frames is built."""
    spec, recording = run_spec.scene, run_spec.recording
    launched = sum(integral_of(e.rate, e.start, min(e.stop, spec.duration)) for e in spec.emitters)
    water = min(float(spec.max_particles), launched + 1.0)
    mist = float(spec.mist_capacity) if spec.mist.enabled else 0.0
    steps = spec.step_count
    shown = recording.fraction / recording.stride
    drawn = sum(DRAWN_BYTES.get(name, 0) for name in sinks)
    stage = 0.0
    if SinkName.USD in sinks:
        samples = frames_at_most(steps, spec.dt, recording.fps) * water
        samples += frames_at_most(steps, spec.dt, recording.mist_fps) * mist
        stage = USD_SAMPLE_BYTES * samples * shown
    needs = {
        Need.PROCESS: PROCESS_BYTES,
        Need.PARTICLES: water * WATER_BYTES + mist * MIST_BYTES,
        Need.STEPS: float(steps) * STEP_BYTES,
        Need.FRAMES: drawn * (water + mist) * shown,
        Need.STAGE: stage,
        Need.SOUND: SOUND_BYTES * spec.duration * run_spec.audio.sample_rate if SinkName.AUDIO in sinks else 0.0,
        Need.TERRAIN: sum(terrain.resident_bytes(solid) for solid in spec.solids),
        Need.POOLS: sum(pool_cells(pool) for _, pool in spec.pools) * POOL_CELL_BYTES
        + (spec.bubble_capacity + spec.foam_capacity) * WHITEWATER_BYTES,
    }
    return {"steps": steps, "water": water, "mist": mist, "memory": sum(needs.values()), "needs": needs}


def check_work(run_spec: RunSpec, limits: Limits = Limits(), sinks: Sequence[str] = DEFAULT_SINKS) -> None:
    """Refuse (:class:`SceneError`) a run that asks for more steps or memory than ``limits``,
    recorded by ``sinks``: one line naming the field behind the largest need."""
    asked, source = work(run_spec, sinks), run_spec.source
    if asked["steps"] > limits.steps:
        raise SceneError(
            source,
            "dt",
            f"the run asks for {asked['steps']:,} steps (duration / dt); at most {limits.steps:,} "
            "(raise the limit with --max-steps)",
        )
    if asked["memory"] > limits.memory_bytes():
        needs: dict[Need, float] = asked["needs"]
        solids = run_spec.scene.solids
        largest = max((need for need in needs if need is not Need.PROCESS), key=needs.__getitem__)
        capacity = (
            "mist.max_particles" if asked["mist"] * MIST_BYTES > asked["water"] * WATER_BYTES else "max_particles"
        )
        field = {
            Need.PARTICLES: capacity,
            Need.STEPS: "dt",
            Need.FRAMES: capacity,
            Need.STAGE: "recording.fps",
            Need.SOUND: "duration",
            Need.POOLS: f"solids.{max(run_spec.scene.pools, key=lambda p: pool_cells(p[1]))[0]}.cell"
            if run_spec.scene.pools
            else "bubbles.max_particles",
        }.get(largest) or f"solids.{max(range(len(solids)), key=lambda k: terrain.resident_bytes(solids[k]))}"
        counts = {
            Need.PARTICLES: f" ({asked['water']:,.0f} drops, {asked['mist']:,.0f} mist puffs)",
            Need.STEPS: f" ({asked['steps']:,} steps)",
        }
        parts = ", ".join(
            f"{need.value}{counts.get(need, '')} {needs[need] / 1e9:,.2f} GB"
            for need in sorted(needs, key=needs.__getitem__, reverse=True)[:3]
            if needs[need] >= 0.01e9
        )
        raise SceneError(
            source,
            field,
            f"the run may need {asked['memory'] / 1e9:,.1f} GB ({parts}); at most {limits.memory_bytes() / 1e9:.1f} "
            "GB (raise the limit with --max-memory)",
        )


def find_scenes(paths: list[Path]) -> list[Path]:
    """Scene files named by ``paths``: files as given, folders expanded to their ``*.toml``."""
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            found.extend(sorted(path.glob("*.toml")))
        else:
            found.append(path)
    return found
