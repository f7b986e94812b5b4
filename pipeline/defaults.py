"""Defaults and closed choices that the command line shows and the modules it drives use.

They live here, in a module that imports nothing, because ``falls --help`` and shell
completion print them without loading the simulation (whose package imports numpy, scipy and
numba: seconds of CPU for one TAB). :mod:`pipeline.scenes` and :mod:`pipeline.runner` take
them from here, so each is defined once.
"""

from __future__ import annotations

import enum

#: Most steps (duration / dt) a run may ask for unless ``--max-steps`` raises it.
MAX_STEPS = 2_000_000
#: Most seeds a baseline may hold (``falls baseline --seeds``; ``falls check`` runs each one).
MAX_SEEDS = 1000


class SinkName(enum.StrEnum):
    """The selectable recorders (stats.json and manifest.json are always written)."""

    RERUN = "rerun"
    MCAP = "mcap"
    AUDIO = "audio"
    USD = "usd"
    PLY = "ply"


#: The recorders a run writes unless told otherwise (the point caches are asked for).
DEFAULT_SINKS = (SinkName.RERUN.value, SinkName.MCAP.value, SinkName.AUDIO.value)
