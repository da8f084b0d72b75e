"""Simulation-in-the-loop (paper section VI.B, DESIGN.md section 7).

SUMO inserts the demand and runs the signal plan. Each vehicle is driven by SUMO upstream and
for its first :data:`WARMUP_STEPS` steps inside the study area, then by a :class:`Driver`:
every step all driver-controlled vehicles are predicted in one batch, each next position is
appended to the vehicle's own history and placed in SUMO with ``vehicle.moveToXY(...,
keepRoute=2)`` so that SUMO-driven newcomers react to it. The Recording of the run holds the
driver's own positions (never SUMO's snapped ones) in the same schema as the ground truth.

A driver-controlled vehicle leaves when its position leaves the study area (``completed``
when it does so on an exit lane), when it is farther than :data:`OFF_MAP_DISTANCE_M` from
every lane (``off_map``), when it has been driven for :data:`LIFETIME_CAP_S`
(``lifetime_cap``), when its prediction is NaN or infinite (``invalid_prediction``) or when
SUMO cannot place it (``sumo_cannot_place``). Every inserted vehicle is accounted for in the
sidecar.

A predicted position off every lane (but within :data:`OFF_MAP_DISTANCE_M`) is recorded as the
driver's, but not placed in SUMO: SUMO keeps that vehicle at its last on-lane placement, so
the vehicles SUMO drives react to its last position on the road. SUMO 1.28's ``keepRoute=2``
mapping of such off-road positions crashed ``simulationStep`` (a segfault in _libsumo.so,
reproducible at step 16491 of the earlier model's paper-scale rollout); the sidecar counts the
skipped placements.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import libsumo
import numpy as np
import pandas as pd

from .errors import InputError
from .features import HEADING_MIN_STEP
from .groundtruth import RAW_COLUMNS, SumoRun, to_recording
from .intersection_map import IntersectionMap
from .scenario import STEP_LENGTH, Scenario

#: SUMO drives a vehicle for this many steps inside the study area before the driver takes
#: over (the paper: "starting 20 timesteps"); it is also the history the models need.
WARMUP_STEPS = 20
#: A driver-controlled vehicle farther than this (m) from every lane centre line has left the map.
OFF_MAP_DISTANCE_M = 5.0
#: Longest time (s) a driver may control one vehicle; longer is reported as ``lifetime_cap``
#: (a stalled model must not keep a vehicle in the junction for ever).
LIFETIME_CAP_S = 300.0

_VARIABLES = (libsumo.constants.VAR_POSITION, libsumo.constants.VAR_ANGLE)


@dataclass(frozen=True)
class LiveScene:
    """The live state a driver sees at one step: every vehicle inside the study area.

    ``history[i]`` holds vehicle i's last positions inside the study area, oldest first
    (the last one is its position now), NaN where it was not yet inside; ``controlled`` marks
    the vehicles the driver must move, in the order its output must follow.
    """

    step: int
    signal_state: str
    vehicle_ids: tuple[str, ...]
    movement: np.ndarray  # (n,) int: imap.movement_code of each vehicle's approach, maneuver
    history: np.ndarray  # (n, history_steps, 2)
    heading: np.ndarray  # (n,) radians
    controlled: np.ndarray  # (n,) bool


class Driver(Protocol):
    """Anything that drives: given the scene, the next positions of the controlled vehicles.

    ``predict`` returns an array (n_controlled, 2). A driver with ``moves_vehicles`` False
    never takes a vehicle over: SUMO keeps driving.
    """

    name: str
    history_steps: int
    moves_vehicles: bool

    def predict(self, scene: LiveScene) -> np.ndarray | None: ...


class SumoDriver:
    """SUMO keeps driving: the ground truth through the same loop."""

    name = "sumo"
    history_steps = WARMUP_STEPS
    moves_vehicles = False

    def predict(self, scene: LiveScene) -> np.ndarray | None:
        return None


class ConstantVelocityDriver:
    """Physics baseline with no parameters: the last step's displacement, repeated."""

    name = "constant-velocity"
    history_steps = WARMUP_STEPS
    moves_vehicles = True

    def predict(self, scene: LiveScene) -> np.ndarray:
        last = scene.history[scene.controlled, -1]
        return last + (last - scene.history[scene.controlled, -2])


