"""Traffic-engineering metrics per trajectory cluster (paper section VI.A, docs/DESIGN.md section 8).

(Recording, IntersectionMap) -> the per-row view every metric takes (:func:`rows_of`) -> one row
per vehicle with its cluster and events (:func:`vehicle_metrics`) -> one row per cluster with
the paper's columns (:func:`cluster_table`). Each per-vehicle flag is one function registered
with :func:`vehicle_flag` (its column and the paper's heading): the tables follow the
registry. Nothing here asks who drove: SUMO, a model and a baseline are judged by the same code
on the same columns. Everything is vectorized over rows (numpy/pandas).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd

from .constants import STEP_LENGTH, VEHICLE_LENGTH, VEHICLE_WIDTH
from .intersection_map import IntersectionMap
from .links import vehicle_links
from .recording import Recording

# ----------------------------------------------------------------------------- thresholds
#: A vehicle is stopped below this speed (m/s), for both stoppage metrics (ref. [Ranjan2025PAKDD]).
STOP_SPEED = 0.5
#: Mid-intersection stoppage: stopped inside the junction polygon for at least this long (s).
MID_INTERSECTION_STOP_S = 1.0
#: Pre-stopbar stoppage: stopped within this distance (m) upstream of the vehicle's stop line ...
PRE_STOPBAR_ZONE_M = 30.0
#: ... with no vehicle within this distance (m, front to front) ahead in its lane ...
PRE_STOPBAR_CLEAR_AHEAD_M = 10.0
#: ... while its link has shown protected green ``G`` for at least this long (s). Waiting at a
#: permissive ``g`` is legitimate yielding and never counted.
PRE_STOPBAR_GREEN_S = 3.0
#: Standard gravity (m/s^2) as the paper uses it: 9.8.
GRAVITY = 9.8
#: Unsafe deceleration: longitudinal acceleration below -0.47 g, the lower bound of "hard"
#: braking in the paper's braking classes (ref. [vehits23]: mild 0.35-0.47 g, hard 0.47-0.62 g,
#: extreme beyond 0.62 g); hard and extreme both count.
UNSAFE_DECEL = 0.47 * GRAVITY
#: Speed and acceleration for braking are judged on centred windows of this length (s): raw
#: 0.1 s differences of SUMO's own positions cross the threshold at lane-change ends and junction
#: entries, where SUMO brakes at most 4.5 m/s^2.
SMOOTHING_WINDOW_S = 1.0
#: Reversing: negative longitudinal speed for more than 10 consecutive frames (the paper).
REVERSING_MIN_FRAMES = 11
#: Time-to-collision threshold (s) of a TTC event.
TTC_THRESHOLD_S = 1.0
#: Resolution (s) of the TTC search over [0, TTC_THRESHOLD_S).
TTC_RESOLUTION_S = 0.05

#: The event counts of the tables, heading -> per-vehicle column: the paper's TTC column, then
#: rear-end TTC events (beyond the paper).
EVENT_COUNTS = {"TTC Events": "ttc_events", "Rear-End TTC Events": "rear_end_ttc_events"}
EVENT_COLUMNS = tuple(EVENT_COUNTS)
_ROWS_PER_S = int(round(1.0 / STEP_LENGTH))


# ----------------------------------------------------------------------------- helpers


def _run_lengths(flag: np.ndarray, group_start: np.ndarray) -> np.ndarray:
    """Length of the run of True that each row belongs to (0 where False), runs cut at groups."""
    flag = np.asarray(flag, dtype=bool)
    boundary = group_start | np.r_[True, flag[1:] != flag[:-1]]
    run_id = np.cumsum(boundary) - 1
    lengths = np.bincount(run_id)[run_id]
    return np.where(flag, lengths, 0)


def _any_by_vehicle(flag: np.ndarray, vehicle_code: np.ndarray, n: int) -> np.ndarray:
    return np.bincount(vehicle_code, weights=flag.astype(np.float64), minlength=n) > 0


@dataclass(frozen=True)
class _Approach:
    """Stop-line frame of an approach: a point on the line, travel direction, left normal."""

    origin: np.ndarray
    forward: np.ndarray
    left: np.ndarray
    lane_labels: tuple[str, ...]
    lane_offsets: np.ndarray  # lateral coordinate of each lane's stop-line centre


def _approach_frames(imap: IntersectionMap) -> dict[str, _Approach]:
    out = {}
    for approach in sorted({link.approach for link in imap.links}):
        lanes = [lane for lane in imap.lanes.values()
                 if lane.kind == "approach" and lane.label.startswith(approach)]
        pts = lanes[0].centre_line.points
        forward = (pts[-1] - pts[-2]) / np.linalg.norm(pts[-1] - pts[-2])
        left = np.array([-forward[1], forward[0]])
        origin = pts[-1]
        centres = np.array([imap.stop_lines[lane.id].mean(axis=0) for lane in lanes])
        out[approach] = _Approach(origin, forward, left, tuple(lane.label for lane in lanes),
                                  (centres - origin) @ left)
    return out


def _green_since(timeline: list[list], n_links: int) -> tuple[np.ndarray, np.ndarray]:
    """Timeline start steps and, per entry and link, the step its current ``G`` run began (-1)."""
    starts = np.array([step for step, _ in timeline], dtype=np.int64)
    since = np.full((len(timeline), n_links), -1, dtype=np.int64)
    for k, (step, state) in enumerate(timeline):
        for link, char in enumerate(state[:n_links]):
            if char == "G":
                since[k, link] = since[k - 1, link] if k and since[k - 1, link] >= 0 else step
    return starts, since


# ----------------------------------------------------------------------------- per vehicle


@dataclass(frozen=True)
class Rows:
    """Per-row quantities every metric shares, for a recording sorted by vehicle then step."""

    recording: Recording  # the source: its sidecar (signal timeline, accounting) and table
    frame: pd.DataFrame  # the table sorted by vehicle then step
    group_start: np.ndarray  # first row of each vehicle
    vehicle_code: np.ndarray  # 0..n_vehicles-1 per row
    link: np.ndarray  # signal link of the row's vehicle (links.vehicle_links)
    reached_exit: np.ndarray
    along: np.ndarray  # signed distance (m) of the front past its approach's stop line
    lateral: np.ndarray  # lateral position (m) in the stop-line frame, left > 0
    signed_speed: np.ndarray  # longitudinal speed (m/s), negative when reversing
    smoothed_accel: np.ndarray  # centred-window longitudinal acceleration (m/s^2), NaN at ends

    @property
    def n_vehicles(self) -> int:
        return int(self.group_start.sum())

    @property
    def timeline(self) -> list[list]:
        return self.recording.timeline

    @cached_property
    def crossing(self) -> np.ndarray:
        """Rows in which the front crosses its approach's stop line (from behind it)."""
        return ~self.group_start & (np.r_[np.nan, self.along[:-1]] < 0.0) & (self.along >= 0.0)

    @cached_property
    def stopped(self) -> np.ndarray:
        return self.frame["speed"].to_numpy() < STOP_SPEED


