"""Each metric on synthetic trajectories with a known answer, just inside and just outside its
threshold, on the real map; and on SUMO's own ground truth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from inttrajsim.metrics import (TTC_THRESHOLD_S, UNSAFE_DECEL, VEHICLE_LENGTH, VEHICLE_WIDTH,
                                boxes_overlap, cluster_table, rows_of, vehicle_metrics)
from inttrajsim.recording import Recording
from synthetic import (braking, constant_speed, link_of, recording, stop_line_s,
                       vehicle)


def metrics_of(imap, vehicles, timeline=None):
    result = vehicle_metrics(rows_of(recording(imap, vehicles, timeline), imap), imap)
    return result.set_index("vehicle_id")


def state(imap, green: dict[int, str], default: str = "r") -> str:
    chars = [default] * imap.n_links
    for link, char in green.items():
        chars[link] = char
    return "".join(chars)


def test_red_light_violation(imap):
    ebt = link_of(imap, "EB", "T", "EBT")
    stop = stop_line_s(imap, ebt)
    runs = vehicle(imap, "runs", ebt, constant_speed(stop - 30, 10.0, 60))
    stops = vehicle(imap, "stops", ebt, np.minimum(constant_speed(stop - 30, 10.0, 60), stop - 1))
    m = metrics_of(imap, [runs, stops])
    assert m.loc["runs", "red_light_violation"] and not m.loc["stops", "red_light_violation"]
    assert m.loc["runs", "cluster"] == "T on EBT" and m.loc["stops", "cluster"] == ""
    green = metrics_of(imap, [runs], [[0, state(imap, {ebt: "G"})]])
    assert not green.loc["runs", "red_light_violation"]


def test_mid_intersection_stoppage(imap):
    wbl = link_of(imap, "WB", "L", "WBL")
    mid = stop_line_s(imap, wbl) + 6.0  # inside the junction
    stands = np.r_[constant_speed(mid - 20, 10.0, 20), np.full(20, mid - 20 + 10.0 * 2.0),
                   constant_speed(mid - 20 + 20.0 + 1.0, 10.0, 30)]
    slows = np.r_[constant_speed(mid - 20, 10.0, 20), constant_speed(mid, 1.0, 40),
                  constant_speed(mid + 4.0, 10.0, 30)]
    m = metrics_of(imap, [vehicle(imap, "stands", wbl, stands), vehicle(imap, "slows", wbl, slows)])
    assert m.loc["stands", "mid_intersection_stoppage"]
    assert not m.loc["slows", "mid_intersection_stoppage"]


def test_pre_stopbar_stoppage(imap):
    ebt = link_of(imap, "EB", "T", "EBT")
    stop = stop_line_s(imap, ebt)
    # green since step 0; both stand from step 0 to 60 (6 s), the follower 7.5 m behind
    leader = vehicle(imap, "leader", ebt, np.full(60, stop - 12.5))
    follower = vehicle(imap, "follower", ebt, np.full(60, stop - 20.0))
    m = metrics_of(imap, [leader, follower], [[0, state(imap, {ebt: "G"})]])
    assert m.loc["leader", "pre_stopbar_stoppage"]
    assert not m.loc["follower", "pre_stopbar_stoppage"]
    # waiting at a permissive green is yielding, not a stoppage
    wbl = link_of(imap, "WB", "L", "WBL")
    waits = vehicle(imap, "waits", wbl, np.full(60, stop_line_s(imap, wbl) - 3.0))
    assert not metrics_of(imap, [waits], [[0, state(imap, {wbl: "g"})]]).loc[
        "waits", "pre_stopbar_stoppage"]
    # a green of only 2.5 s (then yellow) is not yet long enough
    short = [[0, state(imap, {ebt: "r"})], [10, state(imap, {ebt: "G"})],
             [35, state(imap, {ebt: "y"})]]
    assert not metrics_of(imap, [leader], short).loc["leader", "pre_stopbar_stoppage"]
    # farther than 30 m upstream is outside the zone
    far = vehicle(imap, "far", ebt, np.full(60, stop - 31.0))
    assert not metrics_of(imap, [far], [[0, state(imap, {ebt: "G"})]]).loc[
        "far", "pre_stopbar_stoppage"]


@pytest.mark.parametrize("g, expected", [(0.5, True), (0.4, False)])
def test_unsafe_deceleration(imap, g, expected):
    ebt = link_of(imap, "EB", "T", "EBT")
    s = braking(stop_line_s(imap, ebt) - 50, 13.0, g * 9.8)
    m = metrics_of(imap, [vehicle(imap, "v", ebt, s)])
    assert m.loc["v", "unsafe_deceleration"] == expected
    assert m.loc["v", "min_smoothed_accel"] == pytest.approx(-g * 9.8, rel=0.02)
    assert (m.loc["v", "min_smoothed_accel"] < -UNSAFE_DECEL) == expected


@pytest.mark.parametrize("frames, expected", [(11, True), (10, False), (9, False)])
def test_reversing(imap, frames, expected):
    ebt = link_of(imap, "EB", "T", "EBT")
    s0 = stop_line_s(imap, ebt) - 40
    forward = constant_speed(s0, 5.0, 20)
    back = forward[-1] - 0.2 * np.arange(1, frames + 1)
    s = np.r_[forward, back, constant_speed(back[-1] + 0.5, 5.0, 20)]
    m = metrics_of(imap, [vehicle(imap, "v", ebt, s)])
    assert m.loc["v", "reversing"] == expected


def _approach_then_stop(imap, vid, link, s_last, speed=10.0, steps=30, stand=20):
    s = np.r_[s_last - speed * 0.1 * np.arange(steps)[::-1], np.full(stand, s_last)]
    return vehicle(imap, vid, link, s)


@pytest.mark.parametrize("ttc, expected", [(0.8, 1), (1.5, 0)])
def test_rear_end_ttc(imap, ttc, expected):
    """A follower at 10 m/s stops when its front is ``ttc`` * 10 m from the leader's rear."""
    ebt = link_of(imap, "EB", "T", "EBT")
    leader_s = stop_line_s(imap, ebt) - 5.0
    leader = vehicle(imap, "leader", ebt, np.full(50, leader_s))
    follower = _approach_then_stop(imap, "follower", ebt, leader_s - VEHICLE_LENGTH - 10.0 * ttc)
    m = metrics_of(imap, [leader, follower])
    assert m.loc["follower", "rear_end_ttc_events"] == expected
    assert m.loc["leader", "rear_end_ttc_events"] == expected
    assert m["ttc_events"].sum() == 0  # same lane, no crossing conflict


