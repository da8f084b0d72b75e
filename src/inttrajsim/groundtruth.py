"""Ground-truth recordings: SUMO drives every vehicle, libsumo (in-process) reads every step.

Every vehicle is followed from its departure, so ``speed`` and ``accel`` (causal differences
of positions, DESIGN.md section 2) are defined on its first row in the study area; rows are
kept from the step its front enters the study square until the step before it leaves.
After the demand horizon the run goes on until every vehicle has left the network (at most
:data:`DRAIN_CAP_S` more seconds), so each recorded vehicle's trajectory is complete.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence

import libsumo
import numpy as np
import pandas as pd
from tqdm import tqdm

from .intersection_map import IntersectionMap
from .recording import COLUMNS, annotate, code_version, compress_timeline
from .scenario import STEP_LENGTH, TLS_ID, Scenario

#: Seconds the run may go on after the demand horizon for the last vehicles to leave.
DRAIN_CAP_S = 600.0

_TRACKED = (libsumo.constants.VAR_POSITION, libsumo.constants.VAR_ANGLE)
#: SUMO's own values, read only for the cross-checks of the tests (``diagnostics=True``).
_DIAGNOSTIC = (libsumo.constants.VAR_SPEED, libsumo.constants.VAR_ACCELERATION,
               libsumo.constants.VAR_LANE_ID, libsumo.constants.VAR_LANEPOSITION_LAT)
DIAGNOSTIC_COLUMNS = ("sumo_speed", "sumo_accel", "sumo_lane_id", "sumo_lateral")


def _cumany_by_group(flag: np.ndarray, group_start: np.ndarray) -> np.ndarray:
    """Running OR of ``flag`` within groups of consecutive rows (``group_start`` marks firsts)."""
    csum = np.cumsum(flag)
    first = np.flatnonzero(group_start)
    gid = np.cumsum(group_start) - 1
    base = (csum - flag)[first][gid]
    return (csum - base) > 0


def kinematics(x: np.ndarray, y: np.ndarray, group_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Causal speed and acceleration from positions sorted by vehicle then step.

    ``speed[k] = |p[k] - p[k-1]| / dt`` and ``accel[k] = (speed[k] - speed[k-1]) / dt``; both are
    0 where the vehicle has no earlier position (its first one, and its second for ``accel``).
    """
    speed = np.r_[0.0, np.hypot(np.diff(x), np.diff(y)) / STEP_LENGTH]
    speed[group_start] = 0.0
    accel = np.r_[0.0, np.diff(speed) / STEP_LENGTH]
    second = np.r_[False, group_start[:-1]]
    accel[group_start | second] = 0.0
    return speed, accel


