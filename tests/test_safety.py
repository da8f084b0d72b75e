"""The safety layers (src/inttrajsim/safety.py): keep_clear and give_way, known answers on hand-made
scenes."""

from __future__ import annotations

import numpy as np
import pytest

from inttrajsim.constants import STEP_LENGTH, SUMO_DECEL, SUMO_MIN_GAP, VEHICLE_LENGTH
from inttrajsim.driver_base import LiveScene
from inttrajsim.footprints import centres, conflict_areas, penetration
from inttrajsim.safety import MARGIN_M, MIN_GAP_M, TAU_S, GiveWay, KeepClear, _earliest


#: Movement code -> approach in the hand-made scenes: movement 0 from one approach, 1 from another.
APPROACH_OF = np.array([0, 1])


def scene(fronts, headings, controlled, last_steps=None, movement=None) -> LiveScene:
    """A scene of vehicles at ``fronts`` (n, 2) with ``headings`` (rad); each one's position one
    step before is ``last_steps`` behind (default: standing)."""
    fronts = np.asarray(fronts, dtype=np.float64)
    last = np.zeros_like(fronts) if last_steps is None else np.asarray(last_steps, float)
    history = np.stack([fronts - last, fronts], axis=1)
    n = len(fronts)
    return LiveScene(step=0, signal_state="G", vehicle_ids=tuple(f"v{k}" for k in range(n)),
                     movement=np.zeros(n, np.int64) if movement is None else np.asarray(movement),
                     history=history,
                     heading=np.asarray(headings, float), controlled=np.asarray(controlled))


def depth(front_a, heading_a, front_b, heading_b) -> float:
    ca = centres(*np.array([front_a]).T, np.array([heading_a]))
    cb = centres(*np.array([front_b]).T, np.array([heading_b]))
    return float(penetration(ca, np.array([heading_a]), cb, np.array([heading_b]))[0])


def test_follower_at_the_leaders_bumper_stands():
    # Leader's rear at x = 0; the follower's front 0.5 m behind it, planning 1 m: closer than
    # SUMO's minimum gap, the safe speed is 0 (and the footprints would touch).
    live = scene([[VEHICLE_LENGTH, 0.0], [-0.5, 0.0]], [0.0, 0.0], [False, True])
    layer = KeepClear(APPROACH_OF)
    np.testing.assert_array_equal(layer(live, np.array([[1.0, 0.0]])), [[0.0, 0.0]])
    assert layer.shortened["safe_speed"] == 1


@pytest.mark.parametrize("gap, speed", [(8.0, 5.0), (20.0, 10.0), (4.0, 2.0)])
def test_follower_is_capped_at_sumos_safe_speed(gap, speed):
    """Known answer: Krauss's safe speed behind a standing leader, ``(g - minGap) / (v / (2 b)
    + tau)``, the gap to the leader's footprint grown by the margins, no harder than SUMO's
    deceleration from the follower's speed ``v``."""
    live = scene([[VEHICLE_LENGTH, 0.0], [-gap, 0.0]], [0.0, 0.0], [False, True],
                 last_steps=[[0.0, 0.0], [speed * STEP_LENGTH, 0.0]])
    planned = np.array([[speed * STEP_LENGTH * 1.5, 0.0]])
    step = KeepClear(APPROACH_OF)(live, planned)
    safe = (gap - 2 * MARGIN_M - MIN_GAP_M) / (speed / (2 * SUMO_DECEL) + TAU_S)
    expected = min(planned[0, 0], max(safe, speed - SUMO_DECEL * STEP_LENGTH) * STEP_LENGTH)
    assert step[0, 0] == pytest.approx(expected)