def _contact_arc(imap, link, other_xy, other_heading):
    """Arc length along ``link`` at which a front would first touch a standing box."""
    line = imap.links[link].centre_line
    s = np.arange(0.0, line.length, 0.01)
    pts = line.point_at(s)
    head = np.arctan2(*(line.point_at(s + 0.01) - pts).T[::-1])
    centre = pts - VEHICLE_LENGTH / 2 * np.column_stack([np.cos(head), np.sin(head)])
    other_centre = other_xy - VEHICLE_LENGTH / 2 * np.array([np.cos(other_heading),
                                                             np.sin(other_heading)])
    hit = boxes_overlap(centre, head, np.broadcast_to(other_centre, centre.shape),
                         np.full(len(s), other_heading), VEHICLE_WIDTH)
    return s[np.argmax(hit)]


@pytest.mark.parametrize("ttc, expected", [(0.8, 1), (1.5, 0)])
def test_crossing_ttc(imap, ttc, expected):
    """An EB through vehicle approaches a WB left-turner standing across its path."""
    ebt = link_of(imap, "EB", "T", "EBT")
    wbl = link_of(imap, "WB", "L", "WBL")
    eb_line, wb_line = imap.links[ebt].centre_line, imap.links[wbl].centre_line
    # the WB left stands where its path crosses the EB through path
    grid = wb_line.point_at(np.arange(stop_line_s(imap, wbl), stop_line_s(imap, wbl) + 30, 0.05))
    cross = grid[np.argmin(np.abs(eb_line.project(grid).offset))]
    wb_s = wb_line.project(cross[None]).s[0] + 2.0  # its front 2 m past the crossing point
    standing = vehicle(imap, "wbl", wbl, np.full(60, wb_s))
    head = standing["heading"].iloc[-1]
    contact = _contact_arc(imap, ebt, standing[["x", "y"]].to_numpy()[0], head)
    eb = _approach_then_stop(imap, "ebt", ebt, contact - 10.0 * ttc)
    m = metrics_of(imap, [standing, eb])
    assert imap.foes[ebt, wbl]
    assert m.loc["ebt", "ttc_events"] == expected and m.loc["wbl", "ttc_events"] == expected
    assert m["rear_end_ttc_events"].sum() == 0


def test_event_count_is_one_per_maximal_run(imap):
    """Two separate close calls of the same pair are two events."""
    ebt = link_of(imap, "EB", "T", "EBT")
    leader_s = stop_line_s(imap, ebt) - 5.0
    leader = vehicle(imap, "leader", ebt, np.full(120, leader_s))
    last = leader_s - VEHICLE_LENGTH - 8.0
    s = np.r_[last - np.arange(30)[::-1], np.full(20, last), np.full(20, last - 30.0),
              last - 30.0 + np.arange(1, 31), np.full(20, last)]
    follower = vehicle(imap, "follower", ebt, s)
    m = metrics_of(imap, [leader, follower])
    assert m.loc["follower", "rear_end_ttc_events"] == 2
    assert TTC_THRESHOLD_S == 1.0


def test_cluster_of_a_vehicle_that_changes_lane_before_the_stop_line(imap):
    """EB through on EBT that moves to EBTR just before the stop line counts as T on EBTR."""
    ebt = link_of(imap, "EB", "T", "EBT")
    stop = stop_line_s(imap, ebt)
    s = constant_speed(stop - 40, 10.0, 60)
    shift = np.clip((s - (stop - 25.0)) / 20.0, 0.0, 1.0) * -3.2  # done 5 m before the line
    m = metrics_of(imap, [vehicle(imap, "changer", ebt, s, lateral=shift),
                          vehicle(imap, "stayer", ebt, s)])
    assert m.loc["changer", "cluster"] == "T on EBTR"
    assert m.loc["stayer", "cluster"] == "T on EBT"


