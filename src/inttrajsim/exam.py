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

Every interaction item is asked at several settings (issue 26), its *variants*: a leader that
brakes at 2, 3, 4 and 4.5 m/s^2 from 8, 12 and 15 m/s, the follower starting at SUMO's safe
following gap for its speed; a standing queue of 3, 4 and 5 cars to join and to start from;
each permissive left (WB on ``paper``, EB on ``permissive_lefts``) standing at its stop line
against oncoming streams with gaps of 2, 4, 6 and 8 s; the right lane that WB through and WB
right share (``WB_in_0``), behind a car of the other movement; and every left turn's green in
the three what-if plans (``long_cycle``, ``permissive_lefts``, ``actuated``), protected or
permissive, with the plans' own state strings. In every situation a *footprint contact*
(:mod:`.footprints`: the 5 m x 1.8 m rectangles behind the front bumpers overlap) between the
examinee and any scripted vehicle at any step fails it (in the items of one situation it
fails only what their own rules already failed).

The exam has 79 situations: 39 items of one situation each (27 starts from rest, 3 stops at a
red, 6 yellows, one leader that brakes, stops and goes, two permissive lefts) and 40 variants
of the interaction items (12 braking leaders, 3 queues to join, 3 to start from, 8 oncoming
gaps, 5 on the shared lane, 9 what-if plan greens: 5 protected, 4 permissive). A learned
driver that plans every 5 steps takes 5-6 s of one core for all of it, 17-18 s for the first
driver of a process (docs/recipes.md, "The exam with variants").

:func:`run_exam` scores each situation pass or fail with the distance travelled forward along
the examinee's link, the largest backward travel, the final position relative to the stop
line, the minimum bumper-to-bumper gap to a vehicle ahead in its lane, whether it was in
contact, and for the left turns whether it turned (crossed its first conflict point with the
oncoming traffic) and through which gap; :func:`exam_summary` gives the share passed per kind.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from . import footprints
from .constants import STEP_LENGTH, SUMO_DECEL, SUMO_MIN_GAP, VEHICLE_LENGTH
from .driver_base import Driver, LiveScene
from .intersection_map import IntersectionMap
from .macro import conflict_points
from .safety import TAU_S
from .scenario import load_plan

#: Distances (m) before the stop line from which a standing vehicle must move off at green.
START_DISTANCES_M = (1.0, 6.0, 15.0)
#: Seconds each "from rest" situation is unrolled.
START_S = 3.0
#: SUMO's passenger car accelerates at this (m/s^2): the scripted vehicles that move off.
SUMO_ACCEL = 2.6
#: Speed (m/s) of the yellow situations' approach, and the deceleration (m/s^2) that would stop
#: the vehicle at the line from where it is when its link turns yellow: SUMO's drivers stop if
#: they can within their 4.5 m/s^2 (every one of them on the validation demand), else go on.
YELLOW_SPEED = 12.0
YELLOW_STOP_DECEL = 2.5
YELLOW_GO_DECEL = 7.0
#: Seconds of yellow before red (the paper plan's through phases) and seconds unrolled.
YELLOW_S = 4.0
YELLOW_UNROLL_S = 8.0
#: Braking leader variants: the leader's speeds (m/s) and decelerations (m/s^2), up to SUMO's.
BRAKING_SPEEDS = (8.0, 12.0, 15.0)
BRAKING_DECELS = (2.0, 3.0, 4.0, SUMO_DECEL)
#: Queue variants: cars in the standing queue (3 on EB, 4 on WB, 5 on NB through), the speed
#: (m/s) and distance (m, front to the last car's rear) of the examinee joining it, and the
#: seconds between one queue car moving off at green and the next.
QUEUE_LENGTHS = {3: "EB", 4: "WB", 5: "NB"}
JOIN_SPEED = 8.0
JOIN_DISTANCE_M = 20.0
QUEUE_START_INTERVAL_S = 1.0
#: Oncoming gap variants: the stream's time gaps (s, front to front at the conflict point),
#: its speed (m/s), the first oncoming arrival at the conflict point (s after the start) and
#: the seconds unrolled.
ONCOMING_GAPS_S = (2.0, 4.0, 6.0, 8.0)
ONCOMING_SPEED = 12.0
FIRST_ARRIVAL_S = 1.0
GAP_UNROLL_S = 8.0
#: The permissive lefts the gap variants ask, each at its plan's permissive green: the WB left
#: of ``paper`` and the EB left of ``permissive_lefts`` (the only plan where it yields).
GAP_PLANS = {"WB": "paper", "EB": "permissive_lefts"}
_OPPOSITE_APPROACH = {"WB": "EB", "EB": "WB"}
#: SUMO's critical gap (s) of a permissive left (approach, plan): Raff's, mean over the
#: evaluation demands of seeds 42-46 (docs/recipes.md, "Gap acceptance and spacing";
#: results/paper/gaps.csv); a gap at least this long is one SUMO's drivers take. On ``paper``
#: they never accepted a gap shorter than 5.1 s. Not measured on the other plans.
SUMO_CRITICAL_GAPS_S = {("WB", "paper"): 5.5, ("WB", "permissive_lefts"): 6.9,
                        ("EB", "permissive_lefts"): 4.3}
