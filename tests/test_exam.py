"""The driving exam: its situations, and drivers with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from inttrajsim.driver_base import ConstantVelocityDriver
from inttrajsim.exam import (START_DISTANCES_M, exam_summary, run_exam, situations)


class Accelerating(ConstantVelocityDriver):
    """Along the direction it faces, speeding up at 2.6 m/s^2 (SUMO's passenger car) from
    its last step's speed, whatever the signal."""

    name = "accelerating"

    def predict(self, scene):
        now = scene.history[scene.controlled, -1]
        speed = np.hypot(*(now - scene.history[scene.controlled, -2]).T) / 0.1
        step = (speed + 2.6 * 0.1) * 0.1
        heading = scene.heading[scene.controlled]
        return now + step[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])


@pytest.fixture(scope="module")
def exam_of(imap):
    return {name: run_exam(driver, imap).set_index("situation")
            for name, driver in (("cv", ConstantVelocityDriver()), ("acc", Accelerating()))}


def test_every_movement_and_distance_has_a_start_from_rest(imap):
    found = situations(imap, 22)
    starts = [s for s in found if s.kind == "start_from_rest"]
    assert len(starts) == len(imap.movement_keys) * len(START_DISTANCES_M)
    assert {s.kind for s in found} == {"start_from_rest", "stop_at_red", "stop_at_yellow",
                                       "go_at_yellow", "follow_leader", "permissive_left_free",
                                       "permissive_left_oncoming"}
    for s in found:
        assert s.examinee.history_s.shape == (22,) and len(s.signal) == imap.n_links
        assert all(len(state) == imap.n_links for _, state in s.signal_changes)


def test_constant_velocity_never_starts_and_runs_the_red(exam_of):
    cv = exam_of["cv"]
    starts = cv[cv["kind"] == "start_from_rest"]
    assert not starts["passed"].any() and (starts["forward_m"].abs() < 1e-6).all()
    red = cv[cv["kind"] == "stop_at_red"]
    assert not red["passed"].any()
    assert red["final_vs_stop_line_m"].to_numpy() == pytest.approx(40.0, abs=0.5)
    assert cv.loc["permissive_left_free WB L", "passed"]
    # At 12 m/s the yellow's 4 s carry it 48 m: past the line before the red from 10.3 m (it
    # goes on), and far past it from 28.8 m (it stops for nothing).
    assert cv[cv["kind"] == "go_at_yellow"]["passed"].all()
    yellow = cv[cv["kind"] == "stop_at_yellow"]
    assert not yellow["passed"].any()
    assert yellow["final_vs_stop_line_m"].to_numpy() == pytest.approx(96.0 - 28.8, abs=0.5)


def test_accelerating_from_rest_passes_the_start_and_hits_its_leader(exam_of):
    acc = exam_of["acc"]
    starts = acc[acc["kind"] == "start_from_rest"]
    # 2.6 m/s^2 over 30 steps of 0.1 s: 0.026 * (1 + ... + 30) = 12.1 m along the heading
    straight = starts[starts.index.str.contains(" T ")]
    assert straight["forward_m"].to_numpy() == pytest.approx(12.09, abs=0.5)
    assert straight["passed"].all() and (starts["backward_m"] < 0.01).all()
    assert not acc.loc["follow_leader EB T: brakes, stops, goes", "passed"]
    assert acc.loc["follow_leader EB T: brakes, stops, goes", "min_gap_m"] < 0
    summary = exam_summary(acc.reset_index()).set_index("kind")
    assert summary.loc["all", "passed"].endswith(f"/{len(acc)}")
