"""``falls run``: one scene, simulated and recorded, optionally watched live."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pipeline import viewer
from pipeline.commands.common import (
    SeedOption,
    SetOption,
    address_port,
    app,
    fail,
    interactive,
    load_scene,
    web_serve,
)
from pipeline.defaults import DEFAULT_SINKS, MAX_STEPS, SinkName

#: A run whose recordings can pass this many bytes says so before it starts.
LARGE_RECORDING = 2e9
#: The Foxglove WebSocket server's port unless --foxglove-port says otherwise (Foxglove's default).
FOXGLOVE_PORT = 8765


def _size(count: float) -> str:
    """``count`` bytes in GB, or in MB below a tenth of one."""
    return f"{count / 1e9:.1f} GB" if count >= 1e8 else f"{count / 1e6:.1f} MB"


@app.command("run")
def run_command(
    scene: Annotated[Path, typer.Argument(help="Scene file (.toml).")],
    set_: SetOption = None,
    seed: SeedOption = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default: `outputs/SCENE/TIME-seedSEED`).")] = None,
    sink: Annotated[
        list[SinkName] | None,
        typer.Option(
            help="Recorder to write (repeatable; default rerun, mcap, audio; also usd, ply). stats.json always."
        ),
    ] = None,
    fps: Annotated[
        float | None,
        typer.Option(
            min=0.001,
            help="Recorded frames per second of simulated time (overrides `recording.fps`; >= 1/dt: every step).",
        ),
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            min=1,
            max=1024,
            help="Threads for the step (default: the cores available); results are identical for any count.",
        ),
    ] = None,
    spawn: Annotated[bool, typer.Option("--spawn", help="Also stream to a native Rerun viewer started now.")] = False,
    connect: Annotated[
        str | None,
        typer.Option(
            "--connect",
            help="Also stream to a running Rerun viewer or server (`rerun+http://HOST:PORT/proxy`, or `default`).",
        ),
    ] = None,
    serve: Annotated[
        bool, typer.Option("--serve", help="Also serve the run live to a browser (Rerun web viewer on --web-port).")
    ] = False,
    web_port: Annotated[int, typer.Option(min=1, max=65535, help="Web viewer port for --serve.")] = viewer.WEB_PORT,
    grpc_port: Annotated[
        int, typer.Option(min=1, max=65535, help="gRPC port for --serve and --spawn.")
    ] = viewer.GRPC_PORT,
    foxglove: Annotated[
        bool,
        typer.Option(
            "--foxglove", help="Also serve the MCAP's channels live to Foxglove (WebSocket on --foxglove-port)."
        ),
    ] = False,
    foxglove_port: Annotated[
        int, typer.Option(min=0, max=65535, help="Foxglove WebSocket port for --foxglove (0: any free port).")
    ] = FOXGLOVE_PORT,
    foxglove_wait: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=3600.0,
            help="With --foxglove: wait up to this many s for Foxglove to subscribe before the first step.",
        ),
    ] = 0.0,
    bind: Annotated[
        str,
        typer.Option(
            help="Address --serve's web viewer and gRPC server and --foxglove's server listen on (0.0.0.0: every "
            "interface, reachable from other machines).",
        ),
    ] = viewer.DEFAULT_BIND,
    max_steps: Annotated[int, typer.Option(min=1, help="Refuse a run of more steps than this (duration / dt).")] = (
        MAX_STEPS
    ),
    max_memory: Annotated[
        float | None,
        typer.Option(min=0.001, help="Refuse a run that may need more GB than this (default: 80 % of the RAM)."),
    ] = None,
) -> None:
    """Simulate one scene and record it: `recording.rrd`, `recording.mcap`, `impacts.wav`, `stats.json`.

    `--spawn`, `--connect` and `--serve` stream the run to a viewer while it goes, as well as
    writing the files. `--serve` listens on 127.0.0.1 (this machine only) unless `--bind`
    names another address. `--foxglove` serves the MCAP's channels (points, log, solids,
    statistics) to Foxglove over its WebSocket protocol on the same address and prints the
    `ws://` address to open (Open connection > Foxglove WebSocket); it stops with the run.

    Examples:

        falls run scenes/fountain.toml

        falls run scenes/horseshoe.toml --set winds.0.speed=6 --seed 3 --out outputs/windy

        falls run scenes/veil.toml --sink rerun --fps 250

        falls run scenes/horseshoe.toml --serve

        falls run scenes/horseshoe.toml --serve --bind 0.0.0.0

        falls run scenes/horseshoe.toml --foxglove --foxglove-wait 60
    """
    live = live_view(spawn, connect, serve, web_port, grpc_port, bind)
    fox = foxglove_view(foxglove, foxglove_port, foxglove_wait, bind, live)
    import sim
    import sim.events
    from pipeline import frames, interrupts, runner, scenes
    from pipeline.files import FileProblem

    overrides = list(set_ or [])
    if fps is not None:
        overrides.append(f"recording.fps={fps}")
    limits = scenes.Limits(steps=max_steps, memory=1e9 * max_memory if max_memory else 0.0)
    run_spec = load_scene(scene, overrides, limits)
    chosen = [s.value for s in sink] if sink else list(DEFAULT_SINKS)
    try:
        scenes.check_work(run_spec, limits, tuple(chosen))
    except scenes.SceneError as error:
        raise fail(str(error)) from None
    seed = run_spec.scene.seed if seed is None else seed
    out_dir = out if out is not None else runner.default_run_dir(run_spec, seed)
    if live is not None and "rerun" not in chosen:
        raise fail("--spawn, --connect and --serve stream the Rerun recording: keep the rerun sink")
    if fox is not None and "mcap" not in chosen:
        raise fail("--foxglove serves the MCAP's channels: keep the mcap sink")
    if live is not None and live.mode is viewer.LiveMode.CONNECT:  # before anything is written
        try:
            viewer.probe(live.address)
        except viewer.Unreachable as error:
            raise fail(f"--connect {error}") from None
    largest = frames.largest_recording(run_spec.recording, run_spec.scene, tuple(chosen))
    free = runner.free_bytes_at(out_dir)
    if largest > min(LARGE_RECORDING, free):  # a bound, not a forecast: a note, and the run goes on
        room = f" and {_size(free)} are free where they go" if largest > free else ""
        typer.echo(
            f"falls: note: the recordings may reach {_size(largest)} (every frame full to max_particles)"
            f"{room}; lower recording.fps / recording.mist_fps or record a subset (recording.stride, "
            "recording.fraction)",
            err=True,
        )
    try:
        threads = runner.available_cores() if threads is None else threads
        result = runner.run(
            run_spec,
            out_dir,
            seed=seed,
            sinks=chosen,
            progress=interactive(),
            threads=threads,
            live=live,
            limits=limits,
            hold_signals=True,
            foxglove=fox,
        )
    except OSError as error:  # the output folder cannot be made or written
        raise fail(f"{out_dir}: cannot write the run there: {error.strerror or error}") from None
    except FileProblem as error:  # something in the folder where the run writes, or another run there
        raise fail(str(error)) from None
    except interrupts.Interrupted as stop:  # before the run began
        raise fail("interrupted", stop.exit_code) from None
    # A run stopped before its statistics opened has no totals: every count is then 0.
    totals, manifest = result.stats.get("totals", {}), result.manifest
    mist = sum(totals.get(name, 0) for name in sim.events.names(group="mist"))
    typer.echo(
        f"{result.status}: {run_spec.scene.name} seed {seed}, {manifest.steps_done} steps in "
        f"{manifest.wall_time:.1f} s; impacts {totals.get('impacts', 0)}, splits {totals.get('splits', 0)}, "
        f"coalescences {totals.get('coalescences', 0)}, mist {mist}" + capacity_note(result.stats, run_spec.scene)
    )
    typer.echo(f"  -> {result.out_dir}")
    if result.status == "interrupted" or manifest.signal:
        code = interrupts.exit_code(manifest.signal)
        kept = "its files were complete first" if result.status == "completed" else "partial files kept as *.partial"
        raise fail(f"interrupted ({manifest.signal or 'SIGINT'}); {kept}", code)
    if result.status == "failed":
        raise fail(f"run failed: {result.error}", 1)


def live_view(
    spawn: bool, connect: str | None, serve: bool, web_port: int, grpc_port: int, bind: str = viewer.DEFAULT_BIND
) -> viewer.Live | None:
    """The live view asked for on the command line (at most one), or None."""
    asked = [name for name, on in (("--spawn", spawn), ("--connect", connect is not None), ("--serve", serve)) if on]
    if len(asked) > 1:
        raise fail(f"choose one of {', '.join(asked)}")
    if spawn:
        if not viewer.has_display():
            raise fail("--spawn needs a display; use --serve (a browser) or --connect (a viewer elsewhere)")
        return viewer.Live(viewer.LiveMode.SPAWN, grpc_port=grpc_port)
    if connect is not None:
        address = viewer.DEFAULT_GRPC if connect == "default" else connect
        parsed, port = address_port(address)
        if parsed.scheme not in ("rerun", "rerun+http", "rerun+https") or not parsed.hostname or port is None:
            raise fail(f"--connect: expected rerun+http://HOST:PORT/proxy (or `default`), got {connect!r}")
        return viewer.Live(viewer.LiveMode.CONNECT, address=address)
    if serve:
        if web_port == grpc_port:
            raise fail("--web-port and --grpc-port must differ")
        return viewer.Live(viewer.LiveMode.SERVE, serve=web_serve(bind, web_port, grpc_port))
    return None


def foxglove_view(on: bool, port: int, wait: float, bind: str, live: viewer.Live | None):
    """The Foxglove server asked for (a :class:`pipeline.sinks.mcap.FoxgloveServe`), or None;
    exit 2 for an address that is not one, or a port that something already listens on there
    (or that --serve uses)."""
    if not on:
        if wait:
            raise fail("--foxglove-wait needs --foxglove")
        return None
    try:
        address = viewer.bind_address(bind)
    except ValueError as error:
        raise fail(str(error)) from None
    if live is not None and live.mode is viewer.LiveMode.SERVE and port in (live.serve.web_port, live.serve.grpc_port):
        raise fail(f"--foxglove-port {port}: --serve uses it")
    if port:
        import socket

        family = socket.AF_INET6 if ":" in address else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            # As the server does: a port whose last connections linger (TIME_WAIT) is free.
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((address, port))
            except OSError as error:
                raise fail(f"--foxglove-port {port}: cannot listen on {address}: {error.strerror or error}") from None
    from pipeline.sinks.mcap import FoxgloveServe

    return FoxgloveServe(bind=address, port=port, wait=wait)


def capacity_note(stats: dict, scene) -> str:
    """``"; capacity ran out, ..."`` for the summary line when a statistic of the "overflow"
    group is non-zero: what was refused (each such statistic's total) and the capacity keys to
    raise, with their values: those whose particle count peaked at the capacity (both, if the
    peaks do not tell). Empty when nothing was refused."""
    import sim.events

    totals = stats.get("totals", {})
    refused = {name: int(totals.get(name, 0)) for name in sim.events.names(group="overflow") if totals.get(name)}
    if not refused:
        return ""
    peak = stats.get("peak", {})
    capacities: tuple[tuple[str, str, int], ...] = (
        ("max_particles", "water_count", scene.max_particles),
        ("mist.max_particles", "mist_count", scene.mist_capacity),
        ("bubbles.max_particles", "bubble_count", scene.bubble_capacity),
        ("foam.max_particles", "foam_count", scene.foam_capacity),
    )
    capacities = tuple(c for c in capacities if c[2] > 0)  # a scene without pools has no bubbles or foam
    full = [(key, value) for key, level, value in capacities if peak.get(level, 0) >= value] or [
        (key, value) for key, _, value in capacities
    ]
    what = ", ".join(f"{name} {count}" for name, count in refused.items())
    keys = ", ".join(f"{key} = {value}" for key, value in full)
    return f"; capacity ran out, {sum(refused.values())} creations refused ({what}): raise {keys}"
