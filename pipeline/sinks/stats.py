"""Stats sink: ``stats.json``, the event statistics that regression checks compare.

{"steps", "dt", "duration", "totals": {count stat: sum over steps},
 "rates": {count stat: per simulated second}, "final": {level stat: at the end},
 "peak": {level stat: maximum}, "mass_ledger": {...}, "series": {"time": [...], stat: [...]}}
"""

from __future__ import annotations

import json

import numpy as np

import sim
from pipeline.sinks.base import RunContext, StepFrame


class StatsSink:
    name = "stats"
    draws = False
    file_name = "stats.json"

    def open(self, context: RunContext) -> None:
        self.context = context
        self.stream = context.partial_file(self.file_name)
        self.rows: list[list[float]] = []
        self.times: list[float] = []
        self.ledger: dict[str, float] = {}
        # The declared statistics (sim.events): a mechanism's new counts join them as they are.
        self.names, self.counts, self.levels = sim.STAT_NAMES, sim.COUNT_NAMES, sim.LEVEL_NAMES

    def write(self, frame: StepFrame) -> None:
        self.times.append(frame.time)
        self.rows.append([frame.stats[name] for name in self.names])
        self.ledger = frame.state.mass_ledger()

    def summary(self) -> dict:
        """The statistics so far (what ``stats.json`` holds)."""
        table = np.array(self.rows, dtype=float).reshape(-1, len(self.names))
        column = {name: table[:, k] for k, name in enumerate(self.names)}
        steps = len(self.rows)
        duration = steps * self.context.run.scene.dt
        totals = {name: int(column[name].sum()) for name in self.counts}
        ledger = dict(self.ledger) or {"water": 0.0, "mist": 0.0, "removed": 0.0, "emitted": 0.0}
        ledger["error"] = ledger["water"] + ledger["mist"] + ledger["removed"] - ledger["emitted"]
        return {
            "scene": self.context.run.scene.name,
            "seed": self.context.seed,
            "steps": steps,
            "dt": self.context.run.scene.dt,
            "duration": duration,
            "totals": totals,
            "rates": {name: (totals[name] / duration if duration else 0.0) for name in self.counts},
            "final": {name: (float(column[name][-1]) if steps else 0.0) for name in self.levels},
            "peak": {name: (float(column[name].max()) if steps else 0.0) for name in self.levels},
            "mass_ledger": ledger,
            "series": {"time": self.times} | {name: column[name].tolist() for name in self.names},
        }

    def close(self, status: str) -> None:
        with self.stream:  # the file this sink made at open: never a name someone swapped meanwhile
            self.stream.write(json.dumps(self.summary() | {"status": status}).encode())
