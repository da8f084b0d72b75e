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
from dataclasses import dataclass
from typing import Protocol

import libsumo
import numpy as np
import pandas as pd

from .errors import InputError
from .features import HEADING_MIN_STEP
from .groundtruth import SumoRun, to_recording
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


class _History:
    """Circular buffer of the positions inside the study area of every vehicle, one slot each."""

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.buffer = np.full((64, steps, 2), np.nan)
        self.slot: dict[str, int] = {}
        self.count: dict[str, int] = {}
        self._free: list[int] = []

    def push(self, vid: str, step: int, xy: np.ndarray) -> None:
        if vid not in self.slot:
            if not self._free:
                old = len(self.buffer)
                self.buffer = np.concatenate([self.buffer, np.full_like(self.buffer, np.nan)])
                self._free = list(range(len(self.buffer) - 1, old - 1, -1))
            self.slot[vid] = self._free.pop()
            self.buffer[self.slot[vid]] = np.nan
            self.count[vid] = 0
        self.buffer[self.slot[vid], step % self.steps] = xy
        self.count[vid] += 1

    def drop(self, vid: str) -> None:
        if vid in self.slot:
            self._free.append(self.slot.pop(vid))
            del self.count[vid]

    def window(self, vids: list[str], step: int) -> np.ndarray:
        """(n, steps, 2) oldest first, ending at ``step``; NaN before each vehicle's entry."""
        order = (step + 1 + np.arange(self.steps)) % self.steps
        slots = np.array([self.slot[v] for v in vids], dtype=np.int64)
        out = self.buffer[slots][:, order]
        counts = np.array([self.count[v] for v in vids])
        out[np.arange(self.steps)[None] < (self.steps - counts)[:, None]] = np.nan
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


