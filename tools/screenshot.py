"""A screenshot of a run in the real Rerun web viewer, for the README.

    python tools/screenshot.py RUN_FOLDER OUT.png [--wait 90] [--size 1600x900]
    python tools/screenshot.py SCENE.toml OUT.png --live [--set duration=2]

Serves the run with ``falls view --web`` (the same command a user runs), or with ``--live``
runs the scene with ``falls run --serve`` and watches it while it runs, opens the viewer in
headless Chromium (Debian's ``chromium``, driven by Playwright; WebGL through SwiftShader, so
no GPU is needed), waits until the recording has streamed in, and saves the page as a PNG.
Needs ``apt-get install chromium`` and ``pip install -e ".[screenshots]"`` (no browser download: the
system Chromium is used).
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--wait", type=float, default=90.0, help="s to let the recording stream in")
    parser.add_argument("--size", default="1600x900")
    parser.add_argument("--live", action="store_true", help="RUN is a scene: run it with --serve and watch it live")
    parser.add_argument("--set", action="append", default=[], help="scene override for --live (repeatable)")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    width, height = (int(v) for v in args.size.split("x"))
    port, grpc = free_port(), free_port()
    if args.live:
        overrides = [item for value in args.set for item in ("--set", value)]
        command = [sys.executable, "-m", "pipeline.cli", "run", str(args.run), *overrides, "--serve"]
        command += ["--out", str(args.out.with_suffix("")) + "-run", "--web-port", str(port), "--grpc-port", str(grpc)]
    else:
        command = [sys.executable, "-m", "pipeline.cli", "view", str(args.run), "--web"]
        command += ["--port", str(port), "--grpc-port", str(grpc)]
    viewer = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE if args.live else None,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        # `falls view --web` prints "serving ... URL"; `falls run --serve` "falls: watch the run live at URL".
        address = (viewer.stderr if args.live else viewer.stdout).readline().split()[-1 if args.live else 2]
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": width, "height": height})
            deadline = time.time() + 60
            while True:
                try:
                    page.goto(address, timeout=30_000)
                    break
                except Exception:
                    if time.time() > deadline:
                        raise
                    time.sleep(1)
            page.wait_for_timeout(args.wait * 1000)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out), timeout=180_000)
            browser.close()
    finally:
        viewer.terminate()
        viewer.wait(timeout=30)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
