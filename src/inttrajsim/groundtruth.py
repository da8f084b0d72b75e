"""Ground-truth recordings: SUMO drives every vehicle (:class:`.sumo_run.SumoRun`), optionally
with random stops that make stop-and-go training data (:class:`RandomStops`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import libsumo
import numpy as np
import pandas as pd

from .intersection_map import IntersectionMap
from .recording import Recording
from .scenario import Scenario
from .sumo_run import (DIAGNOSTIC_COLUMNS, DIAGNOSTIC_VARIABLES, RAW_COLUMNS, TRACKED_VARIABLES,
                       SumoRun, recording_tables)


@dataclass(frozen=True)
class RandomStops:
    """Stop-and-go training data: a share of the vehicles is made to stop once on its approach
    lane, at a random distance before the stop line and for a random time, then goes on.

    SUMO's drivers stop before a stop line only behind a leader or at a red, so the paper's
    recording never shows a vehicle starting from rest on a free road away from the stop line,
    a situation the closed loop produces whenever a model stops early. A recording with random
    stops (``vehicle.setStop`` on the lane of the vehicle's movement, seeded by the scenario's
    seed) shows SUMO's own start from rest there, and the queues behind it.
    """

    fraction: float
    distance_m: tuple[float, float] = (3.0, 55.0)
    duration_s: tuple[float, float] = (2.0, 20.0)

    def to_json(self) -> dict:
        return {"fraction": self.fraction, "distance_m": list(self.distance_m),
                "duration_s": list(self.duration_s)}

    def apply(self, vid: str, rng: np.random.Generator, imap: IntersectionMap,
              movement: tuple[str, str]) -> bool:
        """Draw whether ``vid`` stops and where; True if it was given a stop."""
        if rng.uniform() >= self.fraction:
            return False
        link = imap.links[rng.choice(imap.movements[movement])]
        lane = imap.lanes[link.from_lane]
        position = lane.centre_line.length - rng.uniform(*self.distance_m)
        libsumo.vehicle.setStop(vid, lane.edge_id, position, lane.index,
                                float(rng.uniform(*self.duration_s)))
        return True


def record_ground_truth(scenario: Scenario, imap: IntersectionMap | None = None,
                        progress: bool = True, diagnostics: bool = False,
                        extra_options: Sequence[str] = (), stops: RandomStops | None = None
                        ) -> Recording:
    """Run SUMO on ``scenario`` and return its Recording.

    With ``diagnostics`` the table also holds SUMO's own speed, acceleration, lane and lateral
    offset (columns :data:`DIAGNOSTIC_COLUMNS`), which the writer drops. ``extra_options`` are
    appended to SUMO's command line (measurement devices such as SSM). With ``stops``, vehicles
    are made to stop at random places (:class:`RandomStops`); the sidecar says so, and its
    ``forced_stops`` gives each stopped vehicle's first and last step standing at its stop.
    """
    imap = imap or IntersectionMap()
    variables = TRACKED_VARIABLES + (DIAGNOSTIC_VARIABLES if diagnostics else ())
    run = SumoRun(scenario, imap, variables, progress, extra_options)
    rows: list[tuple] = []
    rng = np.random.default_rng(scenario.seed)
    drawn: set[str] = set()
    pending: set[str] = set()  # given a stop that has not ended yet
    forced: dict[str, list[int]] = {}  # first and last step SUMO reports the vehicle stopped
    for step, results in run.steps():
        index = run.vehicle_index
        if stops is not None:
            for vid in results:  # in departure order: the draws are reproducible
                if vid not in drawn:
                    if stops.apply(vid, rng, imap, run.movements[index[vid]]):
                        pending.add(vid)
                    drawn.add(vid)
            for vid in sorted(pending & results.keys()):
                if libsumo.vehicle.isStopped(vid):
                    forced.setdefault(vid, [step, step])[1] = step
                elif vid in forced:
                    pending.discard(vid)
        for vid, values in results.items():
            rows.append((index[vid], step, *values[TRACKED_VARIABLES[0]],
                         values[TRACKED_VARIABLES[1]], 0,
                         *(values[v] for v in variables[2:])))
    raw = pd.DataFrame.from_records(
        rows, columns=[*RAW_COLUMNS, *(DIAGNOSTIC_COLUMNS if diagnostics else ())])
    frame, approaching = recording_tables(raw, list(run.vehicle_index), run.movements, imap,
                                          run.timeline, ("sumo",), diagnostics)
    extra = {"forced_stops": dict(sorted(forced.items()))} if stops is not None else {}
    return Recording(frame, run.metadata("ground_truth", "sumo", frame, checkpoint_sha256=None,
                                         random_stops=stops.to_json() if stops else None,
                                         **extra), approaching)
