"""The ``falls`` command's entry point: signals are handled before anything else is imported.

The command line itself (:mod:`pipeline.commands`) imports only typer, so that ``--help`` and
shell completion answer at once; a command imports numpy, scipy, numba and the recording SDKs
when it begins (a second or more). A Ctrl-C or a SIGTERM at any of these moments must end the
command as cleanly as one during a run: one line and exit 130 (143 for SIGTERM), no traceback.
Falls' handlers only remember a signal (:mod:`pipeline.interrupts`); it is acted on once the
imports are done. (Before they are installed, Python answers: a KeyboardInterrupt, or an
ImportError where an extension module's import was cut short; the command group handles those
in a command, :class:`pipeline.commands.common.OneLineErrors`.)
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
            from pipeline import commands
        except Exception:  # an extension module turns the signal into "ImportError: initialization failed"
            interrupts.stop_if_received()
            raise
        interrupts.stop_if_received()  # a signal an imported library swallowed
        commands.main()
    except KeyboardInterrupt:
        print("falls: interrupted", file=sys.stderr)
        sys.exit(130)
    except interrupts.Interrupted as stop:
        print("falls: interrupted", file=sys.stderr)
        interrupts.ignore_further()
        sys.exit(stop.exit_code)


if __name__ == "__main__":
    main()