def record_ground_truth(scenario: Scenario, imap: IntersectionMap | None = None,
                        progress: bool = True, diagnostics: bool = False,
                        extra_options: Sequence[str] = ()) -> tuple[pd.DataFrame, dict]:
    """Run SUMO on ``scenario`` and return the Recording table and its sidecar metadata.

    With ``diagnostics`` the table also holds SUMO's own speed, acceleration, lane and lateral
    offset (columns :data:`DIAGNOSTIC_COLUMNS`), which the writer drops. ``extra_options`` are
    appended to SUMO's command line (measurement devices such as SSM).
    """
    imap = imap or IntersectionMap()
    variables = _TRACKED + (_DIAGNOSTIC if diagnostics else ())
    command = [*scenario.sumo_command(), *extra_options]
    libsumo.start(command)
    vehicle_index: dict[str, int] = {}
    movements: list[tuple[str, str]] = []
    rows: list[tuple] = []
    timeline_steps: list[int] = []
    timeline_states: list[str] = []
    horizon_steps = int(round(scenario.duration / STEP_LENGTH))
    cap_steps = int(round((scenario.duration + DRAIN_CAP_S) / STEP_LENGTH))
    bar = tqdm(total=horizon_steps, unit="step", disable=not progress, mininterval=1.0,
               desc=f"SUMO seed {scenario.seed}")
    try:
        if libsumo.trafficlight.getProgram(TLS_ID) != scenario.plan.program_id:
            raise RuntimeError(f"SUMO did not activate plan {scenario.plan.program_id!r}")
        step = 0
        while step < horizon_steps or (libsumo.simulation.getMinExpectedNumber() > 0
                                       and step < cap_steps):
            libsumo.simulationStep()
            step = int(round(libsumo.simulation.getTime() / STEP_LENGTH))
            for vid in libsumo.simulation.getDepartedIDList():
                libsumo.vehicle.subscribe(vid, variables)
                vehicle_index[vid] = len(movements)
                movements.append(imap.movement_of_route(libsumo.vehicle.getRoute(vid)))
            state = libsumo.trafficlight.getRedYellowGreenState(TLS_ID)
            if not timeline_states or timeline_states[-1] != state:
                timeline_steps.append(step)
                timeline_states.append(state)
            for vid, values in libsumo.vehicle.getAllSubscriptionResults().items():
                rows.append((vehicle_index[vid], step, *values[_TRACKED[0]],
                             *(values[v] for v in variables[1:])))
            if step <= horizon_steps:
                bar.update(1)
        still_running = list(libsumo.vehicle.getIDList())
    finally:
        bar.close()
        libsumo.close()

    timeline = compress_timeline(np.array(timeline_steps), timeline_states)
    frame = _to_recording(rows, list(vehicle_index), movements, imap, timeline, diagnostics)
    ids = list(vehicle_index)
    recorded = set(frame["vehicle_id"].unique())
    metadata = {
        "kind": "ground_truth",
        "scenario": scenario.to_json(),
        "driver": "sumo",
        "checkpoint_sha256": None,
        "code_version": code_version(),
        "created_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "end_time_s": round(step * STEP_LENGTH, 6),
        "signal_timeline": timeline,
        "vehicles": {
            "inserted": len(ids),
            "recorded": len(recorded),
            "never_in_study_area": sorted(set(ids) - recorded),
            "still_in_network_at_end": sorted(still_running),
        },
    }
    return frame, metadata


def _to_recording(rows: list[tuple], ids: list[str], movements: list[tuple[str, str]],
                  imap: IntersectionMap, timeline: list[list], diagnostics: bool) -> pd.DataFrame:
    names = ["vidx", "step", "x", "y", "angle"] + (
        ["sumo_speed", "sumo_accel", "sumo_lane_id", "sumo_lateral"] if diagnostics else [])
    raw = pd.DataFrame.from_records(rows, columns=names)
    raw = raw.sort_values(["vidx", "step"], kind="stable").reset_index(drop=True)
    vidx = raw["vidx"].to_numpy()
    start = np.r_[True, vidx[1:] != vidx[:-1]]
    if (np.diff(raw["step"].to_numpy())[~start[1:]] != 1).any():
        raise RuntimeError("SUMO skipped steps of a vehicle (teleport?): cannot record it")
    x, y = raw["x"].to_numpy(), raw["y"].to_numpy()
    speed, accel = kinematics(x, y, start)
    inside = imap.in_study_area(np.column_stack([x, y]))
    entered = _cumany_by_group(inside, start)
    gone = _cumany_by_group(entered & ~inside, start)
    keep = entered & ~gone

    approach = np.array([m[0] for m in movements], dtype=object)
    maneuver = np.array([m[1] for m in movements], dtype=object)
    heading = np.angle(np.exp(1j * np.radians(90.0 - raw["angle"].to_numpy())))
    frame = pd.DataFrame({
        "step": raw["step"].to_numpy(np.int64),
        "time": np.round(raw["step"].to_numpy() * STEP_LENGTH, 6),
        "vehicle_id": np.array(ids, dtype=object)[vidx],
        "x": x, "y": y, "heading": heading, "speed": speed, "accel": accel,
        "approach": approach[vidx], "maneuver": maneuver[vidx],
        "controller": "sumo",
        **{c: raw[c].to_numpy() for c in DIAGNOSTIC_COLUMNS if diagnostics},
    })[keep].reset_index(drop=True)
    frame = annotate(frame, imap, timeline)
    columns = [*COLUMNS, *(DIAGNOSTIC_COLUMNS if diagnostics else ())]
    return frame[columns].sort_values(["step", "vehicle_id"], kind="stable").reset_index(drop=True)
