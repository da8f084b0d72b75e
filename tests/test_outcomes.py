"""How every vehicle left, its backward travel and queue start-up: synthetic vehicles on the
real map with a known answer, and SUMO's own ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from inttrajsim.metrics import rows_of
from inttrajsim.outcomes import EXIT_KINDS, outcome_summary, queue_startup, vehicle_outcomes
from synthetic import constant_speed, link_of, recording, stop_line_s, vehicle


def outcomes_of(imap, vehicles, timeline=None, removed=None):
    rec = recording(imap, vehicles, timeline).with_meta(vehicles={"removed": removed or {}})
    return vehicle_outcomes(rows_of(rec, imap), imap).set_index("vehicle_id")


def test_exit_lane_back_across_entry_and_removals(imap):
    ebt = link_of(imap, "EB", "T", "EBT")
    stop = stop_line_s(imap, ebt)
    through = vehicle(imap, "through", ebt, constant_speed(stop - 40, 10.0, 100))
    forward = constant_speed(stop - 40, 10.0, 31)  # to 10 m before the stop line
    back = forward[-1] - 5.0 * 0.1 * np.arange(1, 100)  # then 5 m/s backwards, 49.5 m
    reverses = vehicle(imap, "reverses", ebt, np.r_[forward, [forward[-1]] * 20, back])
    drifts = vehicle(imap, "drifts", ebt, constant_speed(stop - 40, 10.0, 20))
    out = outcomes_of(imap, [through, reverses, drifts], removed={"off_map": ["drifts"]})
    assert out.loc["through", "exit"] == "exit_lane"
    assert out.loc["through", "max_backward_m"] == pytest.approx(0.0, abs=1e-6)
    assert out.loc["reverses", "exit"] == "back_across_entry"
    assert out.loc["reverses", "max_backward_m"] == pytest.approx(49.5, abs=0.6)
    assert out.loc["drifts", "exit"] == "off_map"
    summary = outcome_summary(out.reset_index())
    assert [summary[k] for k in EXIT_KINDS[:4]] == [1, 1, 0, 1]
    assert summary["backward > 5 m"] == 1
    # all three start on one spot of one lane: their footprints overlap
    assert out["footprint_contact"].all() and summary["footprint contact"] == 3


def test_footprint_contact_per_vehicle(imap):
    """A follower 4 m behind its leader (front to front) overlaps it by 1 m; a third vehicle
    20 m behind touches nobody."""
    ebt = link_of(imap, "EB", "T", "EBT")
    s = constant_speed(stop_line_s(imap, ebt) - 40, 10.0, 30)
    out = outcomes_of(imap, [vehicle(imap, "lead", ebt, s), vehicle(imap, "close", ebt, s - 4.0),
                             vehicle(imap, "far", ebt, s - 24.0)])
    assert out["footprint_contact"].to_dict() == {"close": True, "far": False, "lead": True}
    summary = outcome_summary(out.reset_index())
    assert summary["footprint contact"] == 2
    assert summary["footprint contact %"] == pytest.approx(66.67)
    # a per-vehicle table without the column (an evaluation's) keeps the old row
    assert "footprint contact" not in outcome_summary(
        out.drop(columns="footprint_contact").reset_index())


def test_queue_start_up_time(imap):
    """A queue leader standing 2 m before its stop line starts 1 s after the green and
    accelerates at 2 m/s^2: it has moved 1 m forward 2 s after the green."""
    ebt = link_of(imap, "EB", "T", "EBT")
    stop = stop_line_s(imap, ebt)
    green_step = 100
    v = np.r_[np.zeros(green_step + 10), np.minimum(2.0 * 0.1 * np.arange(1, 80), 13.0)]
    s = stop - 2.0 + np.cumsum(np.r_[0.0, v[1:]] * 0.1)
    leader = vehicle(imap, "leader", ebt, s)
    red, green = "r" * imap.n_links, "".join(
        "G" if k in imap.movements[("EB", "T")] else "r" for k in range(imap.n_links))
    rec = recording(imap, [leader], [[0, red], [green_step, green]])
    table = queue_startup(rows_of(rec, imap), imap).set_index("approach")
    assert table.loc["EB", "green onsets with a queue"] == 1
    assert table.loc["EB", "median start-up (s)"] == pytest.approx(2.0, abs=0.15)
    assert table.loc["EB", "never started"] == 0
    assert table.loc["NB", "green onsets with a queue"] == 0


def test_sumo_vehicles_all_leave_on_exit_lanes_and_start_promptly(short_recording, imap):
    rows = rows_of(short_recording, imap)
    out = vehicle_outcomes(rows, imap)
    leaving = out[~out["vehicle_id"].isin(short_recording.vehicles["still_in_network_at_end"])]
    assert (leaving["exit"] == "exit_lane").all()
    assert out["max_backward_m"].max() < 0.05
    assert not out["footprint_contact"].any()
    startup = queue_startup(rows, imap)
    assert startup["green onsets with a queue"].sum() > 0 and startup["never started"].sum() == 0
    assert startup["median start-up (s)"].max() < 3.0