def test_cluster_table_rows_total_and_unreached(imap):
    ebt = link_of(imap, "EB", "T", "EBT")
    stop = stop_line_s(imap, ebt)
    runs = vehicle(imap, "runs", ebt, constant_speed(stop - 30, 10.0, 60))
    stops = vehicle(imap, "stops", ebt, np.minimum(constant_speed(stop - 30, 10.0, 60), stop - 1))
    vehicles = vehicle_metrics(rows_of(recording(imap, [runs, stops]), imap), imap)
    table = cluster_table(vehicles, imap).set_index("Trajectory Cluster")
    assert list(table.index[:11]) == ["L on EBL", "L on NBL", "L on WBL", "R on EBTR", "R on NBTR",
                                      "R on WBTR", "T on EBT", "T on EBTR", "T on NBTR",
                                      "T on WBT", "T on WBTR"]
    assert table.loc["T on EBT", "Total Count"] == 1
    assert table.loc["T from EB, stop line not reached", "Total Count"] == 1
    assert table.loc["Total", "Total Count"] == 2
    assert table.loc["Total", "Red Light Violation"] == 1
    assert table.loc["Total", "Red Light Violation %"] == 50.0
    assert table.loc["T on EBT", "Red Light Violation %"] == 100.0


def test_sumo_ground_truth_is_clean(short_recording, imap):
    """SUMO's Krauss drivers on plan `paper`: no red-light running, pre-stopbar stoppage, unsafe
    deceleration or reversing; every vehicle crosses its stop line on a lane that serves its
    maneuver; only the permissive WB left stops inside the junction."""
    rows = rows_of(short_recording, imap)
    v = vehicle_metrics(rows, imap)
    for flag in ("red_light_violation", "pre_stopbar_stoppage", "unsafe_deceleration",
                 "reversing"):
        assert not v[flag].any(), flag
    assert (v["cluster"] != "").all()
    served = {f"{link.maneuver} on {imap.lanes[link.from_lane].label}" for link in imap.links}
    assert set(v["cluster"]) <= served
    stoppers = v[v["mid_intersection_stoppage"]]
    assert set(stoppers["cluster"]) <= {"L on WBL"}
    assert (rows.signed_speed >= 0).all()
    assert np.nanmin(rows.smoothed_accel) > -4.6


def test_metrics_do_not_depend_on_row_order_or_controller(short_recording, imap):
    a = vehicle_metrics(rows_of(short_recording, imap), imap)
    shuffled = short_recording.frame.sample(frac=1.0, random_state=0).assign(
        controller="some-model")
    b = vehicle_metrics(rows_of(Recording(shuffled, short_recording.meta), imap), imap)
    pd.testing.assert_frame_equal(a.drop(columns="controller"), b.drop(columns="controller"))


def test_standstill_gaps_of_a_standing_queue(imap):
    """Three cars standing in the EB through lane with fronts 10 m, 17.5 m and 22 m before the
    line: gaps 17.5 - 10 - 5 = 2.5 m and 22 - 17.5 - 5 = -0.5 m (an overlap); a moving car, one
    in another lane and one past the line are no part of a queue."""
    from inttrajsim.macro import spacing_stats, standstill_gaps

    ebt = link_of(imap, "EB", "T", "EBT")
    ebl = link_of(imap, "EB", "L", "EBL")
    line = stop_line_s(imap, ebt)
    stand = lambda s: np.full(30, s)  # noqa: E731
    vehicles = [vehicle(imap, "a", ebt, stand(line - 10.0)),
                vehicle(imap, "b", ebt, stand(line - 17.5)),
                vehicle(imap, "c", ebt, stand(line - 22.0)),
                vehicle(imap, "moving", ebt, constant_speed(line - 60.0, 8.0, 30)),
                vehicle(imap, "left", ebl, stand(line - 16.0)),
                vehicle(imap, "past", ebt, stand(line + 3.0))]
    rows = rows_of(recording(imap, vehicles), imap)
    gaps = standstill_gaps(rows)
    assert len(gaps) == 2 * 30
    assert sorted(set(np.round(gaps, 6))) == [-0.5, 2.5]
    stats = spacing_stats(rows).iloc[0]
    assert stats["standstill_gap_median_m"] == pytest.approx(1.0)
    assert stats["standstill_follower_steps"] == 60


def test_sumo_stands_its_min_gap_behind_a_standing_leader(short_recording, imap):
    """SUMO's Krauss drivers stop their 2.5 m minGap behind a standing leader (the median of
    every follower-step, within lane-keeping noise), and none overlaps."""
    from inttrajsim.macro import standstill_gaps

    gaps = standstill_gaps(rows_of(short_recording, imap))
    assert len(gaps) > 100
    assert np.median(gaps) == pytest.approx(2.5, abs=0.3) and gaps.min() > 0.0
