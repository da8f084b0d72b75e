"""What a driver is (docs/DESIGN.md section 7): the live scene it sees each step, the Driver
protocol, and the two drivers without parameters (SUMO itself, constant velocity). The learned
driver (:mod:`.model_driver`) and the loop (:mod:`.closed_loop`) both build on this room;
:func:`.drivers.make_driver` builds any driver by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .features import Approaching

#: SUMO drives a vehicle for this many steps inside the study area before the driver takes
#: over (the paper: "starting 20 timesteps"); it is also the history the models need.
WARMUP_STEPS = 20


@dataclass(frozen=True)
class LiveScene:
    """The live state a driver sees at one step: every vehicle inside the study area.

    ``history[i]`` holds vehicle i's last positions inside the study area, oldest first
    (the last one is its position now), NaN where it was not yet inside; ``controlled`` marks
    the vehicles the driver must move, in the order its output must follow. ``approaching``:
    the vehicles SUMO drives towards the study area, given to a driver that reads them
    (``reads_approaching``), else None.
    """

    step: int
    signal_state: str
    vehicle_ids: tuple[str, ...]
    movement: np.ndarray  # (n,) int: imap.movement_code of each vehicle's approach, maneuver
    history: np.ndarray  # (n, history_steps, 2)
    heading: np.ndarray  # (n,) radians
    controlled: np.ndarray  # (n,) bool
    approaching: Approaching | None = None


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
