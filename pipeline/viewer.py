"""The Rerun viewer (0.41) as falls starts it: a native window or the web viewer, showing a
recording on disk (``falls view``, ``falls preview``) or a run as it goes (``falls run
--spawn``, ``--connect``, ``--serve``).

Where the web viewer and its gRPC server listen is decided in one place, :class:`WebServe`:
on the loopback address unless the user asks for another (``--bind``), for both commands.
Viewers and web servers run as Rerun's own CLI: the binary the SDK ships, started directly
(no Python, and no SDK import, between it and falls). A viewer opened on a file runs in a
process group of its own, ended as a group whichever way the command ends; the page a live
run serves stays in the run's group, so that whatever signals the run's group reaches it too,
and the run ends it as it closes. Nothing here imports rerun-sdk at module level (the command
line imports this module to parse its options; :meth:`Live.start` imports the SDK when a run
starts streaming).
"""

from __future__ import annotations

import enum
import importlib.util
import ipaddress
import os
import signal
import socket
import subprocess
import sys
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.memory import total_memory

if TYPE_CHECKING:
    import rerun as rr

#: Where the web viewer and its gRPC server listen unless ``--bind`` says otherwise: this
#: machine only (a recording served to every network the machine is on is a user's choice).
DEFAULT_BIND = "127.0.0.1"
#: Rerun's default ports: the web viewer's HTTP and the gRPC server's.
WEB_PORT = 9090
GRPC_PORT = 9876
#: Rerun's default gRPC address (a native viewer started with `rerun` listens there).
DEFAULT_GRPC = f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"
#: The Rerun web viewer's server keeps at most this much of a recording by default (rerun 0.41).
SERVER_DEFAULT_MEMORY = 1 << 30
#: Recordings grow when loaded (decoded chunks, indexes): memory asked per byte of file.
MEMORY_PER_FILE_BYTE = 2.0
#: Seconds a viewer's process group gets to exit after SIGTERM before it is killed.
STOP_GRACE = 10.0


def viewer_memory(file_size: int, ram: int) -> tuple[int, str | None]:
    """(bytes of memory for the viewer and its server, a warning or None): enough to hold the
    whole recording (its file size x MEMORY_PER_FILE_BYTE, at least the viewer's default), but
    no more than 3/4 of the RAM; a recording that does not fit gets a warning saying what to do."""
    wanted = max(SERVER_DEFAULT_MEMORY, int(file_size * MEMORY_PER_FILE_BYTE))
    allowed = int(0.75 * ram)
    if wanted <= allowed:
        return wanted, None
    return allowed, (
        f"the recording ({file_size / 1e9:.1f} GB) may not fit in {allowed / 1e9:.1f} GB of memory: the viewer "
        "drops the oldest data past that; record fewer frames (recording.fps, recording.mist_fps) or a subset "
        "(recording.stride, recording.fraction, recording.region_min/max)"
    )


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in ("darwin", "win32")


def bind_address(text: str) -> str:
    """``--bind``: an IPv4 or IPv6 address to listen on (``0.0.0.0`` or ``::``: every
    interface), normalised; ValueError (one line) for anything else, host names included
    (Rerun binds addresses, not names)."""
    try:
        return str(ipaddress.ip_address(text.strip()))
    except ValueError:
        raise ValueError(
            f"--bind: expected an IP address to listen on (127.0.0.1, 0.0.0.0 for every interface, ::1), got {text!r}"
        ) from None


@dataclass(frozen=True)
class WebServe:
    """Where the web viewer (HTTP, ``web_port``) and the gRPC server it reads the recording
    from (``grpc_port``) listen: ``bind``, the loopback address unless the user asks. The
    addresses printed for a browser name the bound address, or this machine's host name when
    every interface is bound; off the loopback, the gRPC server also accepts requests from
    pages served on ``web_port`` (its CORS rule; by default it allows only localhost pages)."""

    bind: str = DEFAULT_BIND
    web_port: int = WEB_PORT
    grpc_port: int = GRPC_PORT

    @property
    def wildcard(self) -> bool:
        return ipaddress.ip_address(self.bind).is_unspecified

    @property
    def loopback(self) -> bool:
        return ipaddress.ip_address(self.bind).is_loopback

    @property
    def host(self) -> str:
        """The host part of the URLs a browser opens."""
        if self.wildcard:
            return socket.gethostname()
        return f"[{self.bind}]" if ipaddress.ip_address(self.bind).version == 6 else self.bind

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def page_url(self) -> str:
        """The web viewer's address, with the recording's gRPC address in its query."""
        return f"http://{self.host}:{self.web_port}/?url={urllib.parse.quote(self.grpc_url, safe='')}"

    def cors_origins(self) -> list[str]:
        """Origins the gRPC server must accept besides its defaults (none on the loopback)."""
        if self.loopback:
            return []
        return [f"http://*:{self.web_port}"] if self.wildcard else [f"http://{self.host}:{self.web_port}"]

    def rerun_args(self, grpc: bool = True) -> list[str]:
        """Arguments of Rerun's CLI that serve the web viewer here: with its own gRPC server
        (``grpc``, for a recording the CLI reads), or the page alone (for a server elsewhere)."""
        args = ["--serve-web", "--bind", self.bind, "--web-viewer-port", str(self.web_port)]
        if grpc:
            args += ["--port", str(self.grpc_port)]
            for origin in self.cors_origins():
                args += ["--cors-allow-origin", origin]
        return args