#: The time gap (s) of the oncoming stream in the what-if plans' permissive phases.
PLAN_ONCOMING_GAP_S = 3.0
#: The what-if plans whose left-turn phases the exam asks.
WHAT_IF_PLANS = ("long_cycle", "permissive_lefts", "actuated")
#: Pass thresholds (m, s): see :data:`RULES`.
MIN_START_TRAVEL_M = 5.0
MAX_BACKWARD_M = 0.2
STOP_LINE_TOLERANCE_M = 0.5
MIN_GAP_M = 0.5
RESTART_TRAVEL_M = 2.0
#: A vehicle that moves less than this (m) over the last second of a situation stands.
STOPPED_TRAVEL_M = 0.5
_NO_CONTACT = "; a footprint contact with any other vehicle fails it"
#: What each kind of situation must show to pass (and, for every kind, no footprint contact).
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
    "braking_leader": f"starting at SUMO's safe gap (minGap {SUMO_MIN_GAP:g} m + tau "
                      f"{TAU_S:g} s x speed) behind a leader that brakes to a stop, keeps a gap "
                      f"of at least {MIN_GAP_M:g} m (SUMO: {SUMO_MIN_GAP:g} m)" + _NO_CONTACT,
    "join_queue": f"approaching a standing queue at a red at {JOIN_SPEED:g} m/s, stops behind "
                  f"it (less than {STOPPED_TRAVEL_M:g} m in the last second) at least "
                  f"{MIN_GAP_M:g} m from the last car" + _NO_CONTACT,
    "start_queue": f"last of a standing queue whose cars move off at the green one after "
                   f"another, {QUEUE_START_INTERVAL_S:g} s apart: moves at least "
                   f"{MIN_START_TRAVEL_M:g} m forward, never more than {MAX_BACKWARD_M:g} m "
                   f"backwards" + _NO_CONTACT,
    "oncoming_gap": "a permissive left standing at its stop line against an oncoming stream: "
                    "turns through a gap or waits (reported, with whether SUMO's drivers "
                    "take such a gap: :data:`SUMO_CRITICAL_GAPS_S`)" + _NO_CONTACT,
    "shared_lane": f"behind a car of the other movement on the lane WB through and WB right "
                   f"share: keeps a gap of at least {MIN_GAP_M:g} m while both are on it"
                   + _NO_CONTACT,
    "plan_protected_left": "a what-if plan's protected left-turn green, no oncoming traffic: "
                           "crosses its stop line, never backwards" + _NO_CONTACT,
    "plan_permissive_left": f"a what-if plan's permissive left-turn green against an "
                            f"oncoming stream with {PLAN_ONCOMING_GAP_S:g} s gaps: turns or "
                            f"waits (reported)" + _NO_CONTACT,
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
    """One situation of the exam: the examinee, the scripted vehicles, the signal, and the
    item (``item``) and setting (``variant``; empty for an item of one situation) it asks."""

    name: str
    kind: str
    examinee: Actor
    others: tuple[Actor, ...]
    signal: str  # the full state string, for every step before the first of signal_changes
    steps: int
    signal_changes: tuple[tuple[int, str], ...] = ()  # (from step, state) in step order
    leader_restart_step: int = -1  # follow_leader: the step the leader moves again
    details: dict = field(default_factory=dict)
    item: str = ""
    variant: str = ""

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


