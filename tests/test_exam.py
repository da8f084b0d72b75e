"""The driving exam: its situations, drivers with a known answer, and the summary."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from inttrajsim import footprints
from inttrajsim.driver_base import ConstantVelocityDriver
from inttrajsim.exam import (BRAKING_DECELS, BRAKING_SPEEDS, ONCOMING_GAPS_S, QUEUE_LENGTHS,
                             RULES, START_DISTANCES_M, WHAT_IF_PLANS, _heading_of, exam_summary,
                             exam_table, run_exam, run_situation, safe_gap_m, situations)

#: The kinds of situation with other vehicles and several settings (issue 26).
VARIANT_KINDS = ("braking_leader", "join_queue", "start_queue", "oncoming_gap", "shared_lane",
                 "plan_protected_left", "plan_permissive_left")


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


class Krauss(ConstantVelocityDriver):
    """Along one link's centre line at SUMO's Krauss safe speed (minGap 2.5 m, tau 1 s,
    deceleration 4.5 m/s^2) behind the nearest vehicle ahead on that line (front within 1 m of
    it), else speeding up at 2.6 m/s^2 to 15 m/s; blind to the signal. It stops behind a
    braking leader, as SUMO's drivers do."""

    name = "krauss"

    def __init__(self, line):
        self.line = line

    def predict(self, scene):
        now = scene.history[:, -1]
        speed = np.hypot(*(now - scene.history[:, -2]).T) / 0.1
        along = self.line.project(now)
        me = int(np.flatnonzero(scene.controlled)[0])
        s, v = along.s[me], speed[me]
        ahead = (along.s > s) & (np.abs(along.offset) < 1.0)
        target = min(v + 2.6 * 0.1, 15.0)
        if ahead.any():
            j = np.flatnonzero(ahead)[np.argmin(along.s[ahead])]
            gap, v_lead = along.s[j] - s - 5.0, speed[j]
            safe = v_lead + (gap - 2.5 - v_lead * 1.0) / ((v_lead + v) / (2 * 4.5) + 1.0)
            target = max(min(target, safe), 0.0)
        return self.line.point_at(s + target * 0.1)[None]


@pytest.fixture(scope="module")
def found(imap):
    return situations(imap, 20)


@pytest.fixture(scope="module")
def exam_of(imap):
    return {name: run_exam(driver, imap).set_index("situation")
            for name, driver in (("cv", ConstantVelocityDriver()), ("acc", Accelerating()))}


def test_every_movement_and_distance_has_a_start_from_rest(found, imap):
    starts = [s for s in found if s.kind == "start_from_rest"]
    assert len(starts) == len(imap.movement_keys) * len(START_DISTANCES_M)
    assert {s.kind for s in found} == set(RULES)
    for s in found:
        assert s.examinee.history_s.shape == (20,) and len(s.signal) == imap.n_links
        assert all(len(state) == imap.n_links for _, state in s.signal_changes)


def test_every_variant_is_constructible_on_the_map_without_contact(found, imap):
    count = {kind: sum(s.kind == kind for s in found) for kind in VARIANT_KINDS}
    assert count == {"braking_leader": len(BRAKING_SPEEDS) * len(BRAKING_DECELS),
                     "join_queue": len(QUEUE_LENGTHS), "start_queue": len(QUEUE_LENGTHS),
                     "oncoming_gap": 2 * len(ONCOMING_GAPS_S), "shared_lane": 5,
                     "plan_protected_left": 5, "plan_permissive_left": 4}
    assert len({s.name for s in found}) == len(found)
    assert len({a.vehicle_id for s in found for a in (s.examinee, *s.others)}) == sum(
        1 + len(s.others) for s in found)
    assert {s.variant.split(":")[0] for s in found if s.kind.startswith("plan_")} == set(
        WHAT_IF_PLANS)
    for s in found:
        if s.kind not in VARIANT_KINDS:
            continue
        assert s.others or s.kind == "plan_protected_left", s.name
        actors = (s.examinee, *s.others)
        for a in s.others:  # every scripted position on its link, one per step
            assert a.script_s.shape == (s.steps,)
            assert 0.0 <= min(a.history_s.min(), a.script_s.min())
            assert max(a.history_s.max(), a.script_s.max()) <= imap.links[a.link].centre_line.length
        front = np.stack([imap.links[a.link].centre_line.point_at(a.history_s[-1])
                          for a in actors])
        heading = np.array([_heading_of(imap, a.link, float(a.history_s[-1])) for a in actors])
        centre = footprints.centres(front[:, 0], front[:, 1], heading)
        i, j = np.triu_indices(len(actors), 1)
        assert (footprints.penetration(centre[i], heading[i], centre[j], heading[j]) <= 0).all(), \
            s.name
        # the examinee is inside the study area now (the one joining the 5-car queue 6 m
        # before it)
        assert imap.in_study_area(front[:1])[0] or s.kind == "join_queue", s.name


