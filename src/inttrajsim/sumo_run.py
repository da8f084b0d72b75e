"""The SUMO engine shared by the ground truth and the loop: one libsumo run of a scenario
(:class:`SumoRun`), read every step, and the Recording tables it becomes (:func:`recording_tables`).

Every vehicle is followed from its departure, so ``speed`` and ``accel`` (causal differences
of positions, docs/DESIGN.md section 2) are defined on its first row in the study area; rows are
kept from the step its front enters the study square until the step before it leaves.
After the demand horizon the run goes on until every vehicle has left the network (at most
:data:`DRAIN_CAP_S` more seconds), so each recorded vehicle's trajectory is complete.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator, Sequence

import libsumo
import numpy as np
import pandas as pd
from tqdm import tqdm

from .errors import InputError
from .constants import STEP_LENGTH
from .intersection_map import IntersectionMap
from .provenance import code_version
from .recording import COLUMNS, annotate, compress_timeline
from .scenario import TLS_ID, Scenario

#: Seconds the run may go on after the demand horizon for the last vehicles to leave.
DRAIN_CAP_S = 600.0

TRACKED_VARIABLES = (libsumo.constants.VAR_POSITION, libsumo.constants.VAR_ANGLE)
#: SUMO's own values, read only for the cross-checks of the tests (``diagnostics=True``).
DIAGNOSTIC_VARIABLES = (libsumo.constants.VAR_SPEED, libsumo.constants.VAR_ACCELERATION,
               libsumo.constants.VAR_LANE_ID, libsumo.constants.VAR_LANEPOSITION_LAT)
DIAGNOSTIC_COLUMNS = ("sumo_speed", "sumo_accel", "sumo_lane_id", "sumo_lateral")
#: Columns of a run's raw rows (:func:`recording_tables`).
RAW_COLUMNS = ("vidx", "step", "x", "y", "angle", "ctrl")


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


class SumoRun:
    """One in-process SUMO run of a scenario through libsumo.

    :meth:`steps` advances SUMO one 0.1 s step at a time and yields the step and the subscribed
    variables of every vehicle on the network; between two yields the caller may act on the
    simulation (the closed loop places its vehicles). It runs to the demand horizon and then
    until the network is empty (at most :data:`DRAIN_CAP_S` more), and keeps the vehicles'
    movements and the signal timeline.
    """

    def __init__(self, scenario: Scenario, imap: IntersectionMap, variables: Sequence[int],
                 progress: bool = True, extra_options: Sequence[str] = (),
                 label: str = "SUMO") -> None:
        self.scenario, self.imap, self.variables = scenario, imap, tuple(variables)
        self.command = [*scenario.sumo_command(), *extra_options]
        self.progress, self.label = progress, label
        self.vehicle_index: dict[str, int] = {}
        self.movements: list[tuple[str, str]] = []
        #: ``imap.movement_code`` of each vehicle's movement, by vehicle index.
        self.movement_codes: list[int] = []
        self.still_running: list[str] = []
        self.never_inserted: list[str] = []
        self.step = 0
        self._timeline_steps: list[int] = []
        self._timeline_states: list[str] = []
        self.bar: tqdm | None = None

    @property
    def signal_state(self) -> str:
        """The signal state of the current step."""
        return self._timeline_states[-1]

    @property
    def timeline(self) -> list[list]:
        return compress_timeline(np.array(self._timeline_steps), self._timeline_states)

    def steps(self) -> Iterator[tuple[int, dict[str, dict]]]:
        horizon = int(round(self.scenario.duration / STEP_LENGTH))
        cap = int(round((self.scenario.duration + DRAIN_CAP_S) / STEP_LENGTH))
        libsumo.start(self.command)
        self.bar = tqdm(total=horizon, unit="step", disable=not self.progress, mininterval=1.0,
                        desc=f"{self.label} seed {self.scenario.seed}")
        try:
            if libsumo.trafficlight.getProgram(TLS_ID) != self.scenario.plan.program_id:
                raise RuntimeError(f"SUMO did not activate plan {self.scenario.plan.program_id!r}")
            while self.step < horizon or (libsumo.simulation.getMinExpectedNumber() > 0
                                          and self.step < cap):
                libsumo.simulationStep()
                self.step = int(round(libsumo.simulation.getTime() / STEP_LENGTH))
                for vid in libsumo.simulation.getDepartedIDList():
                    libsumo.vehicle.subscribe(vid, self.variables)
                    self.vehicle_index[vid] = len(self.movements)
                    movement = self.imap.movement_of_route(libsumo.vehicle.getRoute(vid))
                    self.movements.append(movement)
                    self.movement_codes.append(self.imap.movement_keys.index(movement))
                state = libsumo.trafficlight.getRedYellowGreenState(TLS_ID)
                if not self._timeline_states or self._timeline_states[-1] != state:
                    self._timeline_steps.append(self.step)
                    self._timeline_states.append(state)
                yield self.step, libsumo.vehicle.getAllSubscriptionResults()
                if self.step <= horizon:
                    self.bar.update(1)
            self.still_running = list(libsumo.vehicle.getIDList())
            # demand SUMO could not insert by the end (its entry lane blocked by a queue)
            self.never_inserted = list(libsumo.simulation.getPendingVehicles())
        finally:
            self.bar.close()
            libsumo.close()

    def metadata(self, kind: str, driver: str, frame: pd.DataFrame, **extra) -> dict:
        """The sidecar of the run's Recording."""
        ids = list(self.vehicle_index)
        recorded = set(frame["vehicle_id"].unique())
        vehicles = extra.pop("vehicles", {})
        return {
            "kind": kind,
            "scenario": self.scenario.to_json(),
            "driver": driver,
            "code_version": code_version(),
            "created_utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "end_time_s": round(self.step * STEP_LENGTH, 6),
            "signal_timeline": self.timeline,
            **extra,
            "vehicles": {
                "inserted": len(ids),
                "recorded": len(recorded),
                # a partition: a vehicle still queued upstream at the end is only "still in"
                "never_in_study_area": sorted(set(ids) - recorded - set(self.still_running)),
                "still_in_network_at_end": sorted(self.still_running),
                "never_inserted": sorted(self.never_inserted),
                **vehicles,
            },
        }


