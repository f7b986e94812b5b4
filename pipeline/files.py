"""Reading the files a user points falls at, and writing into the folders falls shares with them.

Reading: regular files of bounded size, one-line errors. A FIFO nobody writes to would block a
read forever and a device like ``/dev/zero`` would fill the memory; a JSON file nested
thousands deep exhausts the parser's recursion. Every file the CLI reads (scene files,
manifests, statistics, baselines) comes through here.

Writing: an output folder (a run folder, a sweep's, the baselines) is shared ground: the user,
an earlier run and another falls process may all have put things there. So every file falls
writes comes through here too, and (a symlink is never followed, a non-regular file never
opened):

* a file is either created on the spot, exclusively (:func:`create_new`: ``O_EXCL`` and
  ``O_NOFOLLOW``, so never an existing file, a symlink's target or a FIFO), or replaced
  atomically (:func:`write_atomic`: a temporary of its own beside it, renamed over it);
* what stands where a file or folder goes and is not a regular file (or folder) is refused,
  one line naming it (:func:`refuse_unless_file`, :func:`in_the_way`), never deleted;
* a finished file is renamed to its final name only if nothing is there (:func:`rename_new`);
* a folder has one writer at a time (:func:`locked`).

What an earlier run left and may be removed is decided by the runner, from what that run's
manifest lists (:mod:`pipeline.runner`); nothing here deletes more than one regular file.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import secrets
import stat
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

#: Largest JSON file read (a long run's stats.json holds its per-step series).
MAX_JSON_BYTES = 512 * 1024 * 1024


class FileProblem(ValueError):
    """A file cannot be read; ``str()`` is one line naming it and what is wrong (``problem``)."""

    def __init__(self, path: Path, problem: str):
        self.path, self.problem = path, problem
        super().__init__(f"{path}: {problem}")


def read_regular(path: Path, limit: int) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit`` bytes (a FIFO, device or
    socket is refused before it is opened)."""
    try:
        info = path.stat()
    except FileNotFoundError:
        raise FileProblem(path, "no such file") from None
    except OSError as error:
        raise FileProblem(path, f"cannot read: {error.strerror or error}") from None
    if stat.S_ISDIR(info.st_mode):
        raise FileProblem(path, "is a folder, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise FileProblem(path, "not a regular file (a pipe, device or socket)")
    if info.st_size > limit:
        raise FileProblem(path, f"{info.st_size} bytes; at most {limit} are read")
    try:
        with path.open("rb") as stream:
            data = stream.read(limit + 1)
    except OSError as error:
        raise FileProblem(path, f"cannot read: {error.strerror or error}") from None
    if len(data) > limit:  # it grew while being read
        raise FileProblem(path, f"more than {limit} bytes")
    return data


def read_json(path: Path, what: str = "", limit: int = MAX_JSON_BYTES) -> Any:
    """The JSON document in ``path`` (see :func:`read_regular`); damage is a :class:`FileProblem`
    ("damaged ``what``")."""
    data = read_regular(path, limit)
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as error:
        kind = f"damaged {what}" if what else "damaged"
        raise FileProblem(path, f"{kind} ({type(error).__name__}: {error})") from None


# --- writing into a shared folder ---


def kind(path: Path) -> str | None:
    """What is at ``path`` itself, a symlink not followed: None (nothing), ``"file"`` (a regular
    file), ``"folder"``, ``"symlink"`` or ``"special"`` (a pipe, device or socket)."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    if stat.S_ISLNK(mode):
        return "symlink"
    if stat.S_ISREG(mode):
        return "file"
    if stat.S_ISDIR(mode):
        return "folder"
    return "special"


_WHAT = {
    "symlink": "a symbolic link (falls never writes through one)",
    "folder": "a folder",
    "special": "a pipe, device or socket",
    "file": "a file",
}


def in_the_way(found: str, folder: bool = False) -> str:
    """The one-line problem of ``found`` (a :func:`kind`) standing where falls writes a file
    (or a ``folder``), for a :class:`FileProblem`."""
    expected = "folder" if folder else "file"
    what = f"a {found} falls did not write" if found == expected else _WHAT[found]
    return f"is {what}, where falls writes a {expected}; move it or choose another folder"


def refuse_unless_file(path: Path) -> None:
    """Raise :class:`FileProblem` unless ``path`` is missing or a regular file (what
    :func:`write_atomic` may replace)."""
    found = kind(path)
    if found not in (None, "file"):
        raise FileProblem(path, in_the_way(found))


#: Flags of a file falls creates: a new one (never an existing file, nor a symlink's target).
_NEW = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC


def create_new(path: Path, mode: int = 0o666) -> BinaryIO:
    """``path`` as a new, empty regular file open for writing (binary), created now; a
    :class:`FileProblem` if anything is there already (a file, a folder, a symlink, a FIFO),
    an OSError if the folder cannot be written. The permissions are ``mode`` less the umask,
    as for any new file."""
    try:
        handle = os.open(path, _NEW, mode)
    except FileExistsError:
        raise FileProblem(path, in_the_way(kind(path) or "file")) from None
    return os.fdopen(handle, "wb")


def claim(path: Path) -> Path:
    """Create ``path`` empty with :func:`create_new` and return it: the file a library then opens
    by name and writes (it finds a regular file falls made, not what someone put there)."""
    create_new(path).close()
    return path


def unique(folder: Path, prefix: str, suffix: str = "") -> tuple[BinaryIO, Path]:
    """A new file ``folder/<prefix><random><suffix>`` (as :func:`create_new`) and its path: a
    temporary of this writer's own, as :func:`tempfile.mkstemp` makes, but with the umask's
    permissions (mkstemp's are 0600, and a run folder's files are for others to read)."""
    for _ in range(100):
        path = folder / f"{prefix}{secrets.token_hex(6)}{suffix}"
        try:
            return os.fdopen(os.open(path, _NEW, 0o666), "wb"), path
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no unique name found", str(folder / prefix))  # pragma: no cover


def write_atomic(path: Path, data: bytes | str) -> Path:
    """Replace ``path`` with ``data`` atomically: a reader sees the old file or the new one,
    never half of one. Written to a temporary of its own beside it (:func:`unique`), then
    renamed over it; a symlink, folder or FIFO at ``path`` is refused (:class:`FileProblem`),
    not replaced; the temporary never outlives a failure (an OSError, a signal)."""
    refuse_unless_file(path)
    stream, scratch = unique(path.parent, f".{path.name}.", ".tmp")
    try:
        with stream:
            stream.write(data.encode("utf-8") if isinstance(data, str) else data)
        os.replace(scratch, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(scratch)
        raise
    return path


def rename_new(source: Path, target: Path) -> Path:
    """Rename ``source`` to ``target``, which must not exist (a :class:`FileProblem` names what
    is there: nothing is replaced). Returns ``target``."""
    found = kind(target)
    if found is not None:
        raise FileProblem(target, in_the_way(found, folder=kind(source) == "folder"))
    os.rename(source, target)
    return target


def remove_file(path: Path) -> bool:
    """Remove ``path`` if it is a regular file (a symlink, folder or FIFO is left alone); True
    if one was removed. Only the name goes: a hard link elsewhere keeps its data."""
    if kind(path) != "file":
        return False
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)
    return True


def own_entries(folder: Path, own: re.Pattern[str]) -> tuple[list[Path], list[str]]:
    """The entries of ``folder`` split into (regular files whose names ``own`` matches: what
    falls wrote there, sorted names of everything else: what it did not)."""
    mine, others = [], []
    for entry in os.scandir(folder):
        if own.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
            mine.append(Path(entry.path))
        else:
            others.append(entry.name)
    return mine, sorted(others)


def holds_others(folder: Path, others: list[str]) -> FileProblem:
    """The problem of a ``folder`` falls would replace that holds ``others``, files falls did not write."""
    shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
    return FileProblem(folder, f"holds files falls did not write ({shown}); move them or choose another folder")


class FolderBusy(FileProblem):
    """Another falls process is writing into the same folder (see :func:`locked`)."""

    def __init__(self, folder: Path):
        super().__init__(folder, "another run is writing into this folder")


#: Where a folder cannot be locked itself (NFS emulates flock with byte-range locks, which need
#: a file open for writing), this hidden file in it is locked instead, and left there.
LOCK_FILE = ".falls.lock"
#: Seconds between two tries while :func:`locked` waits.
LOCK_POLL = 0.05


@contextlib.contextmanager
def locked(folder: Path, wait: float = 0.0) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``folder`` (which must exist) for the ``with`` block:
    every falls writer of a folder (a run, an export, a summary) takes it, so two never
    interleave their files. A writer that finds it taken tries again for up to ``wait`` s, then
    raises :class:`FolderBusy` (one line). The lock is ``flock`` on the folder itself (no lock
    file, nothing a user could swap for a symlink or FIFO); where that cannot be (NFS), on
    :data:`LOCK_FILE`, opened without following a symlink and refused unless a regular file.
    It ends with the process, however the process ends."""
    handle = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        try:
            _lock(handle, folder, wait)
        except OSError as error:
            if error.errno not in (errno.EBADF, errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                raise
            os.close(handle)
            handle = -1
            handle = _lock_file(folder / LOCK_FILE)
            _lock(handle, folder, wait)
        yield
    finally:
        if handle >= 0:
            os.close(handle)


def _lock(handle: int, folder: Path, wait: float) -> None:
    deadline = time.monotonic() + wait
    while True:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if time.monotonic() >= deadline:
                raise FolderBusy(folder) from None
            time.sleep(LOCK_POLL)


def _lock_file(path: Path) -> int:
    """A descriptor of the lock file ``path`` (made if missing), open for writing: never through
    a symlink, never blocking on a FIFO, and only if it is a regular file."""
    try:
        handle = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o666)
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise FileProblem(path, in_the_way("symlink")) from None
        raise
    if not stat.S_ISREG(os.fstat(handle).st_mode):
        os.close(handle)
        raise FileProblem(path, in_the_way(kind(path) or "special"))
    return handle
