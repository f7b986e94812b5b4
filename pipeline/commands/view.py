"""``falls view`` and ``falls preview``: recordings and scene set-ups in the Rerun viewer."""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Annotated

import typer

from pipeline import viewer
from pipeline.commands.common import BindOption, SeedOption, SetOption, app, fail, load_scene, web_serve

WebOption = Annotated[bool, typer.Option(help="Serve the web viewer even if a display is available.")]
WebPortOption = Annotated[int, typer.Option(min=1, max=65535, help="HTTP port of the web viewer.")]
ViewerGrpcOption = Annotated[
    int, typer.Option(min=1, max=65535, help="gRPC port the web viewer reads the recording from.")
]


#: How a recording's file begins: Rerun's (``RRF`` and a format version) and MCAP's.
RRD_MAGIC = b"RRF"
MCAP_MAGIC = b"\x89MCAP0\r\n"


def recording_of(target: Path) -> Path:
    """The recording ``target`` names (a file, or the one in a run folder), once it is one
    (:func:`readable_recording`); else one line, exit 2."""
    if target.is_dir():
        for name in ("recording.rrd", "recording.rrd.partial", "recording.mcap", "recording.mcap.partial"):
            if (target / name).exists():
                return readable_recording(target / name)
        raise fail(f"{target}: no recording.rrd or recording.mcap in this folder")
    if not target.exists():
        raise fail(f"{target}: no such file or folder")
    if not target.name.endswith((".rrd", ".mcap", ".rrd.partial", ".mcap.partial")):
        raise fail(f"{target}: expected a .rrd or .mcap file, or a run folder")
    return readable_recording(target)


def readable_recording(path: Path) -> Path:
    """``path`` if it is a regular, non-empty file that begins as its kind of recording does;
    else one line, exit 2. The viewer shown anything else (a text file, an empty file, a FIFO
    it waits on) serves an empty page for as long as one waits. Opened without blocking, so
    that a FIFO is refused, not waited on."""
    try:
        handle = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    except OSError as error:
        raise fail(f"{path}: cannot read: {error.strerror or error}") from None
    try:
        if not stat.S_ISREG(os.fstat(handle).st_mode):
            raise fail(f"{path}: not a regular file")
        head = os.read(handle, len(MCAP_MAGIC))
    except OSError as error:
        raise fail(f"{path}: cannot read: {error.strerror or error}") from None
    finally:
        os.close(handle)
    if not head:
        raise fail(f"{path}: empty (a run that had not written its recording yet?)")
    kind, magic = (".mcap", MCAP_MAGIC) if ".mcap" in path.name else (".rrd", RRD_MAGIC)
    if not head.startswith(magic):
        raise fail(f"{path}: not a {kind} recording (it does not begin as one)")
    return path


def show(path: Path, web: bool, serve: viewer.WebServe) -> None:
    """Open ``path`` in the viewer until it closes (see :func:`pipeline.viewer.open_viewer`)."""
    code = viewer.open_viewer(path, web, serve)
    if code:
        raise fail(f"the Rerun viewer exited with code {code}", 1)


@app.command("view")
def view_command(
    target: Annotated[Path, typer.Argument(help="A run folder, a .rrd or a .mcap file.")],
    web: WebOption = False,
    port: WebPortOption = viewer.WEB_PORT,
    grpc_port: ViewerGrpcOption = viewer.GRPC_PORT,
    bind: BindOption = viewer.DEFAULT_BIND,
) -> None:
    """Open a recording in the Rerun viewer; without a display, serve the web viewer on
    127.0.0.1 (or the address `--bind` names) and print its address (Ctrl-C stops it).

    Examples:

        falls view outputs/fountain/20261213-101500-seed7

        falls view recording.mcap --web --port 8080

        falls view outputs/fountain/20261213-101500-seed7 --web --bind 0.0.0.0
    """
    serve = web_serve(bind, port, grpc_port)
    show(recording_of(target), web, serve)


@app.command("preview")
def preview_command(
    scene: Annotated[Path, typer.Argument(help="Scene file (.toml).")],
    set_: SetOption = None,
    seed: SeedOption = None,
    out: Annotated[Path | None, typer.Option(help="Preview file (default: `outputs/SCENE/preview.rrd`).")] = None,
    view: Annotated[bool, typer.Option(help="Open the preview in the viewer once written.")] = True,
    web: WebOption = False,
    port: WebPortOption = viewer.WEB_PORT,
    grpc_port: ViewerGrpcOption = viewer.GRPC_PORT,
    bind: BindOption = viewer.DEFAULT_BIND,
) -> None:
    """Show a scene's set-up without simulating it: solids, bounds, sample launches of each
    emitter with their drag-free paths, and the winds over the run.

    Examples:

        falls preview scenes/horseshoe.toml

        falls preview scenes/fountain.toml --set emitters.0.spread_deg=20 --no-view --out aim.rrd
    """
    serve = web_serve(bind, port, grpc_port)
    from pipeline import files, preview

    run_spec = load_scene(scene, list(set_ or []))
    path = out if out is not None else Path("outputs") / run_spec.scene.name / "preview.rrd"
    try:
        preview.preview(run_spec, path, seed=seed)
    except files.FileProblem as error:
        raise fail(str(error)) from None
    except OSError as error:
        raise fail(f"{path}: cannot write the preview there: {error.strerror or error}") from None
    typer.echo(f"preview: {run_spec.scene.name} -> {path}")
    if view:
        show(path, web, serve)