def recording_tables(raw: pd.DataFrame, ids: list[str], movements: list[tuple[str, str]],
                     imap: IntersectionMap, timeline: list[list], controllers: Sequence[str],
                     diagnostics: bool = False) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The Recording table of a SUMO run from its raw per-step rows, and its approaching table
    (:data:`.recording.APPROACHING_SCHEMA`).

    ``raw`` has a row for every vehicle on the network at every step, columns
    :data:`RAW_COLUMNS` (vehicle index, step, x, y, SUMO angle in degrees, controller index)
    and, with ``diagnostics``, :data:`DIAGNOSTIC_COLUMNS`; ``controllers`` names the controller
    indices. Kinematics come from the positions over the whole trajectory; rows are kept from
    the vehicle's entry into the study area until it leaves, and the rows before its entry
    make the approaching table.
    """
    no_vehicle = ("the run recorded no vehicle in the study area (its demand is too short to "
                  "bring one there): pass a longer --duration")
    if raw.empty:
        raise InputError(no_vehicle)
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
    if not keep.any():
        raise InputError(no_vehicle)

    approach = np.array([m[0] for m in movements], dtype=object)
    maneuver = np.array([m[1] for m in movements], dtype=object)
    before = ~entered
    approaching = pd.DataFrame({
        "step": raw["step"].to_numpy(np.int64)[before],
        "vehicle_id": np.array(ids, dtype=object)[vidx[before]],
        "x": x[before], "y": y[before], "speed": speed[before],
        "approach": approach[vidx[before]], "maneuver": maneuver[vidx[before]],
    }).sort_values(["step", "vehicle_id"], kind="stable").reset_index(drop=True)
    heading = np.angle(np.exp(1j * np.radians(90.0 - raw["angle"].to_numpy())))
    frame = pd.DataFrame({
        "step": raw["step"].to_numpy(np.int64),
        "time": np.round(raw["step"].to_numpy() * STEP_LENGTH, 6),
        "vehicle_id": np.array(ids, dtype=object)[vidx],
        "x": x, "y": y, "heading": heading, "speed": speed, "accel": accel,
        "approach": approach[vidx], "maneuver": maneuver[vidx],
        "controller": np.asarray(controllers, dtype=object)[raw["ctrl"].to_numpy()],
        **{c: raw[c].to_numpy() for c in DIAGNOSTIC_COLUMNS if diagnostics},
    })[keep].reset_index(drop=True)
    frame = annotate(frame, imap, timeline)
    columns = [*COLUMNS, *(DIAGNOSTIC_COLUMNS if diagnostics else ())]
    frame = frame[columns].sort_values(["step", "vehicle_id"], kind="stable")
    return frame.reset_index(drop=True), approaching