MODEL_DRIVERS = ("inttrajsim", "earlier")


def make_driver(name: str, checkpoint: str | None = None, sample: bool = False,
                seed: int = 0, imap: IntersectionMap | None = None) -> Driver:
    """The driver called ``name``, its checkpoint loaded and checked before SUMO starts;
    :class:`InputError` for an unknown name, a missing or mismatched checkpoint, or a
    checkpoint given to a driver that takes none."""
    simple = {"sumo": SumoDriver, "constant-velocity": ConstantVelocityDriver}
    if name in simple:
        if checkpoint:
            raise InputError(f"driver {name} takes no --checkpoint: drop it, or use driver "
                             f"inttrajsim or earlier")
        return simple[name]()
    if name in MODEL_DRIVERS:
        if not checkpoint:
            raise InputError(f"driver {name} needs --checkpoint: the best.pt written by "
                             f"`inttrajsim train --model {name}`")
        from .model_driver import ModelDriver

        return ModelDriver(checkpoint, imap or IntersectionMap(), name, sample=sample, seed=seed)
    raise InputError(f"unknown driver {name!r}: use one of "
                     f"{', '.join([*simple, *MODEL_DRIVERS])}")


class _Fleet:
    """The loop's per-vehicle state in arrays, one slot per vehicle inside the study area.

    A slot holds the vehicle's positions there (a circular buffer of ``steps``), how many it
    has, its movement code and, once the driver controls it, the position and heading the
    driver gave it, that position's distance to the nearest lane centre line and the step
    the driver took over.
    """

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.slot: dict[str, int] = {}
        self._free: list[int] = []
        self.buffer = np.empty((0, steps, 2))
        self.count = np.empty(0, dtype=np.int64)
        self.movement = np.empty(0, dtype=np.int64)
        self.driven = np.empty(0, dtype=bool)
        self.xy = np.empty((0, 2))
        self.heading = np.empty(0)
        self.distance = np.empty(0)
        self.since = np.empty(0, dtype=np.int64)
        self._grow(64)

    def _grow(self, extra: int) -> None:
        old = len(self.count)
        for name in ("buffer", "count", "movement", "driven", "xy", "heading", "distance",
                     "since"):
            array = getattr(self, name)
            setattr(self, name, np.concatenate([array, np.zeros((extra, *array.shape[1:]),
                                                                dtype=array.dtype)]))
        self._free += range(old + extra - 1, old - 1, -1)

    def lookup(self, vids: list[str]) -> np.ndarray:
        """The slot of each vehicle, -1 where it has none."""
        get = self.slot.get
        return np.fromiter((get(v, -1) for v in vids), np.int64, len(vids))

    def push(self, vids: list[str], slots: np.ndarray, step: int, xy: np.ndarray,
             movement_of: Callable[[str], int]) -> np.ndarray:
        """Append each vehicle's position at ``step``; a vehicle without a slot (-1) gets a
        fresh one. Returns the slots."""
        slots = slots.copy()
        for k in np.flatnonzero(slots < 0):  # the vehicles entering the study area this step
            if not self._free:
                self._grow(len(self.count))
            slot = self._free.pop()
            self.slot[vids[k]] = slot
            self.buffer[slot], self.count[slot], self.driven[slot] = np.nan, 0, False
            self.movement[slot] = movement_of(vids[k])
            slots[k] = slot
        self.buffer[slots, step % self.steps] = xy
        self.count[slots] += 1
        return slots

    def drop(self, vid: str) -> None:
        if vid in self.slot:
            self._free.append(self.slot.pop(vid))

    def window(self, slots: np.ndarray, step: int) -> np.ndarray:
        """(n, steps, 2) oldest first, ending at ``step``; NaN before each vehicle's entry."""
        order = (step + 1 + np.arange(self.steps)) % self.steps
        out = self.buffer[slots][:, order]
        out[np.arange(self.steps)[None] < (self.steps - self.count[slots])[:, None]] = np.nan
        return out


class _Stopwatch:
    """Wall time per named part of the loop: each lap is charged to the part it ends."""

    def __init__(self, *parts: str) -> None:
        self.totals = dict.fromkeys(parts, 0.0)
        self._last = time.perf_counter()

    def lap(self, part: str) -> None:
        now = time.perf_counter()
        self.totals[part] += now - self._last
        self._last = now


