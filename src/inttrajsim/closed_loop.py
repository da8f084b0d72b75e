"""Simulation-in-the-loop (paper section VI.B, docs/DESIGN.md section 7).

SUMO inserts the demand and runs the signal plan. Each vehicle is driven by SUMO upstream and
for its first :data:`.driver_base.WARMUP_STEPS` steps inside the study area, then by a
:class:`.driver_base.Driver`: every step the driver is shown the scene and gives the next
positions of all driver-controlled vehicles in one batch (a learned driver with plans asks its
model only at its replanning steps, for all vehicles together: :mod:`.model_driver`), and each
next position is appended to the vehicle's own history. The Recording of the run holds the
driver's own positions (never SUMO's) in the same schema as the ground truth.

How SUMO learns where the driver put a vehicle (so that the vehicles SUMO drives react to
it): SUMO keeps its own copy of the vehicle on the vehicle's route, and every step the loop
sets that copy's speed (``vehicle.setSpeed``, speed mode 0: no safe-speed, acceleration or
right-of-way checks) to the one that brings it to the driver's position along the route
(:meth:`.IntersectionMap.route_position`), never below 0. SUMO's copy thus follows the
driver exactly while it goes forward, runs a red light or closes on its leader when the
driver does, and waits where it is while the driver's vehicle goes backwards, until that
vehicle is ahead of it again; lateral offsets are SUMO's own (its lane-change model keeps
the copy on lanes of its route). The loop never teleports a vehicle: an earlier version
placed every vehicle with ``vehicle.moveToXY`` each step, and SUMO 1.28 crashed inside
``simulationStep`` (a segmentation fault) on demands the project had not run before, with
``keepRoute=2`` and the displacement's angle, and still with ``keepRoute=1`` and the lane's
own angle; a replay of the logged positions of such a run crashed at the same step even with
the positions snapped to lane centre lines, and ran to its end with speed control
(docs/robustness.md).

A driver-controlled vehicle leaves when its position leaves the study area (``completed``
when it does so on an exit lane), when it is farther than :data:`OFF_MAP_DISTANCE_M` from
every lane (``off_map``), when it has been driven for :data:`LIFETIME_CAP_S`
(``lifetime_cap``) or when its prediction is NaN or infinite (``invalid_prediction``).
Every inserted vehicle is accounted for in the sidecar. With a :class:`PlacementLog`, every
step's positions are written to a memory-mapped file before SUMO steps, so a watcher can say
what preceded a crash of the process (:func:`.pipeline.run_rollout`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import libsumo
import numba
import numpy as np
import pandas as pd

from .constants import STEP_LENGTH
from .driver_base import WARMUP_STEPS, Driver, LiveScene
from .errors import InputError
from .features import HEADING_MIN_STEP, Approaching
from .intersection_map import STUDY_HALF_WIDTH, IntersectionMap
from .scenario import Scenario
from .recording import Recording
from .sumo_run import RAW_COLUMNS, SumoRun, recording_tables

#: A driver-controlled vehicle farther than this (m) from every lane centre line has left the map.
OFF_MAP_DISTANCE_M = 5.0
#: Longest time (s) a driver may control one vehicle; longer is reported as ``lifetime_cap``
#: (a stalled model must not keep a vehicle in the junction for ever).
LIFETIME_CAP_S = 300.0

_VARIABLES = (libsumo.constants.VAR_POSITION, libsumo.constants.VAR_ANGLE,
              libsumo.constants.VAR_DISTANCE)
#: SUMO's speed mode for a vehicle the driver controls: every check off (safe speed,
#: acceleration and deceleration limits, right of way, red lights), so that SUMO's copy moves
#: exactly as commanded and runs a red or hits a leader when the driver does.
_DRIVER_SPEED_MODE = 0


class PlacementLog:
    """The last placements of a run in a memory-mapped file that outlives a crash of the process.

    A ring of :data:`CAPACITY` rows (step, vehicle id, x, y) and a header with the last step
    placed. The file is mapped shared, so what a step wrote is in the file even if SUMO then
    kills the process (a segmentation fault): the process that watches the run reads it
    (:meth:`read`) and reports the crash with the placements that preceded it.
    """

    CAPACITY = 1 << 20
    ROW = np.dtype([("step", np.int64), ("vehicle_id", "S32"), ("x", np.float64),
                    ("y", np.float64)])

    SIZE = 16 + CAPACITY * ROW.itemsize

    @classmethod
    def reserve(cls, path: str | Path) -> None:
        """Allocate the file's blocks now: a memory map written past a full disk dies of
        SIGBUS, here it is one :class:`InputError` before the run starts."""
        path = Path(path)
        try:
            with open(path, "wb") as f:
                os.posix_fallocate(f.fileno(), 0, cls.SIZE)
        except OSError as exc:
            path.unlink(missing_ok=True)
            raise InputError(f"cannot reserve the rollout's {cls.SIZE / 2**20:.0f} MiB placement "
                             f"log in {path.parent} ({exc.strerror}): free disk space there or "
                             f"choose another --out") from None

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file() or self.path.stat().st_size != self.SIZE:
            self.reserve(self.path)
        self._header = np.memmap(self.path, dtype=np.int64, mode="r+", shape=(2,))
        self._header[:] = (0, -1)  # rows written, last step placed
        self._rows = np.memmap(self.path, dtype=self.ROW, mode="r+", offset=16,
                               shape=(self.CAPACITY,))

    def record(self, step: int, vehicle_ids: list[str], xy: np.ndarray) -> None:
        """The positions the driver gave the vehicles at ``step``, before SUMO is asked."""
        start = int(self._header[0])
        at = (start + np.arange(len(vehicle_ids))) % self.CAPACITY
        self._rows["step"][at] = step
        self._rows["vehicle_id"][at] = [v.encode()[:32] for v in vehicle_ids]
        self._rows["x"][at], self._rows["y"][at] = xy[:, 0], xy[:, 1]
        self._header[:] = (start + len(vehicle_ids), step)

    @classmethod
    def read(cls, path: str | Path) -> tuple[int, pd.DataFrame]:
        """The last step placed (-1 if none) and the rows still in the ring, oldest first."""
        header = np.fromfile(path, dtype=np.int64, count=2)
        rows = np.fromfile(path, dtype=cls.ROW, offset=16)
        written = int(header[0])
        order = (np.arange(max(0, written - cls.CAPACITY), written)) % cls.CAPACITY
        kept = rows[order]
        return int(header[1]), pd.DataFrame({
            "step": kept["step"], "vehicle_id": [v.decode() for v in kept["vehicle_id"]],
            "x": kept["x"], "y": kept["y"]})


@numba.njit
def _append(buffer: np.ndarray, count: np.ndarray, slots: np.ndarray, column: int,
            xy: np.ndarray) -> None:
    """``buffer[slots, column] = buffer[slots, column + steps] = xy; count[slots] += 1``
    (slots distinct; the ring of ``steps`` columns is kept twice, :class:`_Fleet`)."""
    steps = buffer.shape[1] // 2
    for i in range(len(slots)):
        for c in (column, column + steps):
            buffer[slots[i], c, 0], buffer[slots[i], c, 1] = xy[i, 0], xy[i, 1]
        count[slots[i]] += 1


@numba.njit
def _due(slots: np.ndarray, driven: np.ndarray, count: np.ndarray, warmup: int) -> np.ndarray:
    """Where a vehicle not yet driven has been in the study area for ``warmup`` steps."""
    return np.array([i for i in range(len(slots))
                     if not driven[slots[i]] and count[slots[i]] >= warmup], dtype=np.int64)


class _Fleet:
    """The loop's per-vehicle state in arrays, one slot per vehicle inside the study area.

    A slot holds the vehicle's positions there (a circular buffer of ``steps``, written twice
    side by side so that every window is one slice of it), how many it has, its movement code
    and, once the driver controls it, the position and heading the driver gave it, that
    position's distance to the nearest lane centre line and the step the driver took over.
    """

    def __init__(self, steps: int) -> None:
        self.steps = steps
        self.slot: dict[str, int] = {}
        self._free: list[int] = []
        self.buffer = np.empty((0, 2 * steps, 2))
        self.count = np.empty(0, dtype=np.int64)
        self.movement = np.empty(0, dtype=np.int64)
        self.driven = np.empty(0, dtype=bool)
        self.xy = np.empty((0, 2))
        self.heading = np.empty(0)
        self.distance = np.empty(0)
        self.since = np.empty(0, dtype=np.int64)
        self.route_offset = np.empty(0)
        self._grow(64)

    def _grow(self, extra: int) -> None:
        old = len(self.count)
        for name in ("buffer", "count", "movement", "driven", "xy", "heading", "distance",
                     "since", "route_offset"):
            array = getattr(self, name)
            setattr(self, name, np.concatenate([array, np.zeros((extra, *array.shape[1:]),
                                                                dtype=array.dtype)]))
        self._free += range(old + extra - 1, old - 1, -1)

    def lookup(self, vids: list[str]) -> np.ndarray:
        """The slot of each vehicle, -1 where it has none."""
        return np.fromiter(map(self.slot.get, vids, [-1] * len(vids)), np.int64, len(vids))

    def push(self, vids: list[str], slots: np.ndarray, step: int, xy: np.ndarray,
             movement_of: Callable[[str], int]) -> np.ndarray:
        """Append each vehicle's position at ``step``; a vehicle without a slot (-1) gets a
        fresh one. Returns the slots."""
        slots = slots.copy()
        for k in (slots < 0).nonzero()[0]:  # the vehicles entering the study area this step
            if not self._free:
                self._grow(len(self.count))
            slot = self._free.pop()
            self.slot[vids[k]] = slot
            self.buffer[slot], self.count[slot], self.driven[slot] = np.nan, 0, False
            self.movement[slot] = movement_of(vids[k])
            slots[k] = slot
        _append(self.buffer, self.count, slots, step % self.steps,
                np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2))
        return slots

    def drop(self, vid: str) -> None:
        if vid in self.slot:
            self._free.append(self.slot.pop(vid))

    def window(self, slots: np.ndarray, step: int) -> np.ndarray:
        """(n, steps, 2) oldest first, ending at ``step``; NaN before each vehicle's entry.

        The NaN are the buffer's own: a slot is all NaN when a vehicle gets it, and a vehicle
        in the study area is pushed at every step, so the ring's cells it has not yet written
        are the ones before its entry."""
        first = step % self.steps + 1  # the oldest column, in the ring's first copy
        return self.buffer[slots, first:first + self.steps]


class _Stopwatch:
    """Wall time per named part of the loop: each lap is charged to the part it ends. (Wall
    only: a CPU-time clock costs about 1 us a read here, 0.3 s of a paper-scale rollout's four
    laps a step; the benchmark takes the whole loop's CPU time itself.)"""

    def __init__(self, *parts: str) -> None:
        self.totals = dict.fromkeys(parts, 0.0)
        self._last = time.perf_counter()

    def lap(self, part: str) -> None:
        now = time.perf_counter()
        self.totals[part] += now - self._last
        self._last = now


@numba.njit
def _merge(slots: np.ndarray, driven_of: np.ndarray, xy_of: np.ndarray, heading_of: np.ndarray,
           sumo: np.ndarray) -> tuple[np.ndarray, ...]:
    """:meth:`_Loop.observe`'s arrays in one pass (numpy's arithmetic, element by element):
    per vehicle on the network, whether the driver drives it (its slot, -1 for none, is
    driven), its position and heading (the driver's where it drives it, else SUMO's: ``sumo``
    rows x, y, angle in degrees), its angle in SUMO's convention, and whether it is inside the
    study area (:meth:`.IntersectionMap.in_study_area`); and whether any vehicle with a slot
    is outside it."""
    n = len(slots)
    driven = np.zeros(n, dtype=np.bool_)
    xy, heading, angle = np.empty((n, 2)), np.empty(n), np.empty(n)
    inside = np.empty(n, dtype=np.bool_)
    any_left = False
    for i in range(n):
        slot = slots[i]
        if slot >= 0 and driven_of[slot]:
            driven[i] = True
            xy[i, 0], xy[i, 1] = xy_of[slot, 0], xy_of[slot, 1]
            heading[i] = heading_of[slot]
            angle[i] = 90.0 - np.degrees(heading_of[slot])
        else:
            xy[i, 0], xy[i, 1] = sumo[i, 0], sumo[i, 1]
            heading[i] = np.radians(90.0 - sumo[i, 2])
            angle[i] = sumo[i, 2]
        inside[i] = max(abs(xy[i, 0]), abs(xy[i, 1])) <= STUDY_HALF_WIDTH
        any_left |= slot >= 0 and not inside[i]
    return driven, xy, heading, angle, inside, any_left


@numba.njit
def _stalled(slots: np.ndarray, driven_of: np.ndarray, distance_of: np.ndarray,
             since_of: np.ndarray, step: int, lifetime_steps: int) -> np.ndarray:
    """:meth:`_Loop.retire_stalled`'s verdict per scene vehicle: 0 stays, 1 off the map, 2 past
    the lifetime cap."""
    verdict = np.zeros(len(slots), dtype=np.int64)
    for i in range(len(slots)):
        slot = slots[i]
        if driven_of[slot]:
            if distance_of[slot] > OFF_MAP_DISTANCE_M:
                verdict[i] = 1
            elif step - since_of[slot] >= lifetime_steps:
                verdict[i] = 2
    return verdict


@numba.njit
def _moved(own: np.ndarray, nxt: np.ndarray, xy_of: np.ndarray, min_step: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """Each driven vehicle's move from its kept position to ``nxt`` (n, 2), and whether it is
    longer than ``min_step`` (``np.hypot``: libm's, as numpy's is, measured bit for bit)."""
    moved, turned = np.empty((len(own), 2)), np.empty(len(own), dtype=np.bool_)
    for i in range(len(own)):
        moved[i, 0], moved[i, 1] = nxt[i, 0] - xy_of[own[i], 0], nxt[i, 1] - xy_of[own[i], 1]
        turned[i] = np.hypot(moved[i, 0], moved[i, 1]) > min_step
    return moved, turned


@numba.njit
def _follow(own: np.ndarray, nxt: np.ndarray, turned: np.ndarray, direction: np.ndarray,
            distance: np.ndarray, along: np.ndarray, route_distance: np.ndarray,
            xy_of: np.ndarray, heading_of: np.ndarray, distance_of: np.ndarray,
            route_offset_of: np.ndarray) -> np.ndarray:
    """:meth:`_Loop.place` for finite positions in one pass (numpy's arithmetic, element by
    element): keep each driven vehicle's position ``nxt``, its heading (``direction`` of its
    move where it ``turned``, else the one it had) and distance to the nearest lane in its
    slot of ``own``; the speed that brings SUMO's copy to the position's distance ``along``
    its route, never below 0 (``route_distance``: where SUMO has it)."""
    speed = np.empty(len(own))
    for i in range(len(own)):
        slot = own[i]
        xy_of[slot, 0], xy_of[slot, 1] = nxt[i, 0], nxt[i, 1]
        if turned[i]:
            heading_of[slot] = direction[i]
        distance_of[slot] = distance[i]
        v = (along[i] - (route_distance[i] - route_offset_of[slot])) / STEP_LENGTH
        speed[i] = v if v >= 0.0 else 0.0  # np.maximum(v, 0.0), -0.0 included
    return speed


def _raw_frame(steps: list[tuple]) -> pd.DataFrame:
    """The raw rows (:data:`.sumo_run.RAW_COLUMNS`) of the loop's steps, each step given as
    (step, vehicle indices, positions (n, 2), SUMO angles, driven by the driver)."""
    if not steps:
        return pd.DataFrame({name: np.empty(0) for name in RAW_COLUMNS})
    step, vidx, xy, angle, driven = zip(*steps)
    xy = np.concatenate(xy)
    steps_of = np.repeat(np.array(step, dtype=np.int64), [len(v) for v in vidx])
    columns = (np.concatenate(vidx), steps_of, xy[:, 0], xy[:, 1], np.concatenate(angle),
               np.concatenate(driven).astype(np.int64))
    return pd.DataFrame(dict(zip(RAW_COLUMNS, columns)))


def simulate(scenario: Scenario, driver: Driver, imap: IntersectionMap | None = None,
             progress: bool = True, log: PlacementLog | None = None) -> Recording:
    """Run the closed loop and return its Recording; with ``log``, every step's driver
    positions are written there before SUMO steps."""
    loop = _Loop(scenario, driver, imap or IntersectionMap(), progress, log)
    for step, results in loop.run.steps():
        loop.step(step, results)
    return loop.recording()


@dataclass(slots=True)
class _Observed:
    """One step's vehicles on the network: ids, slots (-1: none), where each is (the driver's
    own position for the vehicles it drives, else SUMO's), heading, distance along its route."""

    ids: list[str]
    slots: np.ndarray
    driven: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    route_distance: np.ndarray
    inside: np.ndarray  # in the study area
    any_left: bool  # a vehicle with a slot is outside the study area
    vidx: np.ndarray  # each one's vehicle index (SumoRun.vehicle_index)


class _Approaching:
    """The vehicles on the network that have not entered the study area yet, as the
    Recording's approaching table has them (:func:`.sumo_run.recording_tables`): each one's
    position and causal speed (0 at its first step)."""

    def __init__(self) -> None:
        self.entered = np.zeros(0, dtype=bool)
        self.xy = np.zeros((0, 2))
        self.last_step = np.zeros(0, dtype=np.int64)
        self.speed = np.zeros(0)
        self.now = np.zeros(0, dtype=np.int64)  # the vehicle indices of the last step

    def observe(self, step: int, vidx: np.ndarray, xy: np.ndarray, inside: np.ndarray,
                known: int) -> None:
        """Every vehicle on the network at ``step`` (``known``: vehicles indexed so far)."""
        if known > len(self.entered):
            extra = known - len(self.entered) + 256
            self.entered = np.r_[self.entered, np.zeros(extra, dtype=bool)]
            self.xy = np.r_[self.xy, np.zeros((extra, 2))]
            self.last_step = np.r_[self.last_step, np.full(extra, -2, dtype=np.int64)]
            self.speed = np.r_[self.speed, np.zeros(extra)]
        followed = self.last_step[vidx] == step - 1
        moved = np.hypot(*(xy - self.xy[vidx]).T) / STEP_LENGTH
        self.speed[vidx] = np.where(followed, moved, 0.0)
        self.xy[vidx], self.last_step[vidx] = xy, step
        self.entered[vidx[inside]] = True
        self.now = vidx[~self.entered[vidx]]

    def scene(self, state: str, movement_codes: list[int]) -> Approaching:
        """The approaching vehicles of the last step observed, for the driver's scene."""
        now = self.now
        codes = np.fromiter((movement_codes[k] for k in now.tolist()), np.int64, len(now))
        return Approaching.single(self.xy[now], self.speed[now], codes, state)


class _Loop:
    """The state of one closed-loop run: SUMO, the fleet, who was handed over, how each left,
    and the raw rows of every step."""

    def __init__(self, scenario: Scenario, driver: Driver, imap: IntersectionMap,
                 progress: bool, log: PlacementLog | None) -> None:
        self.imap, self.driver, self.log = imap, driver, log
        self.run = SumoRun(scenario, imap, _VARIABLES, progress, label=driver.name)
        self.fleet = _Fleet(max(driver.history_steps, 2))
        self.handed_over: set[str] = set()  # every vehicle the driver ever controlled
        self.outcome: dict[str, str] = {}
        self.raw: list[tuple] = []  # per step, its raw rows (:func:`_raw_frame`)
        self.lifetime_steps = int(round(LIFETIME_CAP_S / STEP_LENGTH))
        # The vehicles not yet in the study area, for a driver that reads them: whether each
        # (by vehicle index) has entered it, and its last position and step (its speed).
        self.approaching = (_Approaching() if getattr(driver, "reads_approaching", False)
                            else None)
        self.watch = _Stopwatch("sumo", "driver", "bookkeeping")

    def remove(self, vid: str, reason: str) -> None:
        libsumo.vehicle.unsubscribe(vid)  # a removed vehicle's subscription breaks the next step
        libsumo.vehicle.remove(vid)
        self.outcome[vid] = reason
        self.fleet.drop(vid)

    def movement_of(self, vid: str) -> int:
        return self.run.movement_codes[self.run.vehicle_index[vid]]

    def step(self, step: int, results: dict[str, dict]) -> None:
        """One step: record every vehicle, retire those that left, hand over those past their
        warm-up, and move the driver's vehicles to where it puts them."""
        self.watch.lap("sumo")
        seen = self.observe(step, results)
        inside = self.retire_left(seen)
        scene = inside.nonzero()[0]
        scene_ids = [seen.ids[k] for k in scene]
        scene_slots = self.fleet.push(scene_ids, seen.slots[scene], step, seen.xy[scene],
                                      self.movement_of)
        if self.driver.moves_vehicles:
            self.hand_over(step, seen, scene, scene_ids, scene_slots)
        scene, scene_ids, scene_slots = self.retire_stalled(step, scene, scene_ids, scene_slots)
        if not (self.driver.moves_vehicles and scene_ids):  # drivers see every step of a scene
            self.watch.lap("bookkeeping")
            return
        controlled = self.fleet.driven[scene_slots]
        far = None
        if self.approaching is not None:
            far = self.approaching.scene(self.run.signal_state, self.run.movement_codes)
        live = LiveScene(step=step, signal_state=self.run.signal_state,
                         vehicle_ids=tuple(scene_ids), movement=self.fleet.movement[scene_slots],
                         history=self.fleet.window(scene_slots, step),
                         heading=seen.heading[scene], controlled=controlled, approaching=far)
        self.watch.lap("bookkeeping")
        nxt = np.asarray(self.driver.predict(live), dtype=np.float64).reshape(-1, 2)
        self.watch.lap("driver")
        mine = controlled.nonzero()[0]
        if len(nxt) != len(mine):
            raise ValueError(f"driver {self.driver.name} returned {len(nxt)} positions for "
                             f"{len(mine)} controlled vehicles at step {step}")
        self.place(step, nxt, [scene_ids[k] for k in mine], scene_slots[mine],
                   seen.route_distance[scene[mine]])
        if self.run.bar is not None and step % 100 == 0:
            self.run.bar.set_postfix(
                active=len(self.handed_over) - len(self.outcome),
                exited=sum(r == "completed" for r in self.outcome.values()), refresh=False)
        self.watch.lap("bookkeeping")

    def observe(self, step: int, results: dict[str, dict]) -> _Observed:
        """The step's vehicles, at the driver's positions where it drives them; appends the
        step's raw rows."""
        fleet, ids = self.fleet, list(results)
        position, angle_of, distance_of = _VARIABLES
        sumo = np.array([[*r[position], r[angle_of], r[distance_of]] for r in results.values()],
                        dtype=np.float64).reshape(-1, 4)  # x, y, angle, distance along route
        slots = fleet.lookup(ids)
        # the driver's vehicles are where it put them, the others where SUMO has them
        driven, xy, heading, angle, inside, any_left = _merge(slots, fleet.driven, fleet.xy,
                                                              fleet.heading, sumo)
        index = self.run.vehicle_index
        vidx = np.fromiter(map(index.__getitem__, ids), np.int64, len(ids))
        self.raw.append((step, vidx, xy, angle, driven))
        if self.approaching is not None:
            self.approaching.observe(step, vidx, xy, inside, len(index))
        return _Observed(ids, slots, driven, xy, heading, sumo[:, 3], inside, any_left, vidx)

    def retire_left(self, seen: _Observed) -> np.ndarray:
        """Remove the driver's vehicles that left the study area (``completed`` on an exit
        lane); forget the ones SUMO drives on outside it. Returns which are inside."""
        inside = seen.inside
        if not seen.any_left:
            return inside
        outside = ~inside
        left = np.flatnonzero(outside & seen.driven)
        if len(left):
            for k, lane in zip(left, self.imap.match(seen.xy[left]).lane_id):
                on_exit = lane and self.imap.lanes[lane].kind == "exit"
                self.remove(seen.ids[k], "completed" if on_exit else "left_study_area")
        for k in np.flatnonzero(outside & ~seen.driven & (seen.slots >= 0)):
            self.fleet.drop(seen.ids[k])  # SUMO drives it on; no longer in any scene
        return inside

    def hand_over(self, step: int, seen: _Observed, scene: np.ndarray, scene_ids: list[str],
                  scene_slots: np.ndarray) -> None:
        """The driver takes over every vehicle past its warm-up: from now on it is at the
        position the driver gives it."""
        fleet = self.fleet
        new = _due(scene_slots, fleet.driven, fleet.count, WARMUP_STEPS)
        if not len(new):
            return
        taken, at = scene_slots[new], scene[new]
        fleet.driven[taken], fleet.since[taken] = True, step
        fleet.xy[taken], fleet.heading[taken] = seen.xy[at], seen.heading[at]
        fleet.distance[taken], along = self.imap.placements(seen.xy[at], fleet.movement[taken])
        fleet.route_offset[taken] = seen.route_distance[at] - along
        for k in new:  # no safe speed, no limits on acceleration, no right of way
            libsumo.vehicle.setSpeedMode(scene_ids[k], _DRIVER_SPEED_MODE)
        self.handed_over.update(scene_ids[k] for k in new)

    def retire_stalled(self, step: int, scene: np.ndarray, scene_ids: list[str],
                       scene_slots: np.ndarray) -> tuple[np.ndarray, list[str], np.ndarray]:
        """Remove the driver's vehicles off the map or past the lifetime cap; the scene
        without them."""
        fleet = self.fleet
        verdict = _stalled(scene_slots, fleet.driven, fleet.distance, fleet.since, step,
                           self.lifetime_steps)
        gone = verdict.nonzero()[0]
        if not len(gone):
            return scene, scene_ids, scene_slots
        for k in gone:
            self.remove(scene_ids[k], "off_map" if verdict[k] == 1 else "lifetime_cap")
        stay = np.flatnonzero(verdict == 0)
        return scene[stay], [scene_ids[k] for k in stay], scene_slots[stay]

    def place(self, step: int, nxt: np.ndarray, vids: list[str], own: np.ndarray,
              route_distance: np.ndarray) -> None:
        """Keep the driver's next positions of its vehicles ``vids`` (slots ``own``) and set
        SUMO's copies going towards them; a NaN or infinite prediction removes its vehicle."""
        fleet, imap = self.fleet, self.imap
        every = bool(np.isfinite(nxt).all())  # else: which are finite
        finite = None if every else np.isfinite(nxt).all(axis=1)
        # The next step's off-map check (the distance to the nearest lane) and the position
        # along the route, for SUMO's copy, in one compiled pass.
        if every:  # finite, float64 and (from the driver's output) contiguous; codes known
            distance, along = imap.placements(np.ascontiguousarray(nxt), fleet.movement[own],
                                              checked=True)
        else:
            distance, along = np.full(len(nxt), np.inf), np.full(len(nxt), np.nan)
            distance[finite], along[finite] = imap.placements(nxt[finite],
                                                              fleet.movement[own[finite]])
        moved, turned = _moved(own, nxt, fleet.xy, HEADING_MIN_STEP)
        # numpy's arctan2, not libm's (which differs from it in the last bit now and then)
        direction = np.arctan2(moved[:, 1], moved[:, 0])
        if self.log is not None:
            self.log.record(step, vids, nxt)
        # SUMO's copy of each vehicle goes on along its route at the speed that brings it to
        # the driver's position along the route (never backwards; see the module docstring).
        set_speed = libsumo.vehicle.setSpeed
        if every:
            for vid, v in zip(vids, _follow(own, nxt, turned, direction, distance, along,
                                            route_distance, fleet.xy, fleet.heading,
                                            fleet.distance, fleet.route_offset).tolist()):
                set_speed(vid, v)
            return
        speed = iter(_follow(own[finite], nxt[finite], turned[finite], direction[finite],
                             distance[finite], along[finite], route_distance[finite], fleet.xy,
                             fleet.heading, fleet.distance, fleet.route_offset).tolist())
        for vid, ok in zip(vids, finite.tolist()):
            if ok:
                set_speed(vid, next(speed))
            else:
                self.remove(vid, "invalid_prediction")

    def recording(self) -> Recording:
        """The run's Recording, its sidecar with the accounting of every inserted vehicle."""
        run, driver, outcome = self.run, self.driver, self.outcome
        frame, approaching = recording_tables(_raw_frame(self.raw), list(run.vehicle_index),
                                              run.movements, self.imap, run.timeline,
                                              ("sumo", driver.name))
        reasons = sorted(set(outcome.values()) - {"completed"})
        recorded = set(frame["vehicle_id"].unique())
        accounting = {
            "completed": sorted(v for v, r in outcome.items() if r == "completed"),
            "completed_by_sumo": sorted(recorded - self.handed_over - set(run.still_running)),
            "removed": {r: sorted(v for v, why in outcome.items() if why == r)
                        for r in reasons},
            "driven_by_driver": len(self.handed_over),
        }
        loop = {"warmup_steps": WARMUP_STEPS, "lifetime_cap_s": LIFETIME_CAP_S,
                "off_map_distance_m": OFF_MAP_DISTANCE_M,
                "placement": "speed along the route, speed mode 0",
                "timing_s": {k: round(v, 3) for k, v in self.watch.totals.items()}}
        layer = getattr(driver, "keep_clear", None)
        if layer is not None:  # how often the safety layer acted (model_driver.RULES)
            loop["keep_clear_shortened"] = dict(layer.shortened)
        give_way = getattr(driver, "give_way", None)
        if give_way is not None:  # how often the give-way rule held a car (model_driver.RULES)
            loop["give_way_held"] = give_way.held
        meta = run.metadata("rollout" if driver.moves_vehicles else "ground_truth", driver.name,
                            frame, checkpoint_sha256=getattr(driver, "checkpoint_sha256", None),
                            driver_settings=getattr(driver, "settings", None),
                            checkpoint=getattr(driver, "checkpoint", None),
                            recipe=getattr(driver, "recipe", None), loop=loop,
                            vehicles=accounting)
        return Recording(frame, meta, approaching)