def test_a_clear_step_is_left_alone():
    live = scene([[VEHICLE_LENGTH, 0.0], [-30.0, 0.0]], [0.0, 0.0], [False, True],
                 last_steps=[[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(KeepClear(APPROACH_OF)(live, np.array([[1.0, 0.0]])),
                                  [[1.0, 0.0]])


def test_a_car_in_the_next_lane_is_no_leader():
    live = scene([[VEHICLE_LENGTH, 3.2], [-1.0, 0.0]], [0.0, 0.0], [False, True],
                 last_steps=[[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(KeepClear(APPROACH_OF)(live, np.array([[1.0, 0.0]])),
                                  [[1.0, 0.0]])


def test_follower_keeps_clear_of_a_driven_leader_now_and_where_it_goes():
    # Both driven, 1 m apart; the leader plans 1 m on, the follower 1.6 m: that is clear of the
    # leader's next footprint but not of its present one, which the layer also keeps clear of
    # (the leader's own step may yet be shortened).
    live = scene([[VEHICLE_LENGTH + 1.0, 0.0], [0.0, 0.0]], [0.0, 0.0], [True, True])
    step = KeepClear(APPROACH_OF)(live, np.array([[1.0, 0.0], [1.6, 0.0]]))
    np.testing.assert_array_equal(step[0], [1.0, 0.0])
    assert 0.0 < step[1, 0] <= 1.0 - 2 * MARGIN_M


def test_no_cut_in_onto_a_followers_nose():
    # A car in the next lane, its rear 0.1 m past the standing follower's nose and 0.32 m to
    # its side, edges sideways towards it: the step stops at the grown footprints' edge.
    live = scene([[VEHICLE_LENGTH - 0.1, 1.8 + 0.32], [0.0, 0.0]], [0.0, 0.0], [True, False])
    planned = np.array([[0.0, -0.045]])
    step = KeepClear(APPROACH_OF)(live, planned)
    assert -0.045 < step[0, 1] < 0.0
    assert 1.8 + 0.32 + step[0, 1] - 1.8 >= 2 * MARGIN_M - 1e-9


def test_crossing_traffic_is_left_to_the_model():
    # i drives north into the path of j, which drives east from another approach (SUMO's, at
    # its last speed): the layer acts on vehicles going the same way only (safety.py says why).
    live = scene([[0.0, -3.0], [1.0, 0.0]], [np.pi / 2, 0.0], [True, False],
                 last_steps=[[0.0, 0.0], [1.0, 0.0]], movement=[0, 1])
    planned = np.array([[0.0, 2.5]])
    np.testing.assert_array_equal(KeepClear(APPROACH_OF)(live, planned), planned)


def test_a_car_turning_off_the_shared_lane_is_kept_clear_of():
    # A right turner of the same approach stands 4 m ahead, turned 90 degrees, its rear still
    # across the lane; the through car behind it plans 1.5 m: it is held to SUMO's safe speed
    # behind the turner's rear (from another approach it would be crossing traffic).
    turner = [[VEHICLE_LENGTH / 2, -2.0], [0.0, 0.0]]
    live = scene([turner[0], [-4.0, 0.0]], [-np.pi / 2, 0.0], [False, True],
                 last_steps=[[0.0, 0.0], [1.0, 0.0]])
    assert KeepClear(APPROACH_OF)(live, np.array([[1.5, 0.0]]))[0, 0] < 1.0
    live = scene([turner[0], [-4.0, 0.0]], [-np.pi / 2, 0.0], [False, True],
                 last_steps=[[0.0, 0.0], [1.0, 0.0]], movement=[1, 0])
    np.testing.assert_array_equal(KeepClear(APPROACH_OF)(live, np.array([[1.5, 0.0]])),
                                  [[1.5, 0.0]])


def test_contact_may_not_deepen_but_the_car_ahead_may_drive_off():
    # The follower already overlaps the leader by 1 m: it may not close in, the leader may go.
    live = scene([[VEHICLE_LENGTH, 0.0], [1.0, 0.0]], [0.0, 0.0], [False, True])
    assert KeepClear(APPROACH_OF)(live, np.array([[0.5, 0.0]]))[0, 0] == 0.0
    live = scene([[VEHICLE_LENGTH, 0.0], [1.0, 0.0]], [0.0, 0.0], [True, False])
    np.testing.assert_array_equal(KeepClear(APPROACH_OF)(live, np.array([[0.5, 0.0]])),
                                  [[0.5, 0.0]])


@pytest.mark.parametrize("seed", range(5))
def test_random_queues_never_end_deeper_in_contact(seed):
    """Invariant: on random same-way scenes, no controlled car ends a step deeper into another
    controlled car's footprint than it stood, and steps are only ever shortened."""
    rng = np.random.default_rng(seed)
    n = 8
    fronts = np.column_stack([np.cumsum(rng.uniform(5.2, 9.0, n)), rng.choice([0.0, 3.2], n)])
    headings = rng.normal(0.0, 0.1, n)
    live = scene(fronts, headings, np.ones(n, bool))
    planned = np.column_stack([rng.uniform(-0.3, 2.0, n), rng.normal(0.0, 0.2, n)])
    step = KeepClear(APPROACH_OF)(live, planned)
    ratio = np.hypot(*step.T) / np.hypot(*planned.T)
    assert np.all(ratio <= 1.0 + 1e-12)
    np.testing.assert_allclose(step, planned * ratio[:, None])
    moved = fronts + step
    new_heading = np.where(np.hypot(*step.T) > 0.05, np.arctan2(step[:, 1], step[:, 0]),
                           headings)
    for a in range(n):
        for b in range(a + 1, n):
            before = depth(fronts[a], headings[a], fronts[b], headings[b])
            after = depth(moved[a], new_heading[a], moved[b], new_heading[b])
            assert after <= max(before, 0.0) + 1e-9


def test_the_kernels_footprint_test_is_the_evaluations():
    """The compiled kernel's scalar separating-axis test (safety._depth_at) is the footprint
    test of the evaluation (footprints.penetration) on footprints grown by the margin."""
    from inttrajsim.safety import _depth_at

    rng = np.random.default_rng(3)
    front = rng.uniform(-8.0, 8.0, (500, 2, 2))
    heading = rng.uniform(-np.pi, np.pi, (500, 2))
    expected = penetration(centres(*front[:, 0].T, heading[:, 0]), heading[:, 0],
                           centres(*front[:, 1].T, heading[:, 1]), heading[:, 1],
                           shrink=-MARGIN_M)
    got = [_depth_at(*front[k, 0], heading[k, 0], *front[k, 1], heading[k, 1])
           for k in range(500)]
    np.testing.assert_allclose(got, expected, atol=1e-9)


# ---------------------------------------------------------------------- give_way (junction)

#: The ``paper`` plan's through phase: EB and WB through green, the WB left (link 3) permissive.
THROUGH_PHASE = "GGGgrrrGGGr"


def on_link(imap, link: int, s: float) -> tuple[np.ndarray, float]:
    """The point at arc length ``s`` of ``link``'s centre line and the heading there."""
    line = imap.links[link].centre_line
    ahead, behind = line.point_at(s + 0.05), line.point_at(s - 0.05)
    return line.point_at(s), float(np.arctan2(*(ahead - behind)[::-1]))


def junction_scene(imap, cars, state=THROUGH_PHASE):
    """``cars``: (link, arc length of the front, speed along the link, controlled); a scene and
    each car's link (none has reached its exit lane)."""
    fronts, headings, lasts = [], [], []
    for link, s, speed, _ in cars:
        front, heading = on_link(imap, link, s)
        fronts.append(front)
        headings.append(heading)
        lasts.append(front - on_link(imap, link, s - speed * STEP_LENGTH)[0])
    live = scene(fronts, headings, [c[3] for c in cars], last_steps=lasts)
    live = LiveScene(**{**live.__dict__, "signal_state": state})
    return live, np.array([c[0] for c in cars]), np.zeros(len(cars), dtype=bool)


def area(imap, i: int, j: int) -> np.ndarray:
    rows = conflict_areas(imap, margin=2 * MARGIN_M)
    return rows[(rows[:, 0] == i) & (rows[:, 1] == j)][0]


def along_step(imap, link: int, s: float, length: float) -> np.ndarray:
    return (on_link(imap, link, s + length)[0] - on_link(imap, link, s)[0])[None]


def test_earliest_arrival_known_answers():
    assert _earliest(4.0, 0.0, 2.0, 10.0) == pytest.approx(2.0)  # d = a t^2 / 2
    assert _earliest(30.0, 10.0, 2.0, 10.0) == pytest.approx(3.0)  # at its top speed
    assert _earliest(25.0 + 10.0, 0.0, 2.0, 10.0) == pytest.approx(5.0 + 1.0)  # ramp, then top
    assert _earliest(-1.0, 5.0, 2.0, 10.0) == 0.0


def test_conflict_areas_hold_every_touch_of_the_foes_footprints(imap):
    """Known geometry: each area holds the point where the centre lines meet; a car whose
    front is just short of ``enter`` does not touch a car anywhere on the foe link, one at the
    meeting point does; a merge's area (WB right and NB through into one lane) ends a car
    length and SUMO's minimum gap past its start."""
    rows = conflict_areas(imap, margin=2 * MARGIN_M)
    met = {(int(i), int(j)): s for i, j, s, _ in imap.conflicts}
    met_j = {(int(i), int(j)): s for i, j, _, s in imap.conflicts}
    assert len(rows) == len(met)
    for i, j, enter, leave, enter_j, leave_j in rows:
        i, j = int(i), int(j)
        merge = leave - enter == pytest.approx(VEHICLE_LENGTH + SUMO_MIN_GAP)
        assert enter < met[i, j] and (merge or met[i, j] < leave) and enter_j < leave_j
        # the foe where the areas are searched: 15 m either side, every 0.2 m
        foe = [on_link(imap, j, s) for s in met_j[i, j] + np.arange(-15.0, 15.0 + 1e-9, 0.2)]
        for s, touches in ((enter - 0.15, False), (met[i, j], True)):
            front, heading = on_link(imap, i, s)
            deepest = max(depth(front, heading, f, h) for f, h in foe)
            assert (deepest > -2 * MARGIN_M) == touches, (i, j, s, deepest)
    merge = rows[(rows[:, 0] == 0) & (rows[:, 1] == 5)][0]
    assert merge[3] - merge[2] == pytest.approx(VEHICLE_LENGTH + SUMO_MIN_GAP)


def test_a_permissive_left_is_held_short_of_an_oncoming_car(imap):
    """The WB left (link 3) stands 0.4 m short of the area it shares with EB's inner through
    lane (link 9); an EB car arrives there in 2 s at 12 m/s. Known answer: SUMO's safe speed
    behind a car standing at the area's edge, 0.4 m / tau, so 0.04 m this step."""
    enter, enter_j = area(imap, 3, 9)[[2, 4]]
    live, link, reached = junction_scene(imap, [(3, enter - 0.4, 0.0, True),
                                                (9, enter_j - 24.0, 12.0, False)])
    layer = GiveWay(imap)
    step = layer(live, along_step(imap, 3, enter - 0.4, 0.3), link, reached)
    assert np.hypot(*step[0]) == pytest.approx(0.4 / TAU_S * STEP_LENGTH, rel=1e-3)
    assert layer.held == 1


@pytest.mark.parametrize("case", ["no foe", "far foe", "foe at red", "protected left",
                                  "too close to stop"])
def test_a_car_with_the_right_of_way_or_a_clear_area_goes(imap, case):
    enter, enter_j = area(imap, 3, 9)[[2, 4]]
    turner = (3, enter - 0.4, 0.0, True)
    foe = (9, enter_j - 24.0, 12.0, False)
    state = THROUGH_PHASE
    if case == "far foe":  # 20 s away: the turner clears it long before
        foe = (9, enter_j - 240.0, 12.0, False)
    elif case == "foe at red":  # the EB through cars stand at a red
        state, foe = "rrrgrrrrrrr", (9, enter_j - 24.0, 0.0, False)
    elif case == "protected left":
        state = "GGGGrrrGGGr"
    elif case == "too close to stop":  # 8 m/s, 1 m short: it cannot stop at SUMO's 4.5 m/s^2
        turner = (3, enter - 1.0, 8.0, True)
    cars = [turner] + ([] if case == "no foe" else [foe])
    live, link, reached = junction_scene(imap, cars, state)
    planned = along_step(imap, 3, turner[1], 0.3)
    layer = GiveWay(imap)
    np.testing.assert_array_equal(layer(live, planned, link, reached)[:1], planned)
    assert layer.held == 0