def _raw_frame(steps: list[tuple[np.ndarray, ...]]) -> pd.DataFrame:
    """The raw rows (:data:`.groundtruth.RAW_COLUMNS`) of the loop's steps, each step given as
    its column arrays."""
    columns = zip(*steps) if steps else [[np.empty(0)]] * len(RAW_COLUMNS)
    return pd.DataFrame({name: np.concatenate(parts) for name, parts in zip(RAW_COLUMNS, columns)})


def simulate(scenario: Scenario, driver: Driver, imap: IntersectionMap | None = None,
             progress: bool = True) -> tuple[pd.DataFrame, dict]:
    """Run the closed loop and return the Recording table and its sidecar."""
    imap = imap or IntersectionMap()
    run = SumoRun(scenario, imap, _VARIABLES, progress, label=driver.name)
    controllers = ("sumo", driver.name)
    fleet = _Fleet(max(driver.history_steps, 2))
    handed_over: set[str] = set()  # every vehicle the driver ever controlled
    outcome: dict[str, str] = {}
    raw: list[tuple[np.ndarray, ...]] = []  # per step, the columns of its raw rows
    lifetime_steps = int(round(LIFETIME_CAP_S / STEP_LENGTH))
    driver_moves = driver.moves_vehicles

    def remove(vid: str, reason: str) -> None:
        libsumo.vehicle.unsubscribe(vid)  # a removed vehicle's subscription breaks the next step
        libsumo.vehicle.remove(vid)
        outcome[vid] = reason
        fleet.drop(vid)

    def movement_of(vid: str) -> int:
        return run.movement_codes[run.vehicle_index[vid]]

    skipped_placements = 0
    watch = _Stopwatch("sumo", "driver", "bookkeeping")
    for step, results in run.steps():
        watch.lap("sumo")
        ids = list(results)
        values = [results[v] for v in ids]
        sumo_xy = np.array([r[_VARIABLES[0]] for r in values], dtype=np.float64).reshape(-1, 2)
        sumo_angle = np.array([r[_VARIABLES[1]] for r in values], dtype=np.float64)
        slots = fleet.lookup(ids)
        driven = (slots >= 0) & fleet.driven[slots]  # the driver's vehicles: its own positions
        xy = np.where(driven[:, None], fleet.xy[slots], sumo_xy)
        heading = np.where(driven, fleet.heading[slots], np.radians(90.0 - sumo_angle))
        angle = np.where(driven, 90.0 - np.degrees(fleet.heading[slots]), sumo_angle)
        index = run.vehicle_index
        raw.append((np.fromiter((index[v] for v in ids), np.int64, len(ids)),
                    np.full(len(ids), step), xy[:, 0], xy[:, 1], angle, driven.astype(np.int64)))

        inside = imap.in_study_area(xy)
        left = np.flatnonzero(~inside & driven)  # completed on an exit lane, else left the area
        if len(left):
            for k, lane in zip(left, imap.match(xy[left]).lane_id):
                on_exit = lane and imap.lanes[lane].kind == "exit"
                remove(ids[k], "completed" if on_exit else "left_study_area")
        for k in np.flatnonzero(~inside & ~driven & (slots >= 0)):
            fleet.drop(ids[k])  # SUMO drives it on; no longer in any scene
        scene = np.flatnonzero(inside)
        scene_ids = [ids[k] for k in scene]
        scene_slots = fleet.push(scene_ids, slots[scene], step, xy[scene], movement_of)
        if driver_moves:
            new = np.flatnonzero(~fleet.driven[scene_slots]
                                 & (fleet.count[scene_slots] >= WARMUP_STEPS))
            if len(new):  # handed over: from now on at the position the driver gives it
                taken = scene_slots[new]
                fleet.driven[taken], fleet.since[taken] = True, step
                fleet.xy[taken], fleet.heading[taken] = xy[scene[new]], heading[scene[new]]
                fleet.distance[taken] = imap.nearest_lane(xy[scene[new]])[1]
                handed_over.update(scene_ids[k] for k in new)
        controlled = fleet.driven[scene_slots]
        if controlled.any():
            off = controlled & (fleet.distance[scene_slots] > OFF_MAP_DISTANCE_M)
            capped = controlled & ~off & (step - fleet.since[scene_slots] >= lifetime_steps)
            gone = np.flatnonzero(off | capped)
            for k in gone:
                remove(scene_ids[k], "off_map" if off[k] else "lifetime_cap")
            if len(gone):
                stay = np.flatnonzero(~(off | capped))
                scene, scene_slots, controlled = scene[stay], scene_slots[stay], controlled[stay]
                scene_ids = [scene_ids[k] for k in stay]
        if not (driver_moves and scene_ids):  # drivers see every step of their scenes
            watch.lap("bookkeeping")
            continue
        live = LiveScene(step=step, signal_state=run.signal_state, vehicle_ids=tuple(scene_ids),
                         movement=fleet.movement[scene_slots],
                         history=fleet.window(scene_slots, step), heading=heading[scene],
                         controlled=controlled)
        watch.lap("bookkeeping")
        nxt = np.asarray(driver.predict(live), dtype=np.float64).reshape(-1, 2)
        watch.lap("driver")
        mine = np.flatnonzero(controlled)
        if len(nxt) != len(mine):
            raise ValueError(f"driver {driver.name} returned {len(nxt)} positions for "
                             f"{len(mine)} controlled vehicles at step {step}")
        own = scene_slots[mine]
        finite = np.isfinite(nxt).all(axis=1)
        on_lane = np.zeros(len(nxt), dtype=bool)
        distance = np.full(len(nxt), np.inf)
        lane, distance[finite] = imap.nearest_lane(nxt[finite])  # also the next off-map check
        on_lane[finite] = lane >= 0
        moved = nxt - fleet.xy[own]
        turned = np.hypot(moved[:, 0], moved[:, 1]) > HEADING_MIN_STEP
        new_heading = np.where(turned, np.arctan2(moved[:, 1], moved[:, 0]), fleet.heading[own])
        kept = own[finite]
        fleet.xy[kept], fleet.heading[kept] = nxt[finite], new_heading[finite]
        fleet.distance[kept] = distance[finite]
        # Off every lane: SUMO keeps the vehicle at its last on-lane placement.
        skipped_placements += int((finite & ~on_lane).sum())
        sumo_angle_of = 90.0 - np.degrees(new_heading)
        calls = np.flatnonzero(~finite | on_lane)  # the SUMO calls, in the scene's order
        for i, ok, (x, y), a in zip(calls.tolist(), finite[calls].tolist(), nxt[calls].tolist(),
                                    sumo_angle_of[calls].tolist()):
            vid = scene_ids[mine[i]]
            if not ok:
                remove(vid, "invalid_prediction")
                continue
            try:
                libsumo.vehicle.moveToXY(vid, "", -1, x, y, a, keepRoute=2)
            except libsumo.TraCIException:
                remove(vid, "sumo_cannot_place")
        if run.bar is not None and step % 100 == 0:
            run.bar.set_postfix(active=len(handed_over) - len(outcome), exited=sum(
                r == "completed" for r in outcome.values()), refresh=False)
        watch.lap("bookkeeping")

    frame = to_recording(_raw_frame(raw), list(run.vehicle_index), run.movements, imap,
                         run.timeline, controllers)
    reasons = sorted(set(outcome.values()) - {"completed"})
    recorded = set(frame["vehicle_id"])
    accounting = {
        "completed": sorted(v for v, r in outcome.items() if r == "completed"),
        "completed_by_sumo": sorted(recorded - handed_over - set(run.still_running)),
        "removed": {r: sorted(v for v, why in outcome.items() if why == r) for r in reasons},
        "driven_by_driver": len(handed_over),
    }
    meta = run.metadata("rollout" if driver_moves else "ground_truth", driver.name, frame,
                        checkpoint_sha256=getattr(driver, "checkpoint_sha256", None),
                        driver_settings=getattr(driver, "settings", None),
                        loop={"warmup_steps": WARMUP_STEPS, "lifetime_cap_s": LIFETIME_CAP_S,
                              "off_map_distance_m": OFF_MAP_DISTANCE_M,
                              "placements_skipped_off_lane": skipped_placements,
                              "timing_s": {k: round(v, 3) for k, v in watch.totals.items()}},
                        vehicles=accounting)
    return frame, meta
