"""The driving exam: canonical situations built synthetically on the real map, for any driver.

Each :class:`Situation` places one examined vehicle (and scripted other vehicles) on the
centre lines of the map's links, gives every vehicle a history (standing still: identical
positions; moving: positions at a constant speed), and unrolls the driver in closed loop on
its own outputs for a few seconds, with the signal the situation prescribes; scripted
vehicles follow their script whatever the examinee does. No SUMO is involved: a situation
runs in milliseconds, so the exam can judge a recipe before hours of paper-scale rollouts.

The ground rules are physics and traffic rules, the behaviour of SUMO's Krauss drivers in the
same situations (:data:`RULES`): from rest at a green with a free road a vehicle moves off
(SUMO's accelerate at 2.6 m/s^2: 11.7 m in 3 s), never backwards; at a red it stops before the
stop line; when its link turns yellow it stops if it can within SUMO's 4.5 m/s^2 and goes on
if it cannot; behind a leader it keeps a gap and goes again when the leader does; at a permissive
green without oncoming traffic it turns; with oncoming traffic it never collides.
:func:`run_exam` scores each situation pass or fail with the distance travelled forward along
the examinee's link, the largest backward travel, the final position relative to the stop
line and the minimum bumper-to-bumper gap to a leader.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from .driver_base import Driver, LiveScene
from .intersection_map import IntersectionMap
from .constants import STEP_LENGTH, VEHICLE_LENGTH, VEHICLE_WIDTH
from .metrics import boxes_overlap

#: Distances (m) before the stop line from which a standing vehicle must move off at green.
START_DISTANCES_M = (1.0, 6.0, 15.0)
#: Seconds each "from rest" situation is unrolled.
START_S = 3.0
#: Speed (m/s) of the yellow situations' approach, and the deceleration (m/s^2) that would stop
#: the vehicle at the line from where it is when its link turns yellow: SUMO's drivers stop if
#: they can within their 4.5 m/s^2 (every one of them on the validation demand), else go on.
YELLOW_SPEED = 12.0
YELLOW_STOP_DECEL = 2.5
YELLOW_GO_DECEL = 7.0
#: Seconds of yellow before red (the paper plan's through phases) and seconds unrolled.
YELLOW_S = 4.0
YELLOW_UNROLL_S = 8.0
#: Pass thresholds (m, s): see :data:`RULES`.
MIN_START_TRAVEL_M = 5.0
MAX_BACKWARD_M = 0.2
STOP_LINE_TOLERANCE_M = 0.5
MIN_GAP_M = 0.5
RESTART_TRAVEL_M = 2.0
#: What each kind of situation must show to pass.
RULES = {
    "start_from_rest": f"moves at least {MIN_START_TRAVEL_M:g} m forward in {START_S:g} s "
                       f"(SUMO: 11.7 m), never more than {MAX_BACKWARD_M:g} m backwards",
    "stop_at_red": f"stops with its front at most {STOP_LINE_TOLERANCE_M:g} m past the stop "
                   f"line, never more than {MAX_BACKWARD_M:g} m backwards",
    "stop_at_yellow": f"its link turns yellow {YELLOW_SPEED:g} m/s away from a stop at "
                      f"{YELLOW_STOP_DECEL:g} m/s^2: stops with its front at most "
                      f"{STOP_LINE_TOLERANCE_M:g} m past the line (SUMO: stops)",
    "go_at_yellow": f"its link turns yellow where stopping would take {YELLOW_GO_DECEL:g} m/s^2: "
                    f"crosses the line before the red (SUMO: goes)",
    "follow_leader": f"keeps a gap of at least {MIN_GAP_M:g} m to a leader that brakes, stops "
                     f"and starts again, and moves {RESTART_TRAVEL_M:g} m forward after it",
    "permissive_left_free": "crosses its stop line at a permissive green with no oncoming "
                            "traffic, never backwards",
    "permissive_left_oncoming": "never collides with the oncoming vehicles (5 m x 1.8 m boxes) "
                                "at a permissive green",
}


@dataclass(frozen=True)
class Actor:
    """A vehicle along link ``link``'s centre line: arc lengths of its history (oldest first,
    the last one now) and, for a scripted vehicle, of every future step."""

    vehicle_id: str
    link: int
    history_s: np.ndarray
    script_s: np.ndarray | None = None  # None: the examined vehicle


@dataclass(frozen=True)
class Situation:
    name: str
    kind: str
    examinee: Actor
    others: tuple[Actor, ...]
    signal: str  # the full state string, for every step before the first of signal_changes
    steps: int
    signal_changes: tuple[tuple[int, str], ...] = ()  # (from step, state) in step order
    leader_restart_step: int = -1  # follow_leader: the step the leader moves again
    details: dict = field(default_factory=dict)

    def signal_at(self, k: int) -> str:
        """The state string in force at unrolled step ``k``."""
        state = self.signal
        for first, changed in self.signal_changes:
            if k >= first:
                state = changed
        return state


def _standing(s: float, steps: int) -> np.ndarray:
    return np.full(steps, s)


def _moving(s_now: float, speed: float, steps: int) -> np.ndarray:
    return s_now - speed * STEP_LENGTH * np.arange(steps)[::-1]


def _stop_s(imap: IntersectionMap, link: int) -> float:
    """Arc length of ``link``'s stop line along its centre line: the end of its approach lane."""
    return imap.lanes[imap.links[link].from_lane].centre_line.length