def rows_of(recording: Recording, imap: IntersectionMap) -> Rows:
    """The shared per-row quantities of a Recording (its table in any row order)."""
    f = recording.frame.sort_values(["vehicle_id", "step"], kind="stable").reset_index(drop=True)
    vid = f["vehicle_id"].to_numpy()
    group_start = np.r_[True, vid[1:] != vid[:-1]] if len(f) else np.zeros(0, dtype=bool)
    vehicle_code = np.cumsum(group_start) - 1
    xy = f[["x", "y"]].to_numpy()
    link, reached_exit = vehicle_links(f, imap)
    along = np.full(len(f), np.nan)
    lateral = np.full(len(f), np.nan)
    approach = f["approach"].to_numpy()
    for name, fr in _approach_frames(imap).items():
        rows = approach == name
        along[rows] = (xy[rows] - fr.origin) @ fr.forward
        lateral[rows] = (xy[rows] - fr.origin) @ fr.left
    signed = _longitudinal_speed(f, xy, f["speed"].to_numpy(), group_start, link, imap)
    return Rows(recording, f, group_start, vehicle_code, link, reached_exit, along, lateral,
                signed, _smoothed_accel(signed, group_start, vehicle_code))


@dataclass(frozen=True)
class VehicleFlag:
    """A per-vehicle metric of the tables: did the vehicle show the event at least once."""

    column: str  # the per-vehicle column (and the paper CSV's)
    title: str  # the tables' heading, the paper's wording
    rows: Callable[[Rows, IntersectionMap], np.ndarray]  # the event, one bool per row