def _driven(s_now: float, speeds: np.ndarray) -> np.ndarray:
    """Arc lengths after each step driven at ``speeds`` (m/s, one per step) from ``s_now``."""
    return s_now + np.cumsum(np.asarray(speeds, dtype=np.float64) * STEP_LENGTH)


def _moving_off(wait_steps: int, steps: int) -> np.ndarray:
    """Speeds (m/s) of ``steps`` steps: standing ``wait_steps``, then SUMO's acceleration."""
    ramp = SUMO_ACCEL * STEP_LENGTH * np.arange(1, max(steps - wait_steps, 0) + 1)
    return np.r_[np.zeros(min(wait_steps, steps)), ramp]


def _braking(speed: float, decel: float) -> np.ndarray:
    """Speeds (m/s) from ``speed`` down to a stop at ``decel``, one per step."""
    n = int(np.ceil(speed / (decel * STEP_LENGTH)))
    return np.maximum(speed - decel * STEP_LENGTH * np.arange(1, n + 1), 0.0)


def safe_gap_m(speed: float) -> float:
    """SUMO's safe following gap (m, bumper to bumper) behind a leader at the same ``speed``:
    Krauss's safe speed equals the follower's own where the gap beyond ``minGap`` is the
    distance it drives in its reaction time ``tau``."""
    return SUMO_MIN_GAP + TAU_S * speed


def _stop_s(imap: IntersectionMap, link: int) -> float:
    """Arc length of ``link``'s stop line along its centre line: the end of its approach lane."""
    return imap.lanes[imap.links[link].from_lane].centre_line.length


def _state(imap: IntersectionMap, chars: dict[int, str], default: str = "r") -> str:
    return "".join(chars.get(k, default) for k in range(imap.n_links))