def simulate(scenario: Scenario, driver: Driver, imap: IntersectionMap | None = None,
             progress: bool = True) -> tuple[pd.DataFrame, dict]:
    """Run the closed loop and return the Recording table and its sidecar."""
    imap = imap or IntersectionMap()
    run = SumoRun(scenario, imap, _VARIABLES, progress, label=driver.name)
    controllers = ("sumo", driver.name)
    history = _History(max(driver.history_steps, 2))
    own: dict[str, np.ndarray] = {}  # driver-controlled: position placed in SUMO this step
    own_heading: dict[str, float] = {}
    own_distance: dict[str, float] = {}  # distance of own[vid] to its nearest lane centre line
    controlled_from: dict[str, int] = {}
    outcome: dict[str, str] = {}
    rows: list[tuple] = []
    lifetime_steps = int(round(LIFETIME_CAP_S / STEP_LENGTH))
    driver_moves = driver.moves_vehicles

    def remove(vid: str, reason: str) -> None:
        libsumo.vehicle.unsubscribe(vid)  # a removed vehicle's subscription breaks the next step
        libsumo.vehicle.remove(vid)
        outcome[vid] = reason
        own.pop(vid)
        own_heading.pop(vid)
        own_distance.pop(vid, None)
        history.drop(vid)

    skipped_placements = 0
    watch = _Stopwatch("sumo", "driver", "bookkeeping")
    for step, results in run.steps():
        watch.lap("sumo")
        index = run.vehicle_index
        ids = list(results)
        xy = np.empty((len(ids), 2))
        heading = np.empty(len(ids))
        for k, vid in enumerate(ids):
            if vid in own:
                xy[k], heading[k] = own[vid], own_heading[vid]
                angle = 90.0 - np.degrees(heading[k])
            else:
                xy[k], angle = results[vid][_VARIABLES[0]], results[vid][_VARIABLES[1]]
                heading[k] = np.radians(90.0 - angle)
            rows.append((index[vid], step, xy[k, 0], xy[k, 1], angle, 1 if vid in own else 0))

        inside = imap.in_study_area(xy)
        scene_ids, scene_rows = [], []
        for k, vid in enumerate(ids):
            if inside[k]:
                history.push(vid, step, xy[k])
                scene_ids.append(vid)
                scene_rows.append(k)
            elif vid in own:  # left the study area: completed on an exit lane, else left it
                lane = imap.match(xy[k][None]).lane_id[0]
                on_exit = lane and imap.lanes[lane].kind == "exit"
                remove(vid, "completed" if on_exit else "left_study_area")
            else:
                history.drop(vid)  # SUMO drives it on; no longer in any scene
        if driver_moves:
            for vid, k in zip(scene_ids, scene_rows):
                if vid not in own and history.count[vid] >= WARMUP_STEPS:
                    own[vid], own_heading[vid] = xy[k].copy(), float(heading[k])
                    controlled_from[vid] = step
        controlled_ids = [v for v in scene_ids if v in own]
        if controlled_ids:
            new = [v for v in controlled_ids if v not in own_distance]  # just handed over
            if new:
                own_distance.update(zip(new, imap.match(np.array([own[v] for v in new])).distance))
            far = [own_distance[v] > OFF_MAP_DISTANCE_M for v in controlled_ids]
            for vid, off in zip(controlled_ids, far):
                if off:
                    remove(vid, "off_map")
                elif step - controlled_from[vid] >= lifetime_steps:
                    remove(vid, "lifetime_cap")
            scene_rows = [k for k, v in zip(scene_rows, scene_ids) if v not in outcome]
            scene_ids = [v for v in scene_ids if v not in outcome]
            controlled_ids = [v for v in scene_ids if v in own]
        if not (driver_moves and scene_ids):  # drivers see every step of their scenes
            watch.lap("bookkeeping")
            continue
        scene = LiveScene(step=step, signal_state=run.signal_state,
                          vehicle_ids=tuple(scene_ids),
                          movement=np.array([run.movement_codes[index[v]] for v in scene_ids]),
                          history=history.window(scene_ids, step), heading=heading[scene_rows],
                          controlled=np.array([v in own for v in scene_ids]))
        watch.lap("bookkeeping")
        nxt = np.asarray(driver.predict(scene), dtype=np.float64).reshape(-1, 2)
        watch.lap("driver")
        finite = np.isfinite(nxt).all(axis=1)
        on_lane = np.zeros(len(nxt), dtype=bool)
        distance = np.full(len(nxt), np.inf)
        placed = imap.match(nxt[finite])  # also the next step's off-map check of these positions
        on_lane[finite], distance[finite] = placed.lane_index >= 0, placed.distance
        for vid, p, ok, placeable, dist in zip(controlled_ids, nxt, finite, on_lane, distance):
            if not ok:
                remove(vid, "invalid_prediction")
                continue
            d = p - own[vid]
            if np.hypot(*d) > HEADING_MIN_STEP:
                own_heading[vid] = float(np.arctan2(d[1], d[0]))
            own[vid], own_distance[vid] = p, float(dist)
            if not placeable:  # off every lane: SUMO keeps it at its last on-lane placement
                skipped_placements += 1
                continue
            try:
                libsumo.vehicle.moveToXY(vid, "", -1, float(p[0]), float(p[1]),
                                         90.0 - np.degrees(own_heading[vid]), keepRoute=2)
            except libsumo.TraCIException:
                remove(vid, "sumo_cannot_place")
        if run.bar is not None and step % 100 == 0:
            run.bar.set_postfix(active=len(own), exited=sum(
                r == "completed" for r in outcome.values()), refresh=False)
        watch.lap("bookkeeping")

    frame = to_recording(rows, list(run.vehicle_index), run.movements, imap, run.timeline,
                         controllers)
    reasons = sorted(set(outcome.values()) - {"completed"})
    driven = set(controlled_from)
    recorded = set(frame["vehicle_id"])
    accounting = {
        "completed": sorted(v for v, r in outcome.items() if r == "completed"),
        "completed_by_sumo": sorted(recorded - driven - set(run.still_running)),
        "removed": {r: sorted(v for v, why in outcome.items() if why == r) for r in reasons},
        "driven_by_driver": len(driven),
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