#: Every per-vehicle flag, in the paper's column order (the order they are registered in).
FLAGS: dict[str, VehicleFlag] = {}


def vehicle_flag(column: str, title: str) -> Callable:
    """Register the decorated ``(rows, imap) -> bool per row`` function as a table column."""
    def register(event: Callable[[Rows, IntersectionMap], np.ndarray]) -> Callable:
        FLAGS[column] = VehicleFlag(column, title, event)
        return event
    return register


@vehicle_flag("red_light_violation", "Red Light Violation")
def _red_light(rows: Rows, imap: IntersectionMap) -> np.ndarray:
    """The front crosses its stop line during a step whose state (the state SUMO applies while
    moving the vehicles into that step) is red for the vehicle's link."""
    return rows.crossing & (rows.frame["signal"].to_numpy() == "r")


@vehicle_flag("mid_intersection_stoppage", "Mid-Intersection Stoppage")
def _mid_intersection(rows: Rows, imap: IntersectionMap) -> np.ndarray:
    """Standing inside the junction for :data:`MID_INTERSECTION_STOP_S` or longer."""
    return (_run_lengths(rows.stopped & rows.frame["in_junction"].to_numpy(bool),
                         rows.group_start) >= MID_INTERSECTION_STOP_S * _ROWS_PER_S)


@vehicle_flag("pre_stopbar_stoppage", "Pre-Stopbar Stoppage")
def _pre_stopbar(rows: Rows, imap: IntersectionMap) -> np.ndarray:
    """Standing before the stop line with the way clear on a protected green."""
    f, step, along, lateral, link = (rows.frame, rows.frame["step"].to_numpy(), rows.along,
                                     rows.lateral, rows.link)
    approach, in_junction = f["approach"].to_numpy(), f["in_junction"].to_numpy(bool)
    starts, since = _green_since(rows.timeline, imap.n_links)
    entry = np.clip(np.searchsorted(starts, step, side="right") - 1, 0, None)
    green_from = np.where(link >= 0, since[entry, np.clip(link, 0, None)], -1)
    green_long = (green_from >= 0) & ((step - green_from) * STEP_LENGTH >= PRE_STOPBAR_GREEN_S)
    candidate = (rows.stopped & ~in_junction & (along < 0.0) & (along >= -PRE_STOPBAR_ZONE_M)
                 & green_long)
    candidates = np.flatnonzero(candidate)
    result = np.zeros(len(f), dtype=bool)
    if not len(candidates):
        return result
    half_lane = min(lane.width for lane in imap.lanes.values()) / 2
    cand = pd.DataFrame({"row": candidates, "step": step[candidates],
                         "approach": approach[candidates], "along": along[candidates],
                         "lateral": lateral[candidates],
                         "vehicle_id": f["vehicle_id"].to_numpy()[candidates]})
    others = pd.DataFrame({"step": step, "approach": approach, "o_along": along,
                           "o_lateral": lateral, "o_vehicle": f["vehicle_id"].to_numpy()})
    pairs = cand.merge(others, on=["step", "approach"])
    gap = pairs["o_along"] - pairs["along"]
    blocked = ((pairs["o_vehicle"] != pairs["vehicle_id"]) & (gap > 0.0)
               & (gap <= PRE_STOPBAR_CLEAR_AHEAD_M)
               & ((pairs["o_lateral"] - pairs["lateral"]).abs() < half_lane))
    result[candidates[~np.isin(candidates, pairs.loc[blocked, "row"].to_numpy())]] = True
    return result


