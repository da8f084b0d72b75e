"""Safety layers: ``keep_clear`` keeps a learned driver's cars off the cars they follow,
``give_way`` (:class:`GiveWay`, below) holds them short of a junction conflict where SUMO's
cars would give way.

``keep_clear`` is a named driver rule (:data:`.model_driver.RULES`), reported in the rollout's
sidecar and always shown beside the same model without it (issue 26). Every step, after the
model (and the other rules) gave each controlled vehicle its step, the layer may shorten the
step along its own direction; it never steers and never moves a vehicle farther than its plan.
It acts between vehicles going the same way (headings less than :data:`SAME_WAY_RAD` apart, or
both from one approach: a car turning off the lane it shares with the one behind it): a leader
in the lane, a car merging into the same lane, a turning car whose rear is still in the lane. Of
two such vehicles the one behind is the one whose front is behind along the sum of their
headings (of any two, exactly one).

In three stages, each on the steps the last one left:

1. **SUMO's safe speed.** A follower's step is capped at Krauss's safe speed behind the nearest
   vehicle ahead that its swept width meets (:func:`_safe_steps`; SUMO's passenger car:
   :data:`MIN_GAP_M`, :data:`TAU_S`, :data:`.constants.SUMO_DECEL`), no harder than that
   deceleration, as in SUMO.
2. **Braking ahead of a contact.** A follower whose footprint would touch the other's within
   :data:`LOOKAHEAD_STEPS` at constant velocities brakes this step at SUMO's deceleration.
3. **The backstop.** The step is shortened to the longest of :data:`FRACTIONS` whose footprint
   (:mod:`.footprints`, grown by :data:`MARGIN_M` on every side) stays clear of every vehicle
   going the same way where it is now (the other can always stand there: no cut-in onto a
   follower's nose) and, ahead, where it goes next. Standing still is always allowed, and a
   vehicle already in contact may move as long as the contact does not get deeper.

Where another vehicle goes next: a controlled vehicle's step as planned (the layer only
shortens a step along its direction, so its final footprint lies between the present and the
planned one); a vehicle SUMO drives at its last step's speed.

Crossing and oncoming traffic is left to the model or to ``give_way``. Broader versions of
``keep_clear`` gridlocked or made more contacts than they removed (docs/recipes.md, "A safety
layer"): holding every vehicle back
from every footprint in an order of priority (the vehicle taken over first went first),
keeping every vehicle clear of every other's present footprint whatever its heading, and
making a crossing car yield where its nose would end in the other's footprint.

The three stages run in one compiled kernel (:func:`_kernel`): a pass over the pairs of a
controlled vehicle and any other, about ten thousand a step at paper scale.

Headings: a footprint lies along the step that reaches it when the step is longer than
:data:`.features.HEADING_MIN_STEP`, else along the vehicle's present heading, as the loop
records it (:meth:`.closed_loop._Loop.place`). The evaluation aligns a standing car with its
lane (:func:`.footprints.footprint_headings`); the margin covers that difference.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .constants import (STEP_LENGTH, SUMO_ACCEL, SUMO_DECEL, SUMO_MIN_GAP, VEHICLE_LENGTH,
                        VEHICLE_WIDTH)
from .driver_base import LiveScene
from .features import HEADING_MIN_STEP
from .footprints import conflict_areas
from .geometry import project_point
from .intersection_map import APPROACHES

#: The layer's stages, in order (the module's docstring).
STAGES = ("safe_speed", "braking", "backstop")
#: The fractions of a step the backstop tries, longest first (0: stand still, always allowed).
FRACTIONS = np.array([1.0, 0.8, 0.6, 0.4, 0.2, 0.0])
#: Metres added to every side of every footprint the layer compares.
MARGIN_M = 0.15
#: Two vehicles whose headings differ by less than this (rad) go the same way.
SAME_WAY_RAD = math.pi / 4
#: SUMO's passenger car: the gap (m) it keeps to its leader standing, and its reaction time (s)
#: in the safe speed (Krauss) that caps a follower's step.
MIN_GAP_M = SUMO_MIN_GAP
TAU_S = 1.0
#: Steps (0.1 s) ahead that a follower looks for a contact at constant velocities (1 s).
LOOKAHEAD_STEPS = 10
#: Farthest (m) a leader's front may be from its follower's for the safe speed.
FOLLOW_REACH_M = 40.0
_HALF_LENGTH, _HALF_WIDTH = VEHICLE_LENGTH / 2 + MARGIN_M, VEHICLE_WIDTH / 2 + MARGIN_M
#: Farthest two grown footprints' centres can be apart and touch (m).
_REACH = 2 * math.hypot(_HALF_LENGTH, _HALF_WIDTH)


@numba.njit(cache=True)
def _depth(ax: float, ay: float, ha: float, bx: float, by: float, hb: float) -> float:
    """Penetration depth of two grown footprints given by their centres and headings (the
    separating-axis test of :func:`.footprints.penetration`)."""
    uax, uay, ubx, uby = math.cos(ha), math.sin(ha), math.cos(hb), math.sin(hb)
    dx, dy = bx - ax, by - ay
    c = abs(uax * ubx + uay * uby)
    s = abs(-uax * uby + uay * ubx)
    long_reach = _HALF_LENGTH + _HALF_LENGTH * c + _HALF_WIDTH * s
    wide_reach = _HALF_WIDTH + _HALF_LENGTH * s + _HALF_WIDTH * c
    return min(long_reach - abs(dx * uax + dy * uay), wide_reach - abs(-dx * uay + dy * uax),
               long_reach - abs(dx * ubx + dy * uby), wide_reach - abs(-dx * uby + dy * ubx))


@numba.njit(cache=True)
def _heading_of(dx: float, dy: float, heading: float) -> float:
    return math.atan2(dy, dx) if math.hypot(dx, dy) > HEADING_MIN_STEP else heading


@numba.njit(cache=True)
def _depth_at(ax: float, ay: float, ha: float, bx: float, by: float, hb: float) -> float:
    """:func:`_depth` of footprints given by front points and headings."""
    half = VEHICLE_LENGTH / 2
    return _depth(ax - half * math.cos(ha), ay - half * math.sin(ha), ha,
                  bx - half * math.cos(hb), by - half * math.sin(hb), hb)


@numba.njit(cache=True)
def _ray_gap(nx: float, ny: float, ux: float, uy: float, fx: float, fy: float, h: float
             ) -> float:
    """Distance (m) from a nose along unit (ux, uy) to the footprint with front (fx, fy) and
    heading h, grown by a vehicle width (the follower's own width swept along) and the
    margins; inf where the sweep misses it (slabs in the footprint's frame)."""
    c, s = math.cos(h), math.sin(h)
    dx = nx - (fx - VEHICLE_LENGTH / 2 * c)
    dy = ny - (fy - VEHICLE_LENGTH / 2 * s)
    p = (c * dx + s * dy, -s * dx + c * dy)
    v = (c * ux + s * uy, -s * ux + c * uy)
    half = (VEHICLE_LENGTH / 2 + 2 * MARGIN_M, VEHICLE_WIDTH + 2 * MARGIN_M)
    enter, leave = -math.inf, math.inf
    for k in range(2):
        if v[k] == 0.0:
            if abs(p[k]) > half[k]:
                return math.inf
            continue
        t1, t2 = (-half[k] - p[k]) / v[k], (half[k] - p[k]) / v[k]
        enter, leave = max(enter, min(t1, t2)), min(leave, max(t1, t2))
    return max(enter, 0.0) if leave >= max(enter, 0.0) else math.inf


@numba.njit(cache=True)
def _follows(now: np.ndarray, u: np.ndarray, approach: np.ndarray, a: int, j: int) -> int:
    """1 if j goes a's way ahead of it, -1 if a's way behind it, 0 if not a's way: headings
    within :data:`SAME_WAY_RAD`, or both from one approach (a turning car and the one behind it
    on the lane they shared)."""
    if (approach[a] != approach[j]
            and u[a, 0] * u[j, 0] + u[a, 1] * u[j, 1] <= math.cos(SAME_WAY_RAD)):
        return 0
    ahead = ((now[j, 0] - now[a, 0]) * (u[a, 0] + u[j, 0])
             + (now[j, 1] - now[a, 1]) * (u[a, 1] + u[j, 1]))
    return 1 if ahead > 0.0 else -1


@numba.njit(cache=True)
def _scale_to(step: np.ndarray, k: int, longest: float) -> bool:
    length = math.hypot(step[k, 0], step[k, 1])
    if length <= longest + 1e-12:
        return False
    f = longest / length
    step[k, 0], step[k, 1] = step[k, 0] * f, step[k, 1] * f
    return True


@numba.njit(cache=True)
def _safe_step(gap: float, v_lead: float, v_own: float) -> float:
    """The longest step (m) at SUMO's safe speed (Krauss, :data:`TAU_S`) ``gap`` m (net of any
    minimum gap) behind a leader at ``v_lead``, from ``v_own``, braking no harder than SUMO's
    deceleration."""
    b = SUMO_DECEL
    safe = v_lead + (gap - v_lead * TAU_S) / ((v_lead + v_own) / (2 * b) + TAU_S)
    return max(max(safe, v_own - b * STEP_LENGTH), 0.0) * STEP_LENGTH


@numba.njit(cache=True)
def _kernel(now: np.ndarray, heading: np.ndarray, last: np.ndarray, approach: np.ndarray,
            actors: np.ndarray, planned: np.ndarray, fractions: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """The three stages; returns the steps and how many each stage shortened."""
    n, m = len(now), len(actors)
    dt, b = STEP_LENGTH, SUMO_DECEL
    u = np.empty((n, 2))
    move = np.empty((n, 2))
    for j in range(n):
        u[j, 0], u[j, 1] = math.cos(heading[j]), math.sin(heading[j])
        finite = math.isfinite(last[j, 0]) and math.isfinite(last[j, 1])
        move[j, 0], move[j, 1] = (last[j, 0], last[j, 1]) if finite else (0.0, 0.0)
    v_own = np.empty(m)
    for k in range(m):
        v_own[k] = math.hypot(move[actors[k], 0], move[actors[k], 1]) / dt
        move[actors[k], 0], move[actors[k], 1] = planned[k, 0], planned[k, 1]
    step = planned.copy()
    counts = np.zeros(3, np.int64)
    # 1. The safe speed behind the nearest leader the follower's swept width meets.
    for k in range(m):
        a = actors[k]
        longest = math.inf
        for j in range(n):
            if j == a or math.hypot(now[j, 0] - now[a, 0], now[j, 1] - now[a, 1]) > \
                    FOLLOW_REACH_M or _follows(now, u, approach, a, j) != 1:
                continue
            gap = _ray_gap(now[a, 0], now[a, 1], u[a, 0], u[a, 1], now[j, 0], now[j, 1],
                           heading[j])
            if gap == math.inf:
                continue
            v_lead = max(move[j, 0] * u[a, 0] + move[j, 1] * u[a, 1], 0.0) / dt
            longest = min(longest, _safe_step(gap - MIN_GAP_M, v_lead, v_own[k]))
        counts[0] += _scale_to(step, k, longest)
    for k in range(m):
        move[actors[k], 0], move[actors[k], 1] = step[k, 0], step[k, 1]
    # 2. Braking at SUMO's deceleration where a contact is due within the lookahead.
    for k in range(m):
        a = actors[k]
        ha = _heading_of(move[a, 0], move[a, 1], heading[a])
        speed_a = math.hypot(move[a, 0], move[a, 1])
        for j in range(n):
            if j == a or _follows(now, u, approach, a, j) != 1:
                continue
            reach = _REACH + LOOKAHEAD_STEPS * (speed_a + math.hypot(move[j, 0], move[j, 1]))
            if math.hypot(now[j, 0] - now[a, 0], now[j, 1] - now[a, 1]) > reach:
                continue
            hj = _heading_of(move[j, 0], move[j, 1], heading[j])
            touching = max(_depth_at(now[a, 0], now[a, 1], heading[a], now[j, 0], now[j, 1],
                                     heading[j]), 0.0) + 1e-9
            due = False
            for t in range(1, LOOKAHEAD_STEPS + 1):
                if _depth_at(now[a, 0] + t * move[a, 0], now[a, 1] + t * move[a, 1], ha,
                             now[j, 0] + t * move[j, 0], now[j, 1] + t * move[j, 1],
                             hj) > touching:
                    due = True
                    break
            if due:
                counts[1] += _scale_to(step, k, max(v_own[k] - b * dt, 0.0) * dt)
                break
    for k in range(m):
        move[actors[k], 0], move[actors[k], 1] = step[k, 0], step[k, 1]
    # 3. The backstop: the longest fraction of the step clear of every footprint going its
    # way where it is now and, ahead, where it goes next.
    for k in range(m):
        a = actors[k]
        shift_a = math.hypot(move[a, 0], move[a, 1]) + VEHICLE_LENGTH
        boxes = np.empty((2 * n, 4))  # front x, y, heading; its depth standing where it is
        n_boxes = 0
        for j in range(n):
            if j == a:
                continue
            way = _follows(now, u, approach, a, j)
            if way == 0 or math.hypot(now[j, 0] - now[a, 0], now[j, 1] - now[a, 1]) > \
                    _REACH + shift_a + math.hypot(move[j, 0], move[j, 1]) + VEHICLE_LENGTH:
                continue
            hj = _heading_of(move[j, 0], move[j, 1], heading[j])
            for box in range(2 if way == 1 else 1):
                fx = now[j, 0] + (move[j, 0] if box else 0.0)
                fy = now[j, 1] + (move[j, 1] if box else 0.0)
                fh = hj if box else heading[j]
                standing = max(_depth_at(now[a, 0], now[a, 1], heading[a], fx, fy, fh), 0.0)
                boxes[n_boxes, 0], boxes[n_boxes, 1], boxes[n_boxes, 2] = fx, fy, fh
                boxes[n_boxes, 3] = standing
                n_boxes += 1
        chosen = 0
        while chosen < len(fractions) - 1:
            sx, sy = fractions[chosen] * step[k, 0], fractions[chosen] * step[k, 1]
            hs = _heading_of(sx, sy, heading[a])
            clear = True
            for q in range(n_boxes):
                if _depth_at(now[a, 0] + sx, now[a, 1] + sy, hs, boxes[q, 0], boxes[q, 1],
                             boxes[q, 2]) > boxes[q, 3] + 1e-9:
                    clear = False
                    break
            if clear:
                break
            chosen += 1
        if chosen:
            counts[2] += 1
            step[k, 0], step[k, 1] = fractions[chosen] * step[k, 0], fractions[chosen] * step[k, 1]
    return step, counts


def approach_codes(imap) -> np.ndarray:
    """The approach of each movement code of ``imap`` (:meth:`.intersection_map.IntersectionMap.
    movement_code`), as an index into :data:`.intersection_map.APPROACHES`."""
    return np.array([APPROACHES.index(a) for a, _ in imap.movement_keys], dtype=np.int64)


class KeepClear:
    """The layer, counting the vehicle steps each stage shortened over a rollout."""

    def __init__(self, approach_of: np.ndarray) -> None:
        """``approach_of[code]``: the approach (any integer label) of movement ``code`` of the
        scenes (:func:`approach_codes`)."""
        self.approach_of = np.asarray(approach_of, dtype=np.int64)
        #: Per stage (:data:`STAGES`), the vehicle steps it shortened (the sidecar reports them).
        self.shortened = dict.fromkeys(STAGES, 0)

    def __call__(self, scene: LiveScene, step: np.ndarray) -> np.ndarray:
        """The steps (n_controlled, 2) of the controlled vehicles, shortened where they would
        run into another vehicle (the module's docstring says which); ``step``: the steps as
        planned, in the scene's order."""
        history = np.asarray(scene.history, dtype=np.float64)
        actors = np.flatnonzero(np.asarray(scene.controlled, dtype=bool))
        out, counts = _kernel(np.ascontiguousarray(history[:, -1]),
                              np.asarray(scene.heading, dtype=np.float64),
                              np.ascontiguousarray(history[:, -1] - history[:, -2]),
                              self.approach_of[np.asarray(scene.movement, dtype=np.int64)],
                              actors,
                              np.asarray(step, dtype=np.float64).reshape(-1, 2), FRACTIONS)
        for stage, count in zip(STAGES, counts.tolist()):
            self.shortened[stage] += count
        return out


# --------------------------------------------------------------------------------------------
# ``give_way``: right of way in the junction.

#: Signal characters as the give-way kernel reads them: priority green, green that gives way
#: (``g``; ``s``: right turn on red after a stop), yellow, and no right to go.
_PRIORITY, _MINOR, _YELLOW, _STOP = 0, 1, 2, 3
_STATE_CODE = {"G": _PRIORITY, "g": _MINOR, "s": _MINOR, "y": _YELLOW, "Y": _YELLOW}
#: SUMO's ``jmTimegapMinor`` default (s): the time a car on a link that gives way keeps
#: between clearing a conflict and the arrival of a car with priority there.
TIMEGAP_MINOR_S = 1.0
#: Speed (m/s) above which a car in the junction is crossing it, not waiting in it.
MOVING_MPS = 1.0


@numba.njit(cache=True)
def _earliest(distance: float, v: float, accel: float, v_max: float) -> float:
    """Seconds to cover ``distance`` (m) from speed ``v``, speeding up at ``accel`` to at most
    ``max(v, v_max)``: the earliest a car can get there."""
    if distance <= 0.0:
        return 0.0
    top = max(v, v_max)
    ramp = (top * top - v * v) / (2 * accel)
    if distance <= ramp:
        return (math.sqrt(v * v + 2 * accel * distance) - v) / accel
    return (top - v) / accel + (distance - ramp) / top


@numba.njit(cache=True)
def _give_way_kernel(front: np.ndarray, last: np.ndarray, link: np.ndarray,
                     reached: np.ndarray, state: np.ndarray, actors: np.ndarray,
                     planned: np.ndarray, conflicts: np.ndarray, first: np.ndarray,
                     yields_to: np.ndarray, stop_arc: np.ndarray, turn_speed: np.ndarray,
                     arrays: tuple) -> tuple[np.ndarray, int]:
    """The steps of the controlled vehicles ``actors`` held before the conflicts they must give
    way at (the docstring of :class:`GiveWay`), and how many were held."""
    n, dt, b = len(front), STEP_LENGTH, SUMO_DECEL
    arc = np.full(n, np.nan)
    tx, ty = np.zeros(n), np.zeros(n)
    speed = np.zeros(n)
    for j in range(n):
        if math.isfinite(last[j, 0]) and math.isfinite(last[j, 1]):
            speed[j] = math.hypot(last[j, 0], last[j, 1]) / dt
        if link[j] >= 0 and not reached[j]:
            arc[j], _, tx[j], ty[j] = project_point(front[j, 0], front[j, 1], link[j], arrays)
    step = planned.copy()
    held = 0
    for k in range(len(actors)):
        a = actors[k]
        i = link[a]
        if i < 0 or reached[a]:
            continue
        v_a, s_a = speed[a], arc[a]
        hold = math.inf  # the farthest (m along its link) the front may go this step
        for c in range(first[i], first[i + 1]):
            j, enter, leave = int(conflicts[c, 1]), conflicts[c, 2], conflicts[c, 3]
            if s_a > enter:
                continue  # it is in the conflict area or past it: it clears
            a_arrive = _earliest(enter - s_a, v_a, SUMO_ACCEL, turn_speed[i])
            a_clear = _earliest(leave - s_a, v_a, SUMO_ACCEL, turn_speed[i])
            # the signals give j's cars the right of way over a
            priority = state[j] != _STOP and (
                (state[i] == _MINOR and state[j] == _PRIORITY)
                or (state[i] != _PRIORITY and yields_to[i, j]))
            for f in range(n):
                if f == a or link[f] != j or reached[f]:
                    continue
                s_f, v_f = arc[f], speed[f]
                if s_f > conflicts[c, 5]:
                    continue  # it has cleared the conflict area
                f_arrive = _earliest(conflicts[c, 4] - s_f, v_f, SUMO_ACCEL, turn_speed[j])
                # in the junction: in the area (it clears, whatever its signal), or crossing
                # towards it and there first
                committed = s_f > stop_arc[j] and (
                    s_f >= conflicts[c, 4] or (v_f > MOVING_MPS and f_arrive < a_arrive))
                if not (priority or committed):
                    continue
                f_leave = (conflicts[c, 5] - s_f) / max(v_f, 1e-3)
                if a_clear + TIMEGAP_MINOR_S <= f_arrive or f_leave <= a_arrive:
                    continue  # it clears before the other arrives, or goes after it left
                hold = min(hold, enter)
        if hold == math.inf:
            continue
        gap = hold - s_a
        if v_a * v_a / (2 * b) > gap + v_a * dt:
            continue  # too close to stop before the conflict at SUMO's deceleration: it goes
        # SUMO's safe speed (Krauss) behind a car standing at the hold point
        longest = min(_safe_step(max(gap, 0.0), 0.0, v_a), max(gap, 0.0))
        along = step[k, 0] * tx[a] + step[k, 1] * ty[a]
        if along > longest + 1e-12:
            f = longest / along
            step[k, 0], step[k, 1] = step[k, 0] * f, step[k, 1] * f
            held += 1
    return step, held


class GiveWay:
    """``give_way``: a controlled car gives way in the junction where SUMO's cars would.

    A named driver rule (:data:`.model_driver.RULES`), applied after the model's other rules
    and before ``keep_clear``; like it, it only shortens a step along its direction. For every
    conflict ahead of a controlled car (:func:`.footprints.conflict_areas`: where its footprint
    can touch a car on a foe link, grown by the margin :data:`MARGIN_M` on both), every car on
    the foe link that has not cleared the area is checked if it has the right
    of way: its signal lets it go, and the car's own link shows ``g``/``s`` while the foe's
    shows priority ``G``, or the car's link is not ``G`` and gives way to the foe's by
    netconvert's response matrix (:attr:`.intersection_map.IntersectionMap.yields_to`); or the
    foe is in the junction already and either in the area (it clears, whatever its signal) or
    crossing towards it (faster than :data:`MOVING_MPS`) and there first. Where two links merge
    into one lane the area ends a car length and SUMO's minimum gap past its start
    (:func:`.footprints.conflict_areas`); beyond, ``keep_clear`` keeps the follower back. Times
    as SUMO's junction model reckons them: the earliest arrival of each car (speeding up at
    SUMO's :data:`.constants.SUMO_ACCEL` to its link's turn speed), the foe's departure from the
    area at its present speed; the car may go if it clears the area :data:`TIMEGAP_MINOR_S`
    before the foe arrives, or arrives after the foe has left. Otherwise it is held short of the
    conflict area at SUMO's safe speed (Krauss) behind a car standing there, no harder than
    SUMO's deceleration; a car too close to stop goes on, as SUMO's do.
    """

    def __init__(self, imap) -> None:
        conflicts = conflict_areas(imap, margin=2 * MARGIN_M)
        self.conflicts = np.ascontiguousarray(conflicts)
        #: conflicts of link i: rows first[i] to first[i + 1]
        self.first = np.searchsorted(conflicts[:, 0], np.arange(imap.n_links + 1)).astype(
            np.int64)
        self.yields_to = np.ascontiguousarray(imap.yields_to)
        self.stop_arc = np.array([imap.lanes[link.from_lane].centre_line.length
                                  for link in imap.links])
        self.turn_speed = np.asarray(imap.turn_speeds, dtype=np.float64)
        self.arrays = imap.link_lines.arrays
        #: Vehicle steps held short of a conflict over the rollout (the sidecar reports them).
        self.held = 0

    def __call__(self, scene: LiveScene, step: np.ndarray, link: np.ndarray,
                 reached: np.ndarray) -> np.ndarray:
        """The steps (n_controlled, 2) of the controlled vehicles, held where they must give
        way; ``link``, ``reached``: every scene vehicle's link (-1 unknown) and whether it is
        on its exit lane (:func:`.links.track_links_over`)."""
        history = np.asarray(scene.history, dtype=np.float64)
        state = np.array([_STATE_CODE.get(ch, _STOP) for ch in scene.signal_state], np.int64)
        out, held = _give_way_kernel(
            np.ascontiguousarray(history[:, -1]),
            np.ascontiguousarray(history[:, -1] - history[:, -2]),
            np.asarray(link, dtype=np.int64), np.asarray(reached, dtype=np.bool_), state,
            np.flatnonzero(np.asarray(scene.controlled, dtype=bool)),
            np.asarray(step, dtype=np.float64).reshape(-1, 2), self.conflicts, self.first,
            self.yields_to, self.stop_arc, self.turn_speed, self.arrays)
        self.held += held
        return out
