"""The ``falls`` command's entry point: signals are handled before anything heavy is imported.

Importing the CLI loads numpy, scipy and the recording SDKs (about a second); a Ctrl-C or a
SIGTERM in that time must end the command as cleanly as one during a run: one line and exit
130 (143 for SIGTERM), no traceback, even when the import it cut short reports it as an
ImportError (as compiled extension modules do).
"""

from __future__ import annotations

import sys


def main() -> None:
    from pipeline import interrupts

    interrupts.install_terminate()
    try:
        if sys.argv[1:2] == ["run"]:  # compile the kernels beside the imports (a fresh install's first run)
            from pipeline import warmup

            warmup.start()
        try:
            from pipeline import cli
        except Exception:  # an extension module turns the signal into "ImportError: initialization failed"
            interrupts.stop_if_received()
            raise
        interrupts.stop_if_received()  # a signal an imported library swallowed
        cli.main()
    except KeyboardInterrupt:
        print("falls: interrupted", file=sys.stderr)
        sys.exit(130)
    except interrupts.Interrupted as stop:
        print("falls: interrupted", file=sys.stderr)
        sys.exit(stop.exit_code)


if __name__ == "__main__":
    main()