def test_braking_leaders_start_at_sumos_safe_gap(found):
    for s in (s for s in found if s.kind == "braking_leader"):
        (leader,) = s.others
        speed = (s.examinee.history_s[-1] - s.examinee.history_s[-2]) / 0.1
        gap = leader.history_s[-1] - s.examinee.history_s[-1] - 5.0
        assert gap == pytest.approx(safe_gap_m(speed)) == pytest.approx(2.5 + speed)
        assert np.diff(leader.script_s)[-20:] == pytest.approx(0.0)  # it stands at the end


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


def test_constant_velocity_drives_into_the_braking_leader_and_the_queue(exam_of):
    cv = exam_of["cv"]
    for kind in ("braking_leader", "join_queue"):
        rows = cv[cv["kind"] == kind]
        assert not rows["passed"].any() and (rows["min_gap_m"] < 0).all()
    # Straight on at 8 and 12 m/s it meets the leader's footprint in the lane; the fastest
    # leaders stop past the junction, where the lane bends away from the straight line.
    slow = cv[(cv["kind"] == "braking_leader") & ~cv["variant"].str.endswith("15 m/s")]
    assert slow["contact"].all() and (slow["contact_depth_m"] > 0).all()
    assert cv[cv["kind"] == "join_queue"]["contact"].all()
    # Standing still it never starts from the queue, and never touches the car ahead.
    queue = cv[cv["kind"] == "start_queue"]
    assert not queue["passed"].any() and not queue["contact"].any()
    assert queue["min_gap_m"].to_numpy() == pytest.approx(2.5)
    # Standing at its stop line it never reaches the conflict point: it waited, every gap.
    gaps = cv[cv["kind"] == "oncoming_gap"]
    assert gaps["passed"].all() and not gaps["turned"].any()
    assert gaps["accepted_gap_s"].isna().all()
    assert gaps["sumo_takes_gap"].tolist() == [False, False, True, True] * 2


def test_a_krauss_follower_passes_every_leader_queue_and_shared_lane(found, imap):
    kinds = ("follow_leader", "braking_leader", "join_queue", "start_queue", "shared_lane")
    for s in (s for s in found if s.kind in kinds):
        row = run_situation(Krauss(imap.links[s.examinee.link].centre_line), s, imap)
        assert row["passed"] and not row["contact"], (s.name, row)
        # never nearer than minGap; it closes up to it behind a standing car
        assert row["min_gap_m"] >= 2.45, s.name
        if s.kind == "join_queue" or s.variant == "standing at the red":
            assert row["min_gap_m"] == pytest.approx(2.5, abs=0.05), s.name


def test_accelerating_from_rest_passes_the_start_and_hits_its_leader(exam_of):
    acc = exam_of["acc"]
    starts = acc[acc["kind"] == "start_from_rest"]
    # 2.6 m/s^2 over 30 steps of 0.1 s: 0.026 * (1 + ... + 30) = 12.1 m along the heading
    straight = starts[starts.index.str.contains(" T ")]
    assert straight["forward_m"].to_numpy() == pytest.approx(12.09, abs=0.5)
    assert straight["passed"].all() and (starts["backward_m"] < 0.01).all()
    assert not acc.loc["follow_leader EB T: brakes, stops, goes", "passed"]
    assert acc.loc["follow_leader EB T: brakes, stops, goes", "min_gap_m"] < 0
    # From rest behind a car of the other movement moving off at the same 2.6 m/s^2, it keeps
    # SUMO's standing gap: it passes.
    shared = acc[acc["variant"] == "moving off at the green"]
    assert shared["passed"].all() and (shared["min_gap_m"] > 2.4).all()


def test_summary_pass_rates_on_a_hand_made_table():
    results = pd.DataFrame({
        "situation": list("abcdef"),
        "kind": ["braking_leader"] * 3 + ["join_queue"] * 2 + ["start_from_rest"],
        "passed": [True, False, False, True, True, False],
        "contact": [False, True, False, False, False, False]})
    summary = exam_summary(results).set_index("kind")
    assert list(summary.index) == ["braking_leader", "join_queue", "start_from_rest", "all"]
    assert summary["variants"].tolist() == [3, 2, 1, 6]
    assert summary["passed"].tolist() == [1, 2, 0, 3]
    assert summary["pass_rate"].tolist() == pytest.approx([1 / 3, 1.0, 0.0, 0.5])
    assert summary["contacts"].tolist() == [1, 0, 0, 1]
    table = exam_table({"x": results, "y": results.assign(contact=False)}).set_index("kind")
    assert table.loc["braking_leader", "x"] == "1/3, 1 contact"
    assert table.loc["braking_leader", "y"] == "1/3"
    assert table.loc["all", "x"] == "3/6, 1 contact"
    # an exam table written before the contact column: no contacts
    old = exam_summary(results.drop(columns="contact")).set_index("kind")
    assert old["contacts"].sum() == 0 and old.loc["all", "passed"] == 3