@vehicle_flag("unsafe_deceleration", "Unsafe Deceleration")
def _unsafe_deceleration(rows: Rows, imap: IntersectionMap) -> np.ndarray:
    """Smoothed longitudinal deceleration beyond :data:`UNSAFE_DECEL`."""
    return rows.smoothed_accel < -UNSAFE_DECEL


@vehicle_flag("reversing", "Reversing")
def _reversing(rows: Rows, imap: IntersectionMap) -> np.ndarray:
    """Going backwards along the route for :data:`REVERSING_MIN_FRAMES` steps or more."""
    return _run_lengths(rows.signed_speed < 0.0, rows.group_start) >= REVERSING_MIN_FRAMES


#: The tables' flag headings, in the paper's order; then its columns with the event counts.
METRIC_COLUMNS = tuple(flag.title for flag in FLAGS.values())
TABLE_COLUMNS = ("Trajectory Cluster", "Total Count", *METRIC_COLUMNS, *EVENT_COLUMNS)


def vehicle_metrics(rows: Rows, imap: IntersectionMap, events: pd.DataFrame | None = None
                    ) -> pd.DataFrame:
    """One row per vehicle: movement, cluster, stop-line crossing, travel time and its events.

    ``events`` are the recording's :func:`ttc_events`, computed here when not given. Flags
    (:data:`FLAGS`) are booleans (did the vehicle show the event at least once); TTC columns
    count events.
    """
    f, group_start, vehicle_code = rows.frame, rows.group_start, rows.vehicle_code
    ids = f["vehicle_id"].to_numpy()[group_start]
    n = len(ids)
    speed = f["speed"].to_numpy()
    step = f["step"].to_numpy()
    approach = f["approach"].to_numpy()
    maneuver = f["maneuver"].to_numpy()
    along, lateral = rows.along, rows.lateral

    # Cluster: maneuver + the approach lane whose stop line the front crosses first.
    all_cross = np.flatnonzero(rows.crossing)
    _, first = np.unique(vehicle_code[all_cross], return_index=True)
    cross_rows = all_cross[first]
    prev = cross_rows - 1
    t = -along[prev] / (along[cross_rows] - along[prev])
    cross_lat = lateral[prev] + t * (lateral[cross_rows] - lateral[prev])
    cross_label = np.empty(len(cross_rows), dtype=object)
    for name, fr in _approach_frames(imap).items():
        sel = approach[cross_rows] == name
        nearest = np.argmin(np.abs(cross_lat[sel, None] - fr.lane_offsets[None]), axis=1)
        cross_label[sel] = np.array(fr.lane_labels, dtype=object)[nearest]
    stop_line_lane = np.full(n, "", dtype=object)
    stop_line_lane[vehicle_code[cross_rows]] = cross_label
    cross_step = np.full(n, -1, dtype=np.int64)
    cross_step[vehicle_code[cross_rows]] = step[cross_rows]

    if events is None:
        events = ttc_events(rows, imap)
    out = pd.DataFrame({
        "vehicle_id": ids,
        "approach": approach[group_start], "maneuver": maneuver[group_start],
        "controller": f["controller"].to_numpy()[group_start],
        "stop_line_lane": stop_line_lane,
        "cluster": np.where(stop_line_lane != "",
                            maneuver[group_start] + " on " + stop_line_lane, ""),
        "stop_line_step": cross_step,
        "first_step": step[group_start],
        "travel_time_s": np.bincount(vehicle_code, minlength=n) * STEP_LENGTH,
        # distance driven inside the study area (the first row's speed is from before it)
        "distance_m": np.bincount(vehicle_code, weights=speed * STEP_LENGTH, minlength=n)
        - speed[group_start] * STEP_LENGTH,
        **{column: _any_by_vehicle(flag.rows(rows, imap), vehicle_code, n)
           for column, flag in FLAGS.items()},
        "min_smoothed_accel": pd.Series(rows.smoothed_accel).groupby(vehicle_code).min()
        .reindex(range(n)).to_numpy(),
    })
    for kind, column in zip(("crossing", "rear_end"), EVENT_COUNTS.values()):
        ev = events[events["kind"] == kind]
        counts = pd.concat([ev["vehicle_a"], ev["vehicle_b"]]).value_counts()
        out[column] = counts.reindex(out["vehicle_id"]).fillna(0).to_numpy(np.int64)
    return out