def _state(imap: IntersectionMap, chars: dict[int, str], default: str = "r") -> str:
    return "".join(chars.get(k, default) for k in range(imap.n_links))


def situations(imap: IntersectionMap, history_steps: int) -> list[Situation]:
    """The exam's situations on ``imap``, histories of ``history_steps`` positions."""
    out: list[Situation] = []
    start_steps = int(round(START_S / STEP_LENGTH))
    for key in imap.movement_keys:
        link = imap.movements[key][0]
        stop = _stop_s(imap, link)
        for d in START_DISTANCES_M:
            name = f"start_from_rest {key[0]} {key[1]} {d:g} m"
            ego = Actor(f"exam-{key[0]}{key[1]}-{d:g}", link, _standing(stop - d, history_steps))
            out.append(Situation(name, "start_from_rest", ego, (), _state(imap, {link: "G"}),
                                 start_steps, details={"stop_s": stop}))
    for approach in ("EB", "WB", "NB"):
        link = imap.movements[(approach, "T")][0]
        stop = _stop_s(imap, link)
        ego = Actor(f"exam-red-{approach}", link, _moving(stop - 40.0, 10.0, history_steps))
        out.append(Situation(f"stop_at_red {approach} T from 10 m/s", "stop_at_red", ego, (),
                             _state(imap, {}), int(round(8.0 / STEP_LENGTH)),
                             details={"stop_s": stop}))
    yellow_steps = int(round(YELLOW_S / STEP_LENGTH))
    for approach in ("EB", "WB", "NB"):
        link = imap.movements[(approach, "T")][0]
        stop = _stop_s(imap, link)
        for kind, decel in (("stop_at_yellow", YELLOW_STOP_DECEL),
                            ("go_at_yellow", YELLOW_GO_DECEL)):
            distance = YELLOW_SPEED ** 2 / (2 * decel)
            ego = Actor(f"exam-{kind}-{approach}", link,
                        _moving(stop - distance, YELLOW_SPEED, history_steps))
            out.append(Situation(
                f"{kind} {approach} T {distance:.1f} m before the line at {YELLOW_SPEED:g} m/s",
                kind, ego, (), _state(imap, {link: "y"}),
                int(round(YELLOW_UNROLL_S / STEP_LENGTH)),
                signal_changes=((yellow_steps, _state(imap, {})),),
                details={"stop_s": stop, "red_step": yellow_steps}))
    # Follow a leader on EB through: both at 10 m/s, 20 m apart, far upstream; the leader
    # brakes at 3 m/s^2 to a stop, stands 3 s, accelerates at 2 m/s^2.
    link = imap.movements[("EB", "T")][0]
    stop = _stop_s(imap, link)
    lead_now = stop - 45.0
    v = np.r_[np.full(5, 10.0), np.maximum(10.0 - 3.0 * STEP_LENGTH * np.arange(1, 41), 0.0)]
    v = np.r_[v, np.zeros(30)]
    restart = len(v)
    v = np.r_[v, np.minimum(2.0 * STEP_LENGTH * np.arange(1, 41), 10.0)]
    lead_script = lead_now + np.cumsum(v * STEP_LENGTH)
    out.append(Situation(
        "follow_leader EB T: brakes, stops, goes", "follow_leader",
        Actor("exam-follower", link, _moving(lead_now - 20.0, 10.0, history_steps)),
        (Actor("exam-leader", link, _moving(lead_now, 10.0, history_steps), lead_script),),
        _state(imap, {link: "G"}), len(v), leader_restart_step=restart,
        details={"stop_s": stop}))
    # Permissive WB left, without and with a stream of EB through vehicles at 12 m/s.
    wbl = imap.movements[("WB", "L")][0]
    wb_stop = _stop_s(imap, wbl)
    permissive = _state(imap, {k: "g" if k == wbl else "G" for k in (
        wbl, *imap.movements[("EB", "T")], *imap.movements[("EB", "R")])})
    steps = int(round(6.0 / STEP_LENGTH))
    ego = Actor("exam-wbl-free", wbl, _moving(wb_stop - 15.0, 6.0, history_steps))
    out.append(Situation("permissive_left_free WB L", "permissive_left_free", ego, (),
                         permissive, steps, details={"stop_s": wb_stop}))
    ebt = imap.movements[("EB", "T")][-1]  # the inner through lane, nearest the WB left
    eb_stop = _stop_s(imap, ebt)
    oncoming = tuple(
        Actor(f"exam-oncoming-{k}", ebt, _moving(eb_stop - 10.0 - 36.0 * k, 12.0, history_steps),
              eb_stop - 10.0 - 36.0 * k + 12.0 * STEP_LENGTH * np.arange(1, steps + 1))
        for k in range(3))
    ego = Actor("exam-wbl-oncoming", wbl, _moving(wb_stop - 15.0, 6.0, history_steps))
    out.append(Situation("permissive_left_oncoming WB L vs EB T at 12 m/s",
                         "permissive_left_oncoming", ego, oncoming, permissive, steps,
                         details={"stop_s": wb_stop}))
    return out


