"""What happened to every vehicle: how it left the study area, how far it went backwards, and
how queues start at green. Judged on the Recording alone (and the loop's removals from the
sidecar), the same way whoever drove, so that a failure a metric table would hide (a vehicle
that drives back out of the area it came from is only "stop line not reached" and
"reversing" there) is counted by name.

Per vehicle (:func:`vehicle_outcomes`):

* ``exit``, one of :data:`EXIT_KINDS`: ``exit_lane`` (its last position in the area is on an
  exit lane), ``back_across_entry`` (it left across the side of the study square it entered
  by), ``other_boundary`` (across another side, not on an exit lane), the loop's removals
  ``off_map``, ``lifetime_cap`` and ``invalid_prediction``, and ``in_area_at_end`` (still inside
  when the run ended);
* ``max_backward_m``: its largest backward travel along its route, the largest drop of its
  :func:`progress` below the farthest it had reached;
* ``footprint_contact``: its 5 m x 1.8 m rectangle overlapped another vehicle's at some step
  (:mod:`.footprints`: standing cars aligned with their lane), a collision whatever the
  centres' distance.

Per approach (:func:`queue_startup`): at each onset of protected green ``G`` of the approach's
through links, the queue's first vehicle is the stopped one (below :data:`.metrics.STOP_SPEED`)
nearest upstream of its stop line, within :data:`QUEUE_ZONE_M`; its start-up time is the time
from the onset until it has moved :data:`STARTUP_DISTANCE_M` forward along its route. SUMO's
Krauss drivers start after about a second (their reaction and acceleration); a vehicle that
never moves that far forward before it leaves the recording is counted as never started.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .footprints import contact_events, vehicle_contact
from .intersection_map import STUDY_HALF_WIDTH, IntersectionMap
from .metrics import Rows
from .constants import STEP_LENGTH

#: How a vehicle can leave, in the order of the tables.
EXIT_KINDS = ("exit_lane", "back_across_entry", "other_boundary", "off_map", "lifetime_cap",
              "invalid_prediction", "in_area_at_end")
#: The loop's removals that say themselves how a vehicle left (sidecar ``vehicles.removed``).
_REMOVAL_KINDS = ("off_map", "lifetime_cap", "invalid_prediction")
#: The side of the study square each approach enters by.
ENTRY_SIDE = {"EB": "west", "WB": "east", "NB": "south"}
#: Backward travel (m) beyond which a vehicle is counted as driving backwards in the tables.
BACKWARD_REPORT_M = 5.0
#: A queue's first vehicle stands at most this far (m) upstream of its stop line.
QUEUE_ZONE_M = 30.0
#: Forward travel (m) along its route that counts as the queue's first vehicle having started.
STARTUP_DISTANCE_M = 1.0


def _side(xy: np.ndarray) -> np.ndarray:
    """The side of the study square nearest to each position."""
    h = STUDY_HALF_WIDTH
    gaps = np.column_stack([xy[:, 0] + h, h - xy[:, 0], xy[:, 1] + h, h - xy[:, 1]])
    return np.array(["west", "east", "south", "north"])[gaps.argmin(axis=1)]


def progress(rows: Rows) -> np.ndarray:
    """Each row's distance (m) travelled along its route since the vehicle's first row: the
    running sum of its longitudinal speed (:attr:`.metrics.Rows.signed_speed`, negative
    backwards), so backward travel counts against it."""
    travelled = np.nan_to_num(rows.signed_speed) * STEP_LENGTH
    travelled[rows.group_start] = 0.0
    return pd.Series(travelled).groupby(rows.vehicle_code).cumsum().to_numpy()


def vehicle_outcomes(rows: Rows, imap: IntersectionMap) -> pd.DataFrame:
    """One row per vehicle (in the order of ``rows``): ``exit``, ``max_backward_m`` and
    ``footprint_contact``."""
    f, start, code = rows.frame, rows.group_start, rows.vehicle_code
    ids = f["vehicle_id"].to_numpy()[start]
    last = np.r_[np.flatnonzero(start)[1:] - 1, len(f) - 1] if len(f) else np.zeros(0, int)
    lanes = f["lane_id"].to_numpy()[last]
    on_exit = np.array([bool(lane) and imap.lanes[lane].kind == "exit" for lane in lanes],
                       dtype=bool)
    entry = np.array([ENTRY_SIDE[a] for a in f["approach"].to_numpy()[start]], dtype=object)
    side = _side(f[["x", "y"]].to_numpy()[last])
    exit_kind = np.where(on_exit, "exit_lane",
                         np.where(side == entry, "back_across_entry", "other_boundary"))
    removed = rows.recording.vehicles.get("removed", {})
    for kind in _REMOVAL_KINDS:
        exit_kind[np.isin(ids, removed.get(kind, []))] = kind
    still = set(rows.recording.vehicles.get("still_in_network_at_end", []))
    end_step = (int(round(rows.recording.meta.get("end_time_s", np.inf) / STEP_LENGTH))
                if still else None)
    if still:
        at_end = np.isin(ids, list(still)) & (f["step"].to_numpy()[last] >= end_step)
        exit_kind[at_end] = "in_area_at_end"

    s = progress(rows)
    farthest = pd.Series(s).groupby(code).cummax().to_numpy()
    backward = np.bincount(code, minlength=len(ids)) * 0.0
    np.maximum.at(backward, code, farthest - s)
    contact = vehicle_contact(ids, contact_events(f, imap))
    return pd.DataFrame({"vehicle_id": ids, "exit": exit_kind, "max_backward_m": backward,
                         "footprint_contact": contact})


def outcome_summary(vehicles: pd.DataFrame) -> dict:
    """Counts of every exit kind, and of vehicles that went more than
    :data:`BACKWARD_REPORT_M` backwards, for a table row; where ``vehicles`` has the column
    ``footprint_contact``, also how many vehicles had a footprint contact and their share."""
    counts = vehicles["exit"].value_counts()
    contact = {}
    if "footprint_contact" in vehicles:
        n = int(vehicles["footprint_contact"].sum())
        contact = {"footprint contact": n,
                   "footprint contact %": round(100.0 * n / len(vehicles), 2)
                   if len(vehicles) else 0.0}
    return {"vehicles": len(vehicles),
            **{kind: int(counts.get(kind, 0)) for kind in EXIT_KINDS},
            f"backward > {BACKWARD_REPORT_M:g} m": int(
                (vehicles["max_backward_m"] > BACKWARD_REPORT_M).sum()),
            "max backward (m)": round(float(vehicles["max_backward_m"].max()), 1)
            if len(vehicles) else 0.0,
            **contact}


def _green_onsets(timeline: list[list], link: int) -> list[int]:
    onsets, before = [], ""
    for step, state in timeline:
        if state[link] == "G" and before != "G":
            onsets.append(int(step))
        before = state[link]
    return onsets


def queue_startup(rows: Rows, imap: IntersectionMap) -> pd.DataFrame:
    """Per approach: green onsets with a queue, the median and 90th percentile start-up time
    of the queue's first vehicle (s), and how many of them never started."""
    f = rows.frame
    s = progress(rows)
    step, code = f["step"].to_numpy(), rows.vehicle_code
    approach = f["approach"].to_numpy()
    upstream = (rows.along <= 0.0) & (rows.along >= -QUEUE_ZONE_M) & rows.stopped
    records = []
    for name in sorted(ENTRY_SIDE):
        through = imap.movements[(name, "T")][0]
        times, never = [], 0
        for onset in _green_onsets(rows.timeline, through):
            now = np.flatnonzero((step == onset) & (approach == name) & upstream)
            if not len(now):
                continue
            first = now[np.argmax(rows.along[now])]
            mine = np.flatnonzero((code == code[first]) & (step >= onset))
            moved = mine[s[mine] >= s[first] + STARTUP_DISTANCE_M]
            if len(moved):
                times.append((step[moved[0]] - onset) * STEP_LENGTH)
            else:
                never += 1
        records.append({"approach": name, "green onsets with a queue": len(times) + never,
                        "median start-up (s)": round(float(np.median(times)), 1)
                        if times else float("nan"),
                        "p90 start-up (s)": round(float(np.percentile(times, 90)), 1)
                        if times else float("nan"),
                        "never started": never})
    return pd.DataFrame.from_records(records)