def _longitudinal_speed(f, xy, speed, group_start, link, imap) -> np.ndarray:
    """Step length / 0.1 s, negative where the step points against the route's centre line.

    The direction of a vehicle's first row (no earlier position in the recording) is its
    heading; rows of a vehicle that never showed a link count as forward.
    """
    heading = f["heading"].to_numpy()
    direction = np.r_[[[0.0, 0.0]], np.diff(xy, axis=0)]
    first = group_start
    direction[first] = np.column_stack([np.cos(heading[first]), np.sin(heading[first])])
    sign = np.ones(len(f))
    for k, route in enumerate(imap.links):
        rows = np.flatnonzero(link == k)
        if len(rows):
            tangent = route.centre_line.project(xy[rows]).tangent
            sign[rows] = np.where((direction[rows] * tangent).sum(axis=1) < 0.0, -1.0, 1.0)
    return speed * sign


def _smoothed_accel(signed: np.ndarray, group_start: np.ndarray, vehicle_code: np.ndarray
                    ) -> np.ndarray:
    """Change across a centred window of the centred-window mean of the signed speed (m/s^2);
    NaN where a window would leave the vehicle's rows."""
    half = int(round(SMOOTHING_WINDOW_S / STEP_LENGTH / 2))
    index = np.arange(len(signed))
    first = np.flatnonzero(group_start)[vehicle_code]
    last = np.r_[np.flatnonzero(group_start)[1:], len(signed)][vehicle_code] - 1
    csum = np.r_[0.0, np.cumsum(signed)]
    lo, hi = np.clip(index - half, 0, None), np.clip(index + half + 1, None, len(signed))
    mean = (csum[hi] - csum[lo]) / (2 * half + 1)
    mean[(index - half < first) | (index + half > last)] = np.nan
    accel = np.full(len(signed), np.nan)
    ok = (index - half >= first) & (index + half <= last)
    accel[ok] = (mean[np.clip(index + half, None, len(signed) - 1)][ok]
                 - mean[np.clip(index - half, 0, None)][ok]) / SMOOTHING_WINDOW_S
    return accel


# ----------------------------------------------------------------------------- TTC


def boxes_overlap(c1, h1, c2, h2, width: float) -> np.ndarray:
    """Separating-axis test of two sets of VEHICLE_LENGTH x ``width`` boxes (centres, headings).

    In 2-d the four axes are each box's heading and normal; with ``c, s = |cos|, |sin|`` of the
    heading difference the other box's half-extent on them is ``hl*c + hw*s`` (its own
    heading's axis) or ``hl*s + hw*c`` (its normal's).
    """
    hl, hw = VEHICLE_LENGTH / 2, width / 2
    dx, dy = c2[..., 0] - c1[..., 0], c2[..., 1] - c1[..., 1]
    delta = h2 - h1
    c, s = np.abs(np.cos(delta)), np.abs(np.sin(delta))
    cos1, sin1, cos2, sin2 = np.cos(h1), np.sin(h1), np.cos(h2), np.sin(h2)
    along_ext, across_ext = hl * c + hw * s, hl * s + hw * c
    overlap = np.abs(dx * cos1 + dy * sin1) <= hl + along_ext
    overlap &= np.abs(-dx * sin1 + dy * cos1) <= hw + across_ext
    overlap &= np.abs(dx * cos2 + dy * sin2) <= hl + along_ext
    overlap &= np.abs(-dx * sin2 + dy * cos2) <= hw + across_ext
    return overlap


