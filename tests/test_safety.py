"""The keep_clear safety layer (src/inttrajsim/safety.py): known answers on hand-made scenes."""

from __future__ import annotations

import numpy as np
import pytest

from inttrajsim.constants import STEP_LENGTH, SUMO_DECEL, VEHICLE_LENGTH
from inttrajsim.driver_base import LiveScene
from inttrajsim.footprints import centres, penetration
from inttrajsim.safety import MARGIN_M, MIN_GAP_M, TAU_S, KeepClear


def scene(fronts, headings, controlled, last_steps=None) -> LiveScene:
    """A scene of vehicles at ``fronts`` (n, 2) with ``headings`` (rad); each one's position one
    step before is ``last_steps`` behind (default: standing)."""
    fronts = np.asarray(fronts, dtype=np.float64)
    last = np.zeros_like(fronts) if last_steps is None else np.asarray(last_steps, float)
    history = np.stack([fronts - last, fronts], axis=1)
    n = len(fronts)
    return LiveScene(step=0, signal_state="G", vehicle_ids=tuple(f"v{k}" for k in range(n)),
                     movement=np.zeros(n, np.int64), history=history,
                     heading=np.asarray(headings, float), controlled=np.asarray(controlled))


def depth(front_a, heading_a, front_b, heading_b) -> float:
    ca = centres(*np.array([front_a]).T, np.array([heading_a]))
    cb = centres(*np.array([front_b]).T, np.array([heading_b]))
    return float(penetration(ca, np.array([heading_a]), cb, np.array([heading_b]))[0])


def test_follower_at_the_leaders_bumper_stands():
    # Leader's rear at x = 0; the follower's front 0.5 m behind it, planning 1 m: closer than
    # SUMO's minimum gap, the safe speed is 0 (and the footprints would touch).
    live = scene([[VEHICLE_LENGTH, 0.0], [-0.5, 0.0]], [0.0, 0.0], [False, True])
    layer = KeepClear()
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
    step = KeepClear()(live, planned)
    safe = (gap - 2 * MARGIN_M - MIN_GAP_M) / (speed / (2 * SUMO_DECEL) + TAU_S)
    expected = min(planned[0, 0], max(safe, speed - SUMO_DECEL * STEP_LENGTH) * STEP_LENGTH)
    assert step[0, 0] == pytest.approx(expected)


def test_a_clear_step_is_left_alone():
    live = scene([[VEHICLE_LENGTH, 0.0], [-30.0, 0.0]], [0.0, 0.0], [False, True],
                 last_steps=[[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(KeepClear()(live, np.array([[1.0, 0.0]])), [[1.0, 0.0]])


def test_a_car_in_the_next_lane_is_no_leader():
    live = scene([[VEHICLE_LENGTH, 3.2], [-1.0, 0.0]], [0.0, 0.0], [False, True],
                 last_steps=[[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_array_equal(KeepClear()(live, np.array([[1.0, 0.0]])), [[1.0, 0.0]])


def test_follower_keeps_clear_of_a_driven_leader_now_and_where_it_goes():
    # Both driven, 1 m apart; the leader plans 1 m on, the follower 1.6 m: that is clear of the
    # leader's next footprint but not of its present one, which the layer also keeps clear of
    # (the leader's own step may yet be shortened).
    live = scene([[VEHICLE_LENGTH + 1.0, 0.0], [0.0, 0.0]], [0.0, 0.0], [True, True])
    step = KeepClear()(live, np.array([[1.0, 0.0], [1.6, 0.0]]))
    np.testing.assert_array_equal(step[0], [1.0, 0.0])
    assert 0.0 < step[1, 0] <= 1.0 - 2 * MARGIN_M


def test_no_cut_in_onto_a_followers_nose():
    # A car in the next lane, its rear 0.1 m past the standing follower's nose and 0.32 m to
    # its side, edges sideways towards it: the step stops at the grown footprints' edge.
    live = scene([[VEHICLE_LENGTH - 0.1, 1.8 + 0.32], [0.0, 0.0]], [0.0, 0.0], [True, False])
    planned = np.array([[0.0, -0.045]])
    step = KeepClear()(live, planned)
    assert -0.045 < step[0, 1] < 0.0
    assert 1.8 + 0.32 + step[0, 1] - 1.8 >= 2 * MARGIN_M - 1e-9


def test_crossing_traffic_is_left_to_the_model():
    # i drives north into the path of j, which drives east (SUMO's, at its last speed): the
    # layer acts on vehicles going the same way only (safety.py says why).
    live = scene([[0.0, -3.0], [1.0, 0.0]], [np.pi / 2, 0.0], [True, False],
                 last_steps=[[0.0, 0.0], [1.0, 0.0]])
    planned = np.array([[0.0, 2.5]])
    np.testing.assert_array_equal(KeepClear()(live, planned), planned)


def test_contact_may_not_deepen_but_the_car_ahead_may_drive_off():
    # The follower already overlaps the leader by 1 m: it may not close in, the leader may go.
    live = scene([[VEHICLE_LENGTH, 0.0], [1.0, 0.0]], [0.0, 0.0], [False, True])
    assert KeepClear()(live, np.array([[0.5, 0.0]]))[0, 0] == 0.0
    live = scene([[VEHICLE_LENGTH, 0.0], [1.0, 0.0]], [0.0, 0.0], [True, False])
    np.testing.assert_array_equal(KeepClear()(live, np.array([[0.5, 0.0]])), [[0.5, 0.0]])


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
    step = KeepClear()(live, planned)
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