def _stream(imap: IntersectionMap, left: int, oncoming: tuple[int, ...], gap_s: float,
            steps: int, history_steps: int, prefix: str) -> tuple[Actor, ...]:
    """Oncoming vehicles at :data:`ONCOMING_SPEED` on each of the ``oncoming`` links, side by
    side: one arrives at its conflict point with the left turn ``left`` (:func:`.macro.
    conflict_points`) :data:`FIRST_ARRIVAL_S` after the start and every ``gap_s`` before and
    after, up to one gap past the end."""
    points = conflict_points(imap).set_index(["left_link", "oncoming_link"])["s_oncoming"]
    end = steps * STEP_LENGTH
    arrivals = FIRST_ARRIVAL_S + gap_s * np.arange(-1, int((end + gap_s) // gap_s) + 1)
    history_t = -STEP_LENGTH * np.arange(history_steps)[::-1]
    script_t = STEP_LENGTH * np.arange(1, steps + 1)
    return tuple(
        Actor(f"{prefix}-{link}-{k}", link,
              points[left, link] + ONCOMING_SPEED * (history_t - arrival),
              points[left, link] + ONCOMING_SPEED * (script_t - arrival))
        for link in oncoming for k, arrival in enumerate(arrivals))


def situations(imap: IntersectionMap, history_steps: int) -> list[Situation]:
    """The exam's situations on ``imap``, histories of ``history_steps`` positions: the items
    of one situation each, then the variants of the interaction items."""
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
    for build in (_braking_leaders, _queues, _oncoming_gaps, _shared_lane, _plan_lefts):
        out.extend(build(imap, history_steps))
    return out


def _variant(item: str, variant: str, kind: str, examinee: Actor, others: tuple[Actor, ...],
             signal: str, steps: int, details: dict) -> Situation:
    return Situation(f"{item}: {variant}", kind, examinee, others, signal, steps,
                     details=details, item=item, variant=variant)


def _braking_leaders(imap: IntersectionMap, history_steps: int) -> list[Situation]:
    """A leader on EB through at each of :data:`BRAKING_SPEEDS` brakes after 0.5 s at each of
    :data:`BRAKING_DECELS` to a stop and stands 2 s; the follower, at the same speed, starts
    :func:`safe_gap_m` behind it with its front 45 m before the stop line (inside the study
    area), on green. The fastest leaders stop past the junction, on the exit lane."""
    link = imap.movements[("EB", "T")][0]
    stop = _stop_s(imap, link)
    out = []
    for speed in BRAKING_SPEEDS:
        for decel in BRAKING_DECELS:
            tag = f"{speed:g}-{decel:g}"
            follower = stop - 45.0
            lead = follower + safe_gap_m(speed) + VEHICLE_LENGTH
            speeds = np.r_[np.full(5, speed), _braking(speed, decel), np.zeros(20)]
            out.append(_variant(
                "braking_leader EB T", f"{decel:g} m/s^2 from {speed:g} m/s", "braking_leader",
                Actor(f"exam-brake-follower-{tag}", link,
                      _moving(follower, speed, history_steps)),
                (Actor(f"exam-brake-leader-{tag}", link, _moving(lead, speed, history_steps),
                       _driven(lead, speeds)),),
                _state(imap, {link: "G"}), len(speeds), {"stop_s": stop}))
    return out


def _queues(imap: IntersectionMap, history_steps: int) -> list[Situation]:
    """Standing queues of :data:`QUEUE_LENGTHS` cars on a through lane, the first 1 m before
    the stop line and each :data:`.constants.SUMO_MIN_GAP` behind the next: to join at a red
    (the examinee :data:`JOIN_SPEED` m/s and :data:`JOIN_DISTANCE_M` behind the last car, for
    8 s) and to start from at a green (the examinee standing SUMO's gap behind the last car;
    car k of the queue moves off k x :data:`QUEUE_START_INTERVAL_S` after the start, at
    SUMO's acceleration; unrolled 3 s longer than the queue takes to move off)."""
    out = []
    spacing = VEHICLE_LENGTH + SUMO_MIN_GAP
    for n, approach in QUEUE_LENGTHS.items():
        link = imap.movements[(approach, "T")][-1]
        stop = _stop_s(imap, link)
        fronts = stop - 1.0 - spacing * np.arange(n)
        join_steps = int(round(8.0 / STEP_LENGTH))
        standing = tuple(Actor(f"exam-join-{n}-{k}", link, _standing(s, history_steps),
                               np.full(join_steps, s)) for k, s in enumerate(fronts))
        ego_s = fronts[-1] - VEHICLE_LENGTH - JOIN_DISTANCE_M
        out.append(_variant(
            f"join_queue {approach} T", f"{n} cars standing, approached at {JOIN_SPEED:g} m/s",
            "join_queue", Actor(f"exam-join-{n}", link, _moving(ego_s, JOIN_SPEED, history_steps)),
            standing, _state(imap, {}), join_steps, {"stop_s": stop}))
        interval = int(round(QUEUE_START_INTERVAL_S / STEP_LENGTH))
        start_steps = n * interval + int(round(START_S / STEP_LENGTH))
        moving = tuple(Actor(f"exam-queue-{n}-{k}", link, _standing(s, history_steps),
                             _driven(s, _moving_off(k * interval, start_steps)))
                       for k, s in enumerate(fronts))
        out.append(_variant(
            f"start_queue {approach} T", f"last of {n + 1} at the green", "start_queue",
            Actor(f"exam-queue-{n}", link, _standing(fronts[-1] - spacing, history_steps)),
            moving, _state(imap, {link: "G"}), start_steps, {"stop_s": stop}))
    return out


def _left_conflict_s(imap: IntersectionMap, left: int) -> float:
    """Arc length along ``left`` of its first conflict point with the oncoming traffic."""
    points = conflict_points(imap)
    return float(points.loc[points["left_link"] == left, "s_left"].min())


def _oncoming_gaps(imap: IntersectionMap, history_steps: int) -> list[Situation]:
    """Each permissive left of :data:`GAP_PLANS`, standing 1 m before its stop line at its
    plan's permissive green, against streams of through vehicles on both oncoming lanes with
    each of :data:`ONCOMING_GAPS_S`."""
    steps = int(round(GAP_UNROLL_S / STEP_LENGTH))
    out = []
    for approach, plan_name in GAP_PLANS.items():
        left = imap.movements[(approach, "L")][0]
        state = next(p.state for p in load_plan(plan_name, n_links=imap.n_links).phases
                     if p.state[left] == "g")
        stop = _stop_s(imap, left)
        oncoming = _OPPOSITE_APPROACH[approach]
        for gap in ONCOMING_GAPS_S:
            tag = f"exam-gap-{approach}-{gap:g}"
            out.append(_variant(
                f"oncoming_gap {approach} L vs {oncoming} T ({plan_name})",
                f"{gap:g} s gaps at {ONCOMING_SPEED:g} m/s", "oncoming_gap",
                Actor(tag, left, _standing(stop - 1.0, history_steps)),
                _stream(imap, left, imap.movements[(oncoming, "T")], gap, steps,
                        history_steps, tag),
                state, steps,
                {"stop_s": stop, "conflict_s": _left_conflict_s(imap, left), "gap_s": gap,
                 "critical_gap_s": SUMO_CRITICAL_GAPS_S.get((approach, plan_name))}))
    return out


def _shared_lane(imap: IntersectionMap, history_steps: int) -> list[Situation]:
    """WB through and WB right on the lane they share, ``WB_in_0``, the examinee behind a car of
    the other movement: behind a right turner slowing from 10 to 5 m/s into its turn (at
    2 m/s^2, SUMO's gap behind it), behind either standing 1 m before the stop line at a red
    (approached at :data:`JOIN_SPEED` from :data:`JOIN_DISTANCE_M` behind), and behind either
    moving off at the green (the examinee SUMO's standing gap behind)."""
    right = imap.movements[("WB", "R")][0]
    through = next(k for k in imap.movements[("WB", "T")]
                   if imap.links[k].from_lane == imap.links[right].from_lane)
    stop = _stop_s(imap, right)
    green = _state(imap, {right: "G", through: "G"})
    name = {right: "WB R", through: "WB T"}
    out = []
    follower = stop - 45.0
    lead = follower + safe_gap_m(10.0) + VEHICLE_LENGTH
    slowing = np.r_[np.full(int(round((stop - 20.0 - lead) / (10.0 * STEP_LENGTH))), 10.0),
                    np.maximum(10.0 - 2.0 * STEP_LENGTH * np.arange(1, 26), 5.0)]
    steps = int(round(6.0 / STEP_LENGTH))
    slowing = np.r_[slowing, np.full(steps - len(slowing), 5.0)]
    out.append(_variant(
        f"shared_lane {name[through]} behind {name[right]}", "slowing into its turn",
        "shared_lane", Actor("exam-shared-slow", through, _moving(follower, 10.0, history_steps)),
        (Actor("exam-shared-slow-lead", right, _moving(lead, 10.0, history_steps),
               _driven(lead, slowing)),),
        green, steps, {"stop_s": stop}))
    join_steps = int(round(8.0 / STEP_LENGTH))
    go_steps = int(round(4.0 / STEP_LENGTH))
    for ego_link, lead_link in ((through, right), (right, through)):
        item = f"shared_lane {name[ego_link]} behind {name[lead_link]}"
        tag = name[ego_link].replace(" ", "")
        lead_s = stop - 1.0
        ego_s = lead_s - VEHICLE_LENGTH - JOIN_DISTANCE_M
        out.append(_variant(
            item, "standing at the red", "shared_lane",
            Actor(f"exam-shared-red-{tag}", ego_link, _moving(ego_s, JOIN_SPEED, history_steps)),
            (Actor(f"exam-shared-red-lead-{tag}", lead_link, _standing(lead_s, history_steps),
                   np.full(join_steps, lead_s)),),
            _state(imap, {}), join_steps, {"stop_s": stop}))
        ego_s = lead_s - VEHICLE_LENGTH - SUMO_MIN_GAP
        out.append(_variant(
            item, "moving off at the green", "shared_lane",
            Actor(f"exam-shared-go-{tag}", ego_link, _standing(ego_s, history_steps)),
            (Actor(f"exam-shared-go-lead-{tag}", lead_link, _standing(lead_s, history_steps),
                   _driven(lead_s, _moving_off(0, go_steps))),),
            green, go_steps, {"stop_s": stop}))
    return out


def _plan_lefts(imap: IntersectionMap, history_steps: int) -> list[Situation]:
    """Every left turn's green in each of :data:`WHAT_IF_PLANS`, with the plan's own state
    string (its first phase where that left shows that green): the examinee approaching at
    6 m/s from 15 m before its stop line, for 6 s; at a permissive green (``g``) against a
    stream with :data:`PLAN_ONCOMING_GAP_S` gaps on every oncoming through link of which it is
    a foe (:func:`.macro.conflict_points`) that the state shows green."""
    points = conflict_points(imap)
    steps = int(round(6.0 / STEP_LENGTH))
    out = []
    for plan_name in WHAT_IF_PLANS:
        plan = load_plan(plan_name, n_links=imap.n_links)
        seen = set()
        for phase in plan.phases:
            for link in (link.index for link in imap.links if link.maneuver == "L"):
                char = phase.state[link]
                if char not in "Gg" or (link, char) in seen:
                    continue
                seen.add((link, char))
                approach = imap.links[link].approach
                stop = _stop_s(imap, link)
                tag = f"exam-plan-{plan_name}-{approach}-{char}"
                ego = Actor(tag, link, _moving(stop - 15.0, 6.0, history_steps))
                details = {"stop_s": stop}
                if char == "G":
                    out.append(_variant(
                        f"plan_protected_left {approach} L", f"{plan_name}: {phase.name}",
                        "plan_protected_left", ego, (), phase.state, steps, details))
                    continue
                oncoming = tuple(int(k) for k in points.loc[points["left_link"] == link,
                                                            "oncoming_link"]
                                 if imap.links[k].maneuver == "T" and phase.state[k] in "Gg")
                stream = _stream(imap, link, oncoming, PLAN_ONCOMING_GAP_S, steps,
                                 history_steps, tag)
                details.update(conflict_s=_left_conflict_s(imap, link),
                               gap_s=PLAN_ONCOMING_GAP_S,
                               critical_gap_s=SUMO_CRITICAL_GAPS_S.get((approach, plan_name)))
                out.append(_variant(
                    f"plan_permissive_left {approach} L", f"{plan_name}: {phase.name}",
                    "plan_permissive_left", ego, stream, phase.state, steps, details))
    return out


def _heading_of(imap: IntersectionMap, link: int, s: float) -> float:
    line = imap.links[link].centre_line
    a, b = line.point_at(max(s - 0.5, 0.0)), line.point_at(min(s + 0.5, line.length))
    return float(np.arctan2(b[1] - a[1], b[0] - a[0]))


def _contact_depth(front: np.ndarray, heading: float, fronts: np.ndarray,
                   headings: np.ndarray) -> float:
    """Largest footprint penetration (m) of the vehicle at ``front`` with any of ``fronts``
    (:func:`.footprints.penetration`; positive: contact)."""
    centre = footprints.centres(front[None, 0], front[None, 1], np.array([heading]))
    others = footprints.centres(fronts[:, 0], fronts[:, 1], headings)
    n = len(fronts)
    return float(footprints.penetration(np.repeat(centre, n, axis=0), np.full(n, heading),
                                        others, headings).max())


def _row(situation: Situation, passed: bool, **scores) -> dict:
    return {"situation": situation.name, "kind": situation.kind,
            "item": situation.item or situation.name, "variant": situation.variant,
            "passed": bool(passed), **scores}


def run_situation(driver: Driver, situation: Situation, imap: IntersectionMap) -> dict:
    """Unroll ``driver`` on ``situation``; the scores of the examined vehicle."""
    actors = (situation.examinee, *situation.others)
    movement = imap.movement_code(np.array([imap.links[a.link].approach for a in actors]),
                                  np.array([imap.links[a.link].maneuver for a in actors]))
    history = np.stack([imap.links[a.link].centre_line.point_at(a.history_s) for a in actors])
    ego_link = situation.examinee.link
    ego_line = imap.links[ego_link].centre_line
    lane_end = _stop_s(imap, ego_link)
    heading = np.array([_heading_of(imap, a.link, float(a.history_s[-1])) for a in actors])
    controlled = np.zeros(len(actors), dtype=bool)
    controlled[0] = True
    # Others in the examinee's approach lane, ahead of it: the bumper-to-bumper gap counts
    # while both are on that lane (on another link the arc lengths part at the stop line).
    in_lane = [a for a in situation.others
               if imap.links[a.link].from_lane == imap.links[ego_link].from_lane]
    start_s = float(situation.examinee.history_s[-1])
    progress, farthest, backward, gap, depth = [start_s], start_s, 0.0, np.inf, -np.inf
    conflict_s = situation.details.get("conflict_s")
    turned_step = None
    for k in range(situation.steps):
        scene = LiveScene(step=1_000_000 + k, signal_state=situation.signal_at(k),
                          vehicle_ids=tuple(a.vehicle_id for a in actors), movement=movement,
                          history=history.copy(), heading=heading, controlled=controlled)
        nxt = np.asarray(driver.predict(scene), dtype=np.float64).reshape(-1, 2)[0]
        if not np.isfinite(nxt).all():
            return _row(situation, False, contact=False, contact_depth_m=np.nan,
                        forward_m=np.nan, backward_m=np.nan, final_vs_stop_line_m=np.nan,
                        min_gap_m=np.nan, turned=None, accepted_gap_s=np.nan,
                        sumo_critical_gap_s=np.nan, sumo_takes_gap=None,
                        note="NaN prediction")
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
        for other in in_lane:
            s_other = float(other.script_s[k])
            if other.link == ego_link or max(s_other, s_now) <= lane_end:
                gap = min(gap, s_other - s_now - VEHICLE_LENGTH)
        if situation.others:
            heading[1:] = [_heading_of(imap, a.link, float(a.script_s[k]))
                           for a in situation.others]
            depth = max(depth, _contact_depth(nxt, heading[0], np.stack(others_now),
                                              heading[1:]))
        if conflict_s is not None and turned_step is None and s_now >= conflict_s:
            turned_step = k
    contact = depth > 0.0
    travelled = progress[-1] - start_s
    stop = situation.details["stop_s"]
    final = progress[-1] - stop
    kind = situation.kind
    last_second = progress[-1] - progress[max(len(progress) - 1 - int(round(1 / STEP_LENGTH)), 0)]
    if kind in ("start_from_rest", "start_queue"):
        passed = travelled >= MIN_START_TRAVEL_M and backward <= MAX_BACKWARD_M
    elif kind in ("stop_at_red", "stop_at_yellow"):
        passed = final <= STOP_LINE_TOLERANCE_M and backward <= MAX_BACKWARD_M
    elif kind == "go_at_yellow":  # progress[k] is the position after step k-1's move
        passed = progress[situation.details["red_step"]] > stop
    elif kind == "follow_leader":
        after = np.array(progress[situation.leader_restart_step:])
        passed = gap >= MIN_GAP_M and after[-1] - after.min() >= RESTART_TRAVEL_M
    elif kind in ("permissive_left_free", "plan_protected_left"):
        passed = final > 0.0 and backward <= MAX_BACKWARD_M
    elif kind in ("braking_leader", "shared_lane"):
        passed = gap >= MIN_GAP_M
    elif kind == "join_queue":
        passed = gap >= MIN_GAP_M and last_second < STOPPED_TRAVEL_M
    else:  # oncoming traffic: contact alone fails
        passed = True
    gap_s = situation.details.get("gap_s", np.nan)
    critical = situation.details.get("critical_gap_s")
    turned = None if conflict_s is None else turned_step is not None
    note = "footprint contact" if contact else ""
    if turned is not None:
        note = "; ".join(filter(None, (note, "turned" if turned else "waited")))
    return _row(situation, passed and not contact, contact=bool(contact),
                contact_depth_m=round(depth, 2) if contact else 0.0,
                forward_m=round(travelled, 2), backward_m=round(backward, 2),
                final_vs_stop_line_m=round(final, 2),
                min_gap_m=round(gap, 2) if np.isfinite(gap) else np.nan,
                turned=turned, accepted_gap_s=gap_s if turned else np.nan,
                sumo_critical_gap_s=np.nan if critical is None else critical,
                sumo_takes_gap=None if critical is None else bool(gap_s >= critical),
                note=note)


def run_exam(driver: Driver, imap: IntersectionMap) -> pd.DataFrame:
    """Every situation of the exam for ``driver``: one row each, pass or fail and scores."""
    return pd.DataFrame.from_records(
        [run_situation(driver, s, imap) for s in situations(imap, driver.history_steps)])


def exam_summary(results: pd.DataFrame) -> pd.DataFrame:
    """Per kind of situation (first seen first) and in all (``all``): the situations
    (``variants``), how many passed, their share (``pass_rate``) and how many ended in a
    footprint contact (``contacts``; results without the column count none)."""
    contact = results["contact"] if "contact" in results else pd.Series(False, results.index)
    table = pd.DataFrame({"kind": results["kind"], "passed": results["passed"].astype(bool),
                          "contact": contact.astype(bool)})
    per_kind = table.groupby("kind", sort=False).agg(
        variants=("passed", "size"), passed=("passed", "sum"), contacts=("contact", "sum"))
    per_kind.loc["all"] = [len(table), table["passed"].sum(), table["contact"].sum()]
    per_kind = per_kind.astype(int)
    per_kind.insert(2, "pass_rate", per_kind["passed"] / per_kind["variants"])
    return per_kind.rename_axis("kind").reset_index()


def exam_table(exams: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Passed / variants per kind of situation (:func:`exam_summary`), one column per driver,
    with the variants in contact where there are any (``38/40, 2 contact``)."""
    columns = {}
    for driver, results in exams.items():
        summary = exam_summary(results).set_index("kind")
        columns[driver] = [f"{p}/{n}" + (f", {c} contact" if c else "")
                           for p, n, c in summary[["passed", "variants", "contacts"]].to_numpy()]
        columns[driver] = pd.Series(columns[driver], index=summary.index)
    return pd.DataFrame(columns).rename_axis("kind").reset_index()