def _along_own_path(rows, tau, xy, heading, speed, arc, vehicle_last):
    """Front position and heading of each row's vehicle ``tau`` s ahead, going on at its current
    speed along the path it actually drove, straight on past its last recorded point."""
    target = arc[rows][:, None] + speed[rows][:, None] * tau[None]  # (pairs, taus)
    last = vehicle_last[rows][:, None]
    beyond = np.clip(target - arc[last], 0.0, None)
    target = np.minimum(target, arc[last])
    j = np.searchsorted(arc, target, side="left")
    j = np.clip(j, 1, len(arc) - 1)
    span = arc[j] - arc[j - 1]
    frac = np.where(span > 0, (target - arc[j - 1]) / np.where(span > 0, span, 1.0), 1.0)
    frac = np.clip(frac, 0.0, 1.0)
    pos = xy[j - 1] + frac[..., None] * (xy[j] - xy[j - 1])
    head = heading[j]
    at_row = target <= arc[rows][:, None]  # standing still: its own row
    pos = np.where(at_row[..., None], xy[rows][:, None], pos)
    head = np.where(at_row, heading[rows][:, None], head)
    hl = heading[last]
    pos = pos + beyond[..., None] * np.stack([np.cos(hl), np.sin(hl)], -1)
    head = np.where(beyond > 0, hl, head)
    return pos, head


def ttc_events(rows: Rows, imap: IntersectionMap, threshold_s: float = TTC_THRESHOLD_S,
               width: float = VEHICLE_WIDTH) -> pd.DataFrame:
    """TTC events of a recording.

    Pairs: vehicles on conflicting movements (links that netconvert's foe matrix makes foes:
    their paths cross or merge in the junction) while at least one of them has not reached its
    exit lane ("crossing"), and a follower with its leader on the same lane ("rear_end").
    TTC = the first time at which their boxes would overlap if each went on at its current speed
    along the path it actually drove. An event is a maximal run of steps with TTC < 1 s for one
    pair. Returns one row per event: ``vehicle_a, vehicle_b, kind, first_step, last_step,
    min_ttc_s``. ``threshold_s`` and the box ``width`` are parameters only for cross-checks
    (e.g. against SUMO's SSM device); the metric uses the module's constants.
    """
    columns = ["vehicle_a", "vehicle_b", "kind", "first_step", "last_step", "min_ttc_s"]
    frame, group_start, vehicle_code = rows.frame, rows.group_start, rows.vehicle_code
    link, reached_exit = rows.link, rows.reached_exit
    vid = frame["vehicle_id"].to_numpy()
    xy = frame[["x", "y"]].to_numpy()
    speed = frame["speed"].to_numpy()
    heading = frame["heading"].to_numpy()
    step_len = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]
    step_len[group_start] = 0.0
    # Arc length along each vehicle's own path, offset per vehicle so one sorted array serves all.
    offset = 1e7 * vehicle_code
    arc = np.cumsum(step_len)
    arc = arc - arc[np.flatnonzero(group_start)][vehicle_code] + offset
    vehicle_last = np.r_[np.flatnonzero(group_start)[1:], len(frame)][vehicle_code] - 1

    at = pd.DataFrame({"row": np.arange(len(frame)), "step": frame["step"].to_numpy()})
    pairs = at.merge(at, on="step", suffixes=("_a", "_b"))
    a, b = pairs["row_a"].to_numpy(), pairs["row_b"].to_numpy()
    keep = vehicle_code[a] < vehicle_code[b]
    a, b = a[keep], b[keep]
    reach = (speed[a] + speed[b]) * threshold_s + np.hypot(VEHICLE_LENGTH, width)
    near = np.hypot(*(xy[a] - xy[b]).T) < reach
    a, b = a[near], b[near]
    la, lb = link[a], link[b]
    foes = imap.foes[np.clip(la, 0, None), np.clip(lb, 0, None)] & (la >= 0) & (lb >= 0)
    crossing = foes & ~(reached_exit[a] & reached_exit[b])
    lane = frame["lane_id"].to_numpy()
    rear_end = ~crossing & (lane[a] == lane[b]) & (lane[a] != "")
    kinds = np.where(crossing, "crossing", np.where(rear_end, "rear_end", ""))
    use = kinds != ""
    a, b, kinds = a[use], b[use], kinds[use]
    if not len(a):
        return pd.DataFrame(columns=columns)

    tau = np.arange(0.0, threshold_s - 1e-9, TTC_RESOLUTION_S)
    ttc = np.full(len(a), np.inf)
    for lo in range(0, len(a), 50_000):
        sa, sb = a[lo:lo + 50_000], b[lo:lo + 50_000]
        pa, ha = _along_own_path(sa, tau, xy, heading, speed, arc, vehicle_last)
        pb, hb = _along_own_path(sb, tau, xy, heading, speed, arc, vehicle_last)
        half = VEHICLE_LENGTH / 2
        ca = pa - half * np.stack([np.cos(ha), np.sin(ha)], -1)  # box centre behind the front
        cb = pb - half * np.stack([np.cos(hb), np.sin(hb)], -1)
        hit = boxes_overlap(ca, ha, cb, hb, width)
        first = np.argmax(hit, axis=1)
        ttc[lo:lo + len(sa)] = np.where(hit.any(axis=1), tau[first], np.inf)
    danger = ttc < threshold_s
    if not danger.any():
        return pd.DataFrame(columns=columns)
    step = frame["step"].to_numpy()
    ev = pd.DataFrame({"vehicle_a": vid[a[danger]], "vehicle_b": vid[b[danger]],
                       "kind": kinds[danger], "step": step[a[danger]], "ttc": ttc[danger]})
    ev = ev.sort_values(["vehicle_a", "vehicle_b", "kind", "step"], kind="stable")
    same_pair = (ev[["vehicle_a", "vehicle_b", "kind"]].shift() == ev[["vehicle_a", "vehicle_b",
                                                                        "kind"]]).all(axis=1)
    new_event = ~(same_pair & (ev["step"].diff() == 1))
    ev["event"] = np.cumsum(new_event.to_numpy())
    return (ev.groupby("event")
            .agg(vehicle_a=("vehicle_a", "first"), vehicle_b=("vehicle_b", "first"),
                 kind=("kind", "first"), first_step=("step", "min"), last_step=("step", "max"),
                 min_ttc_s=("ttc", "min"))
            .reset_index(drop=True)[columns])


