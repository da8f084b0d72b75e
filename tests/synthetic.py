"""Synthetic vehicles on the real map, with a known answer for each metric.

A vehicle drives along the centre line of one of the map's links (approach lane, junction,
exit lane) with a prescribed arc length (and optional lateral offset) per 0.1 s step; the
rows then go through the same annotation as SUMO's recordings.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from inttrajsim.sumo_run import kinematics
from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.recording import COLUMNS, Recording, annotate

ALL_RED = "r" * 11


def link_of(imap: IntersectionMap, approach: str, maneuver: str, lane_label: str) -> int:
    lane = imap.approach_lanes[lane_label]
    return next(i for i in imap.movements[(approach, maneuver)] if imap.links[i].from_lane == lane)


def stop_line_s(imap: IntersectionMap, link: int) -> float:
    """Arc length of the stop line along a link's centre line (end of its approach lane)."""
    return imap.lanes[imap.links[link].from_lane].centre_line.length


def constant_speed(s0: float, speed: float, steps: int) -> np.ndarray:
    return s0 + speed * 0.1 * np.arange(steps)


def braking(s0: float, v0: float, decel: float, cruise_steps: int = 20) -> np.ndarray:
    """Cruise at v0, then brake at ``decel`` m/s^2 to a stop, then stand 2 s."""
    v = [v0] * cruise_steps
    while v[-1] > 0:
        v.append(max(v[-1] - decel * 0.1, 0.0))
    v += [0.0] * 20
    return s0 + np.cumsum(np.r_[0.0, np.array(v[1:]) * 0.1])


def vehicle(imap: IntersectionMap, vid: str, link: int, s: np.ndarray, start_step: int = 0,
            lateral: np.ndarray | None = None) -> pd.DataFrame:
    """Rows of one vehicle at arc lengths ``s`` along ``link``'s centre line."""
    route = imap.links[link]
    line = route.centre_line
    s = np.asarray(s, dtype=np.float64)
    pts = line.point_at(s)
    eps = 1e-3
    tangent = line.point_at(np.clip(s + eps, 0, line.length)) - line.point_at(np.clip(s - eps, 0, line.length))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    if lateral is not None:
        pts = pts + np.asarray(lateral)[:, None] * np.column_stack([-tangent[:, 1], tangent[:, 0]])
    # heading: direction of the last displacement longer than 5 cm, kept while standing
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    disp = np.diff(pts, axis=0)
    moved = np.hypot(disp[:, 0], disp[:, 1]) > 0.05
    for k in range(1, len(pts)):
        heading[k] = np.arctan2(disp[k - 1, 1], disp[k - 1, 0]) if moved[k - 1] else heading[k - 1]
    steps = start_step + np.arange(len(s))
    return pd.DataFrame({"step": steps, "time": steps * 0.1, "vehicle_id": vid,
                         "x": pts[:, 0], "y": pts[:, 1], "heading": heading,
                         "approach": route.approach, "maneuver": route.maneuver,
                         "controller": "synthetic"})


def recording(imap: IntersectionMap, vehicles: list[pd.DataFrame],
              timeline: list[list] | None = None) -> tuple[pd.DataFrame, dict]:
    """A Recording (table and a minimal sidecar) from synthetic vehicles."""
    timeline = timeline or [[0, ALL_RED]]
    frame = pd.concat(vehicles, ignore_index=True).sort_values(["vehicle_id", "step"])
    frame = frame.reset_index(drop=True)
    vid = frame["vehicle_id"].to_numpy()
    start = np.r_[True, vid[1:] != vid[:-1]]
    speed, accel = kinematics(frame["x"].to_numpy(), frame["y"].to_numpy(), start)
    # the first row's speed: as if the vehicle came in at the speed of its first step
    speed[start] = speed[np.flatnonzero(start) + 1]
    frame["speed"], frame["accel"] = speed, accel
    frame = annotate(frame, imap, timeline)[list(COLUMNS)]
    meta = {"signal_timeline": timeline, "driver": "synthetic",
            "scenario": {"seed": 0, "duration_s": float(frame["time"].max() + 0.1),
                         "plan": {"name": "synthetic", "cycle_s": 92.0, "offset": 0.0}}}
    return Recording(frame, meta)
