"""A run folder's ``manifest.json``: what ran, with what, and how it went; written and read here.

The runner writes it as a run starts (``"status": "running"``, so a run killed outright never
looks finished) and again as it ends; ``falls info``, ``falls export``, ``falls check`` of run
folders and resumed sweeps read it. A manifest is a file a user can edit or damage: reading
checks every field it holds and raises :class:`ManifestError`, one line naming the file and the
field (``.../manifest.json: damaged (seed must be an integer >= 0, got 'x')``). Keys it does
not know are left alone (a later falls may write more); keys it knows but does not find take
their defaults, so the runs of earlier versions stay readable.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import files

#: The file's name in a run folder.
NAME = "manifest.json"


class RunStatus(enum.StrEnum):
    """Where a run is: writing (or killed outright while it was), or how it ended."""

    RUNNING = "running"
    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    FAILED = "failed"


class ManifestError(ValueError):
    """A run folder's manifest cannot be used; ``str()`` is one line naming the file and what
    is wrong with it."""


@dataclass(frozen=True, kw_only=True)
class Manifest:
    """The contents of ``manifest.json`` (its keys are these fields' names). The first group
    is known when the run starts; the second (None until then) when it ends. SI units: ``dt``,
    ``duration``, ``simulated_time`` and ``wall_time`` in s."""

    status: RunStatus
    scene: str
    description: str = ""
    scene_file: str
    scene_sha256: str
    seed: int
    overrides: tuple[str, ...] = ()
    run_id: str = ""
    recording_id: str = ""
    steps: int = 0
    dt: float = 0.0
    duration: float = 0.0
    sinks: tuple[str, ...] = ()
    recording_fps: float | None = None
    recording_mist_fps: float | None = None
    frames: int | None = None
    mist_frames: int | None = None
    recording_bytes_at_most: float | None = None
    threads: int | None = None
    versions: dict[str, str] = field(default_factory=dict)
    command: tuple[str, ...] = ()
    started: str | None = None
    # --- how it went ---
    traceback: str | None = None
    error: str | None = None
    steps_done: int | None = None
    frames_done: int | None = None
    simulated_time: float | None = None
    wall_time: float | None = None
    particle_steps_per_second: float | None = None
    finished: str | None = None
    signal: str | None = None
    #: final file name -> its name in the folder (as written: ``stats.json``, or ``stats.json.partial``);
    #: while the run goes, the files it is writing: what a later run into the folder may remove
    files: dict[str, str] | None = None
    #: event totals of the run (as in stats.json)
    totals: dict[str, float] | None = None
    #: while the run goes, its space reserve's name in the folder (see :data:`pipeline.runner.RESERVE`)
    reserve: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "status", RunStatus(self.status))
        for name in ("overrides", "sinks", "command"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

    # --- writing ---

    def to_json(self) -> dict[str, Any]:
        """The JSON object written: every field set (None fields are left out, except
        ``error`` and ``signal`` of a finished run, which say "none" as null)."""
        document: dict[str, Any] = {}
        for item in dataclasses.fields(self):
            value = getattr(self, item.name)
            if value is None and not (item.name in ("error", "signal") and self.finished is not None):
                continue
            document[item.name] = list(value) if isinstance(value, tuple) else value
        document["status"] = self.status.value
        return document

    def write(self, path: Path) -> None:
        """Replace ``path`` with this manifest atomically: a reader never sees half a file (see
        :func:`pipeline.files.write_atomic`: a temporary of its own, created exclusively with
        the umask's permissions, renamed over it; a symlink, folder or FIFO at ``path`` is a
        :class:`~pipeline.files.FileProblem`)."""
        files.write_atomic(path, json.dumps(self.to_json(), indent=2, default=str))

    # --- reading ---

    @classmethod
    def read(cls, path: Path) -> Manifest:
        """The manifest in the file ``path``; :class:`ManifestError` if there is none (the
        folder is not a run folder) or it is damaged: not a regular file, not JSON, not an
        object, a required key missing or a field of the wrong type."""
        if not path.exists() and not path.is_symlink():
            raise ManifestError(f"{path.parent}: not a run folder (no {path.name})")
        try:
            document = files.read_json(path)
        except files.FileProblem as error:
            raise ManifestError(str(error)) from None
        return cls.from_json(document, path)

    @classmethod
    def of_run(cls, folder: Path) -> Manifest:
        """The manifest of the run folder ``folder`` (see :meth:`read`)."""
        return cls.read(folder / NAME)

    @classmethod
    def from_json(cls, document: Any, path: Path | str = NAME) -> Manifest:
        """The manifest in the JSON ``document`` read from ``path`` (named in errors)."""
        if not isinstance(document, dict):
            raise ManifestError(f"{path}: damaged (a {type(document).__name__}, not an object)")
        missing = [key for key in REQUIRED if key not in document]
        if missing:
            raise ManifestError(f"{path}: damaged (no {', '.join(missing)})")
        known: dict[str, Any] = {}  # each value checked against its field's type just below
        for name, (kind, test) in FIELDS.items():
            if name not in document:
                continue
            value = document[name]
            if not ((value is None and name in NULLABLE) or test(value)):
                raise ManifestError(f"{path}: damaged ({name} must be {kind}, got {value!r:.60})")
            known[name] = dict(value) if isinstance(value, dict) else value
        return cls(**known)

    # --- read access by JSON key, as a dict (what a RunResult's callers have always used) ---

    def __getitem__(self, key: str) -> Any:
        return self.to_json()[key]

    def __contains__(self, key: object) -> bool:
        return key in self.to_json()

    def get(self, key: str, default: Any = None) -> Any:
        return self.to_json().get(key, default)


#: Keys every manifest has, written or read.
REQUIRED = ("scene", "scene_file", "scene_sha256", "seed", "status")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _text(value) -> bool:
    return isinstance(value, str)


def _texts(value) -> bool:
    return isinstance(value, list) and all(isinstance(item, str) for item in value)


def _scene_name(value) -> bool:
    from sim.spec import SCENE_NAME  # the scenes' own rule (it names folders)

    return isinstance(value, str) and SCENE_NAME.fullmatch(value) is not None


def _file_names(value) -> bool:
    """An object of file names in the run folder itself (no folder parts: nothing elsewhere)."""
    return isinstance(value, dict) and all(
        isinstance(key, str) and isinstance(name, str) and name not in ("", ".", "..") and "/" not in name
        for key, name in value.items()
    )


def _text_map(value) -> bool:
    return isinstance(value, dict) and all(isinstance(item, str) for item in value.values())


def _number_map(value) -> bool:
    return isinstance(value, dict) and all(_number(item) for item in value.values())


#: What each field read must be: (what to call it in an error, test); every field is here.
FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "scene": ("a scene name", _scene_name),
    "scene_file": ("a string", _text),
    "scene_sha256": ("a string", _text),
    "seed": ("an integer >= 0", lambda v: _count(v) and v < 2**64),
    "status": (f"one of {', '.join(RunStatus)}", lambda v: v in set(RunStatus)),
    "description": ("a string", _text),
    "overrides": ("a list of strings", _texts),
    "run_id": ("a string", _text),
    "recording_id": ("a string", _text),
    "steps": ("a number", _number),
    "dt": ("a number", _number),
    "duration": ("a number", _number),
    "sinks": ("a list of strings", _texts),
    "recording_fps": ("a number", _number),
    "recording_mist_fps": ("a number", _number),
    "frames": ("a number", _number),
    "mist_frames": ("a number", _number),
    "recording_bytes_at_most": ("a number", _number),
    "threads": ("a number", _number),
    "versions": ("an object of strings", _text_map),
    "command": ("a list of strings", _texts),
    "started": ("a string", _text),
    "traceback": ("a string", _text),
    "error": ("a string", _text),
    "steps_done": ("a number", _number),
    "frames_done": ("a number", _number),
    "simulated_time": ("a number", _number),
    "wall_time": ("a number", _number),
    "particle_steps_per_second": ("a number", _number),
    "finished": ("a string", _text),
    "signal": ("a string", _text),
    "files": ("an object of file names in the run folder", _file_names),
    "totals": ("an object of numbers", _number_map),
    "reserve": ("a file name in the run folder", lambda v: _file_names({"": v})),
}
#: Fields that may be null (those None until the run ends, and the like).
NULLABLE = frozenset(item.name for item in dataclasses.fields(Manifest) if item.default is None)