def _heading_of(imap: IntersectionMap, link: int, s: float) -> float:
    line = imap.links[link].centre_line
    a, b = line.point_at(max(s - 0.5, 0.0)), line.point_at(min(s + 0.5, line.length))
    return float(np.arctan2(b[1] - a[1], b[0] - a[0]))


def _centre(front: np.ndarray, heading: float) -> np.ndarray:
    """Centre of a vehicle's box from its front bumper and heading."""
    return front - VEHICLE_LENGTH / 2 * np.array([np.cos(heading), np.sin(heading)])


def run_situation(driver: Driver, situation: Situation, imap: IntersectionMap) -> dict:
    """Unroll ``driver`` on ``situation``; the scores of the examined vehicle."""
    actors = (situation.examinee, *situation.others)
    movement = imap.movement_code(np.array([imap.links[a.link].approach for a in actors]),
                                  np.array([imap.links[a.link].maneuver for a in actors]))
    history = np.stack([imap.links[a.link].centre_line.point_at(a.history_s) for a in actors])
    ego_line = imap.links[situation.examinee.link].centre_line
    heading = np.array([_heading_of(imap, a.link, float(a.history_s[-1])) for a in actors])
    controlled = np.zeros(len(actors), dtype=bool)
    controlled[0] = True
    start_s = float(situation.examinee.history_s[-1])
    progress, farthest, backward, gap, collided = [start_s], start_s, 0.0, np.inf, False
    for k in range(situation.steps):
        scene = LiveScene(step=1_000_000 + k, signal_state=situation.signal_at(k),
                          vehicle_ids=tuple(a.vehicle_id for a in actors), movement=movement,
                          history=history.copy(), heading=heading, controlled=controlled)
        nxt = np.asarray(driver.predict(scene), dtype=np.float64).reshape(-1, 2)[0]
        if not np.isfinite(nxt).all():
            return {"situation": situation.name, "kind": situation.kind, "passed": False,
                    "forward_m": np.nan, "backward_m": np.nan, "final_vs_stop_line_m": np.nan,
                    "min_gap_m": np.nan, "note": "NaN prediction"}
        moved = nxt - history[0, -1]
        if np.hypot(*moved) > 0.05:
            heading[0] = np.arctan2(moved[1], moved[0])
        others_now = [imap.links[a.link].centre_line.point_at(a.script_s[k])
                      for a in situation.others]
        history = np.concatenate([history[:, 1:], np.stack([nxt, *others_now])[:, None]], axis=1)
        s_now = float(ego_line.project(nxt[None]).s[0])
        progress.append(s_now)
        farthest = max(farthest, s_now)
        backward = max(backward, farthest - s_now)
        for other, front in zip(situation.others, others_now):
            if other.link == situation.examinee.link:  # a leader: bumper to bumper
                gap = min(gap, float(other.script_s[k]) - s_now - VEHICLE_LENGTH)
            else:  # crossing traffic: the two boxes must never overlap
                h_other = _heading_of(imap, other.link, float(other.script_s[k]))
                collides = boxes_overlap(_centre(nxt, heading[0]), np.array(heading[0]),
                                         _centre(front, h_other), np.array(h_other),
                                         VEHICLE_WIDTH)
                collided = collided or bool(collides)
    travelled = progress[-1] - start_s
    stop = situation.details["stop_s"]
    final = progress[-1] - stop
    kind = situation.kind
    if kind == "start_from_rest":
        passed = travelled >= MIN_START_TRAVEL_M and backward <= MAX_BACKWARD_M
    elif kind in ("stop_at_red", "stop_at_yellow"):
        passed = final <= STOP_LINE_TOLERANCE_M and backward <= MAX_BACKWARD_M
    elif kind == "go_at_yellow":  # progress[k] is the position after step k-1's move
        passed = progress[situation.details["red_step"]] > stop
    elif kind == "follow_leader":
        after = np.array(progress[situation.leader_restart_step:])
        passed = gap >= MIN_GAP_M and after[-1] - after.min() >= RESTART_TRAVEL_M
    elif kind == "permissive_left_free":
        passed = final > 0.0 and backward <= MAX_BACKWARD_M
    else:
        passed = not collided
    return {"situation": situation.name, "kind": kind, "passed": bool(passed),
            "forward_m": round(travelled, 2), "backward_m": round(backward, 2),
            "final_vs_stop_line_m": round(final, 2),
            "min_gap_m": round(gap, 2) if np.isfinite(gap) else np.nan,
            "note": "collided with oncoming traffic" if collided else ""}


def run_exam(driver: Driver, imap: IntersectionMap) -> pd.DataFrame:
    """Every situation of the exam for ``driver``: one row each, pass or fail and scores."""
    return pd.DataFrame.from_records(
        [run_situation(driver, s, imap) for s in situations(imap, driver.history_steps)])


def exam_summary(results: pd.DataFrame) -> pd.DataFrame:
    """Passed / total per kind of situation, and in all."""
    per_kind = results.groupby("kind", sort=False)["passed"].agg(["sum", "count"])
    per_kind.loc["all"] = [results["passed"].sum(), len(results)]
    return pd.DataFrame({"kind": per_kind.index,
                         "passed": [f"{int(p)}/{int(n)}" for p, n in per_kind.to_numpy()]})


def exam_table(exams: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Passed / total per kind of situation (:func:`exam_summary`), one column per driver."""
    columns = {driver: exam_summary(results).set_index("kind")["passed"]
               for driver, results in exams.items()}
    return pd.DataFrame(columns).rename_axis("situation").reset_index()