def rerun_cli(*args: str) -> list[str]:
    """The command line of Rerun's CLI with ``args``: its binary as ``python -m rerun_cli``
    finds it (``RERUN_CLI_PATH``, else the one in the ``rerun_cli`` package), or that module
    itself if the binary is not where the wheel puts it."""
    chosen = os.environ.get("RERUN_CLI_PATH")
    if chosen:
        return [chosen, *args]
    found = importlib.util.find_spec("rerun_cli")
    if found is not None and found.submodule_search_locations:
        binary = Path(found.submodule_search_locations[0]) / ("rerun.exe" if sys.platform == "win32" else "rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return [str(binary), *args]
    return [sys.executable, "-m", "rerun_cli", *args]


def start_group(command: list[str], **popen) -> subprocess.Popen:
    """Start ``command`` as the leader of a process group (and session) of its own, so that a
    Ctrl-C at the terminal reaches only falls, and :func:`end_group` reaches all it started."""
    return subprocess.Popen(command, start_new_session=True, **popen)


def end_group(process: subprocess.Popen, grace: float = STOP_GRACE) -> None:
    """End the process group that ``process`` leads: SIGTERM, then SIGKILL after ``grace`` s."""
    try:
        os.killpg(process.pid, signal.SIGTERM)
    except (ProcessLookupError, PermissionError):  # the group has ended already
        process.wait()
        return
    try:
        process.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        process.wait()


#: Seconds a viewer or server named by ``--connect`` has to accept a connection and answer.
PROBE_TIMEOUT = 5.0
#: How an HTTP/2 client begins (RFC 9113 3.4): the preface, then its SETTINGS frame (empty).
H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"
#: The type of an HTTP/2 SETTINGS frame, the first a server sends.
H2_SETTINGS = 0x4


class Unreachable(RuntimeError):
    """No Rerun viewer or server answers at the address given (one line, for exit 2)."""


def probe(address: str, timeout: float = PROBE_TIMEOUT) -> None:
    """Return once a gRPC server answers at ``address`` (``rerun+http://HOST:PORT/proxy``; TLS
    for ``rerun+https`` and ``rerun``), else raise :class:`Unreachable` within about
    3 x ``timeout`` s: it must accept a connection and answer the HTTP/2 preface with its
    SETTINGS frame, as gRPC servers do at once. Rerun's SDK, given an address where nothing
    answers, keeps the stream and retries with no word for as long as the run goes, then waits
    minutes as the run closes: a run is refused at once instead."""
    parsed = urllib.parse.urlsplit(address)
    host = parsed.hostname or ""
    try:
        with socket.create_connection((host, parsed.port or 0), timeout=timeout) as raw:
            connection = raw
            if parsed.scheme in ("rerun", "rerun+https"):
                import ssl

                context = ssl.create_default_context()
                context.check_hostname, context.verify_mode = False, ssl.CERT_NONE  # Rerun checks; this only looks
                context.set_alpn_protocols(["h2"])
                connection = context.wrap_socket(raw, server_hostname=host)
            connection.sendall(H2_PREFACE)
            header = b""
            while len(header) < 9:
                chunk = connection.recv(9 - len(header))
                if not chunk:
                    break
                header += chunk
    except TimeoutError:
        raise Unreachable(f"{address}: it accepts connections but does not answer (waited {timeout:g} s)") from None
    except OSError as error:
        raise Unreachable(f"{address}: cannot connect: {error.strerror or error}") from None
    if len(header) < 9 or header[3] != H2_SETTINGS:
        raise Unreachable(f"{address}: not a Rerun viewer or server (it does not answer as gRPC does)")


def viewable(path: Path) -> Path:
    """``path``, or for a ``.partial`` recording (a run still going, or cut short) a symlink
    beside it named ``<stem>.view<ext>``: Rerun picks its loader by the file's extension."""
    if not path.name.endswith(".partial"):
        return path
    name = path.name.removesuffix(".partial")
    link = path.with_name(f"{name}.view{Path(name).suffix}")
    link.unlink(missing_ok=True)
    link.symlink_to(path.name)
    return link


def open_viewer(path: Path, web: bool, serve: WebServe) -> int:
    """Open the recording ``path`` in the Rerun viewer (the web viewer, served as ``serve``
    says, if ``web`` or without a display), wait for it to close and return its exit code. A
    signal (Ctrl-C, SIGTERM) raises :class:`~pipeline.interrupts.Interrupted` from the wait;
    however this ends, the viewer's process group ends with it (:func:`end_group`: SIGTERM,
    then SIGKILL), before this returns or raises, so that nothing is left holding the ports."""
    from pipeline import interrupts

    path = viewable(path)
    memory, warning = viewer_memory(path.stat().st_size, total_memory())
    if warning:
        print(f"falls: warning: {warning}", file=sys.stderr, flush=True)
    limit = f"{max(memory >> 20, 1)}MiB"
    command = rerun_cli(str(path), "--memory-limit", limit)
    if web or not has_display():
        command += [*serve.rerun_args(), "--server-memory-limit", limit]  # its default (1 GiB) drops a long run's start
        print(f"web viewer: {serve.page_url}  (Ctrl-C to stop; keeps up to {memory / 1e9:.1f} GB)", flush=True)
    with interrupts.Guard():  # falls' handlers (a library's caller may have none): they only remember
        viewer = start_group(command)
        try:
            interrupts.wait(lambda: viewer.poll() is not None)
        finally:  # a signal, or anything else: the group ends here (a second signal cannot cut this short)
            end_group(viewer)
    return viewer.returncode


class LiveMode(enum.StrEnum):
    """Where a run streams besides its file: a viewer it starts, one it connects to, or a gRPC
    server with the web viewer that a browser opens."""

    SPAWN = "spawn"
    CONNECT = "connect"
    SERVE = "serve"


@dataclass(frozen=True)
class Live:
    """Live viewing of a run, as Rerun's own examples offer it: ``spawn`` starts a native viewer
    on ``grpc_port`` and streams to it; ``connect`` streams to the viewer or server at
    ``address``; ``serve`` hosts a gRPC server in the run and the web viewer beside it, as
    ``serve`` says (loopback unless asked), whose page a browser opens. The .rrd file is
    written as usual."""

    mode: LiveMode
    address: str = DEFAULT_GRPC
    grpc_port: int = GRPC_PORT
    serve: WebServe = field(default_factory=WebServe)

    def start(self) -> LiveStream:
        """Start streaming: the Rerun sink to add to the recording, and whatever it needs
        running (a viewer, a server, the web viewer's page)."""
        import rerun as rr

        if self.mode is LiveMode.CONNECT:
            return LiveStream(rr.GrpcSink(self.address))
        if self.mode is LiveMode.SPAWN:
            rr.spawn(port=self.grpc_port, connect=False)
            return LiveStream(rr.GrpcSink(f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"))
        serve = self.serve
        server = rr.GrpcServerSink(serve.bind, serve.grpc_port, cors_allow_origin=serve.cors_origins() or None)
        # The SDK's own web viewer server listens on every interface, whatever the gRPC server
        # binds; Rerun's CLI serves the same page on the address asked for.
        page = subprocess.Popen(
            rerun_cli(*serve.rerun_args(grpc=False), serve.grpc_url),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        print(f"falls: watch the run live at {serve.page_url}", file=sys.stderr, flush=True)
        return LiveStream(server, page)


@dataclass
class LiveStream:
    """A live view started for a run: the Rerun ``sink`` the recording streams to, and the web
    viewer's ``page`` process (``serve``), which :meth:`stop` ends when the run has closed."""

    sink: rr.GrpcSink | rr.GrpcServerSink
    page: subprocess.Popen | None = None

    def stop(self, grace: float = STOP_GRACE) -> None:
        if self.page is None:
            return
        self.page.terminate()
        try:
            self.page.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            self.page.kill()
            self.page.wait()
        self.page = None