# ----------------------------------------------------------------------------- per cluster


def canonical_clusters(imap: IntersectionMap) -> list[str]:
    """The clusters the map allows (maneuver on a lane that serves it), in the paper's order."""
    return sorted({f"{link.maneuver} on {imap.lanes[link.from_lane].label}" for link in imap.links})


def cluster_table(vehicles: pd.DataFrame, imap: IntersectionMap) -> pd.DataFrame:
    """Counts per cluster with the paper's columns, plus ``<column> %`` shares and a Total row.

    Metric columns count vehicles that showed the event (their share of the cluster in the
    ``%`` columns); TTC columns count events, each credited to both vehicles' clusters, so the
    Total is the sum of the cluster rows (as in the paper's tables). Vehicles that never crossed
    their stop line get rows of their own ("L from EB, stop line not reached"), never dropped.
    """
    v = vehicles.copy()
    unreached = v["cluster"] == ""
    v.loc[unreached, "cluster"] = (v.loc[unreached, "maneuver"] + " from "
                                   + v.loc[unreached, "approach"] + ", stop line not reached")
    present = set(v["cluster"])
    order = canonical_clusters(imap)
    order += sorted(present - set(order) - set(v.loc[unreached, "cluster"]))
    order += sorted(set(v.loc[unreached, "cluster"]))
    agg = {"Total Count": ("vehicle_id", "size"),
           **{flag.title: (column, "sum") for column, flag in FLAGS.items()},
           **{title: (column, "sum") for title, column in EVENT_COUNTS.items()}}
    table = v.groupby("cluster").agg(**agg).reindex(order).fillna(0).astype(np.int64)
    table.loc["Total"] = table.sum()
    for c in METRIC_COLUMNS:
        total = table["Total Count"].replace(0, np.nan)
        table[f"{c} %"] = (100.0 * table[c] / total).fillna(0.0).round(1)
    table.index.name = "Trajectory Cluster"
    return table.reset_index()
