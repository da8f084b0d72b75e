"""Gap acceptance of permissive lefts and the nearest-vehicle distance (macro), known answers.

Synthetic vehicles on the real map (tests/synthetic.py): a WB left turner that drives past its
stop line, waits in the junction and then goes, against EB through cars whose fronts pass the
conflict point at chosen times.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from inttrajsim.macro import (conflict_points, footprint_distance, gap_summary, nearest_summary,
                              nearest_vehicle, permissive_gaps, raff_critical_gap)
from inttrajsim.metrics import rows_of

from synthetic import link_of, recording, vehicle

#: The WB left permissive (``g``), EB through and right green: the paper plan's second phase.
PERMISSIVE = "GGGgrrrGGGr"
#: Before it: every link red.
RED = "r" * 11


def _conflict(imap, left: int, oncoming: int) -> pd.Series:
    c = conflict_points(imap)
    return c[(c["left_link"] == left) & (c["oncoming_link"] == oncoming)].iloc[0]


def _oncoming(imap, vid: str, arrival_s: float) -> pd.DataFrame:
    """An EB through car (inner lane) at 10 m/s whose front passes the WB left's first conflict
    point at exactly ``arrival_s`` (a 0.1 s row)."""
    ebt = link_of(imap, "EB", "T", "EBT")
    s_c = _conflict(imap, link_of(imap, "WB", "L", "WBL"), ebt)["s_oncoming"]
    k = int(round(arrival_s * 10))
    return vehicle(imap, vid, ebt, s_c + np.arange(-30, 31) * 1.0, start_step=k - 30)


def _turner(imap, vid: str, go_step: int, start_step: int = 0, wait_s: float = 248.0
            ) -> pd.DataFrame:
    """A WB left turner: from 10 m before its stop line at 6 m/s to ``wait_s`` on its link (in the
    junction, before the first conflict point), standing there until ``go_step``, then on at
    5 m/s."""
    wbl = link_of(imap, "WB", "L", "WBL")
    drive_in = np.linspace(wait_s - 18.0, wait_s, 31)
    stand = np.full(go_step - start_step - 31, wait_s)
    go = wait_s + 0.5 * np.arange(1, 101)
    return vehicle(imap, vid, wbl, np.r_[drive_in, stand, go], start_step=start_step)


def _crossing_s(imap, go_step: int, wait_s: float = 248.0) -> float:
    wbl = link_of(imap, "WB", "L", "WBL")
    first = conflict_points(imap).query("left_link == @wbl")["s_left"].min()
    return (go_step - 1) / 10 + (first - wait_s) / 5.0  # 0.5 m past at go_step


def test_conflict_points_of_the_two_lefts(imap):
    """The WB left meets EB's two through lanes and EB's right (a merge), the EB left WB's two
    through lanes (WB's right goes to another exit lane): each point lies on both centre lines,
    the inner through lane first."""
    c = conflict_points(imap)
    wbl, ebl = link_of(imap, "WB", "L", "WBL"), link_of(imap, "EB", "L", "EBL")
    assert set(c.loc[c["left_link"] == wbl, "oncoming_link"]) == set(imap.movements[("EB", "T")]) \
        | set(imap.movements[("EB", "R")])
    assert set(c.loc[c["left_link"] == ebl, "oncoming_link"]) == set(imap.movements[("WB", "T")])
    for row in c.itertuples():
        for link, s in ((row.left_link, row.s_left), (row.oncoming_link, row.s_oncoming)):
            np.testing.assert_allclose(imap.links[link].centre_line.point_at(s), [row.x, row.y],
                                       atol=1e-6)
    first = c.loc[c.groupby("left_link")["s_left"].idxmin()]
    assert set(first["oncoming_link"]) == {link_of(imap, "EB", "T", "EBT"),
                                           link_of(imap, "WB", "T", "WBT")}


def test_a_turner_that_waits_for_two_cars_then_goes(imap):
    """Green (g) from 10 s; EB cars pass the conflict point at 8 s (before the green: not
    presented), 12 s and 15 s; the turner goes at 16 s and crosses its first conflict point
    before the next car passes at 20 s. Rejected: the lag 10-12 s (2 s) and the gap 12-15 s
    (3 s); accepted: the gap 15-20 s (5 s)."""
    vehicles = [_turner(imap, "turner", go_step=160)] + [
        _oncoming(imap, f"car{t}", t) for t in (8.0, 12.0, 15.0, 20.0)]
    rec = recording(imap, vehicles, [[0, RED], [100, PERMISSIVE]])
    gaps = permissive_gaps(rows_of(rec, imap), imap)
    assert list(gaps["vehicle_id"]) == ["turner"] * 3
    assert list(gaps["approach"]) == ["WB"] * 3
    assert list(gaps["kind"]) == ["lag", "gap", "gap"]
    np.testing.assert_allclose(gaps["start_s"], [10.0, 12.0, 15.0], atol=1e-6)
    np.testing.assert_allclose(gaps["gap_s"], [2.0, 3.0, 5.0], atol=1e-6)
    assert list(gaps["accepted"]) == [False, False, True]
    assert not gaps["censored"].any()
    assert 15.0 < _crossing_s(imap, 160) < 20.0
    s = gap_summary(gaps)
    assert (s["turners"], s["accepted"], s["rejected"]) == (1, 1, 2)
    assert s["accepted_median_s"] == pytest.approx(5.0)
    assert s["rejected_median_s"] == pytest.approx(2.5)
    assert s["accepted_gap_median_s"] == pytest.approx(5.0)
    assert (s["accepted_lags"], s["accepted_censored"]) == (0, 0)


def test_queue_censoring_and_other_states(imap):
    """Two turners queued: the second is ready when the first crosses. No car after them
    before the green ends at 30 s: the second's accepted interval is censored there. A third
    turner crossing on the protected green (G) is not counted."""
    first = _turner(imap, "a", go_step=160)
    second = _turner(imap, "b", go_step=220, start_step=40, wait_s=241.0)
    car = _oncoming(imap, "car", 17.0)
    late = _oncoming(imap, "late", 45.0)
    protected = _turner(imap, "c", go_step=400, start_step=320)
    rec = recording(imap, [first, second, car, late, protected],
                    [[0, RED], [100, PERMISSIVE], [300, "rrrG" + "r" * 7]])
    gaps = permissive_gaps(rows_of(rec, imap), imap)
    assert set(gaps["vehicle_id"]) == {"a", "b"}
    a, b = gaps[gaps["vehicle_id"] == "a"], gaps[gaps["vehicle_id"] == "b"]
    # a: ready at 10 s, goes before the car at 17 s: an accepted lag of 7 s
    np.testing.assert_allclose(a[["start_s", "end_s"]].to_numpy(), [[10.0, 17.0]], atol=1e-6)
    assert a["accepted"].all() and (a["kind"] == "lag").all()
    # b: ready when a crosses; rejects the lag to 17 s, then takes the gap up to the end of g
    t_a = _crossing_s(imap, 160)
    assert list(b["kind"]) == ["lag", "gap"]
    np.testing.assert_allclose(b["start_s"], [t_a, 17.0], atol=1e-6)
    np.testing.assert_allclose(b["end_s"], [17.0, 30.0], atol=1e-6)
    assert list(b["accepted"]) == [False, True] and list(b["censored"]) == [False, True]


def test_gap_invariants(imap):
    """Several turners and a stream: per turner one accepted interval, its last; the intervals
    are contiguous, non-negative, and lie within the green."""
    cars = [_oncoming(imap, f"car{k}", t) for k, t in enumerate((11.0, 11.4, 13.0, 19.0, 24.5))]
    turners = [_turner(imap, "t1", go_step=125), _turner(imap, "t2", go_step=190, start_step=60,
                                                          wait_s=241.0)]
    rec = recording(imap, cars + turners, [[0, RED], [100, PERMISSIVE], [400, RED]])
    gaps = permissive_gaps(rows_of(rec, imap), imap)
    for _, g in gaps.groupby("vehicle_id"):
        assert g["accepted"].sum() == 1 and g["accepted"].iloc[-1]
        np.testing.assert_allclose(g["start_s"].to_numpy()[1:], g["end_s"].to_numpy()[:-1])
        assert g["kind"].iloc[0] == "lag" and (g["kind"].iloc[1:] == "gap").all()
    assert (gaps["gap_s"] >= 0).all()
    assert (gaps["start_s"] >= 10.0).all() and (gaps["end_s"] <= 40.0).all()
    # reading the recording in another row order changes nothing
    shuffled = rec.frame.sample(frac=1.0, random_state=0)
    from inttrajsim.recording import Recording
    again = permissive_gaps(rows_of(Recording(shuffled, rec.meta), imap), imap)
    pd.testing.assert_frame_equal(gaps, again)


def test_raff_critical_gap():
    """Accepted 3, 4, 5 s; rejected 1, 2, 6 s: one accepted shorter than 3.01 s, one rejected
    longer."""
    assert raff_critical_gap([3.0, 4.0, 5.0], [1.0, 2.0, 6.0]) == pytest.approx(3.01)
    assert np.isnan(raff_critical_gap([3.0], []))


def test_footprint_distance_known_answers():
    """5 m x 1.8 m boxes behind their front points: nose to tail, side by side, a crossing car,
    corner to corner, just touching and overlapping."""
    east, north = 0.0, np.pi / 2
    cases = [((10.0, 0.0), east, 5.0), ((0.0, 3.2), east, 1.4), ((3.0, 2.0), north, 2.1),
             ((8.0, 4.0), east, np.hypot(3.0, 2.2)), ((5.0, 0.0), east, 0.0),
             ((3.0, 0.0), east, 0.0), ((0.5, 0.5), north, 0.0)]
    fb = np.array([c[0] for c in cases])
    hb = np.array([c[1] for c in cases])
    d = footprint_distance(np.zeros((len(cases), 2)), np.zeros(len(cases)), fb, hb)
    np.testing.assert_allclose(d, [c[2] for c in cases], atol=1e-9)
    # symmetric
    np.testing.assert_allclose(footprint_distance(fb, hb, np.zeros((len(cases), 2)),
                                                  np.zeros(len(cases))), d, atol=1e-9)


def _frame(rows):
    return pd.DataFrame([{"step": s, "vehicle_id": v, "x": x, "y": y, "heading": h,
                          "speed": 5.0, "lane_id": "", "in_junction": False}
                         for s, v, x, y, h in rows])


def test_nearest_vehicle_by_footprint_not_centre():
    """At step 0, A heads east with its front at the origin; C stands beside it (centres 4 m
    apart, footprints 2.2 m); B heads north just ahead of A (centres 4.65 m apart, footprints
    1 m): A's nearest is B by footprint, C by centre. At step 1 a lone vehicle: NaN."""
    f = _frame([(0, "A", 0.0, 0.0, 0.0), (0, "B", 1.9, 1.0, np.pi / 2),
                (0, "C", 0.0, 4.0, 0.0), (1, "lone", 0.0, 0.0, 0.0)])
    f.index = [10, 11, 12, 13]
    near = nearest_vehicle(f, None)
    assert list(near.index) == [10, 11, 12, 13]
    assert near.loc[10, "nearest_vehicle"] == "B"
    assert near.loc[10, "footprint_m"] == pytest.approx(1.0)
    assert near.loc[10, "centre_m"] == pytest.approx(4.0)
    assert near.loc[11, "nearest_vehicle"] == "A" and near.loc[12, "nearest_vehicle"] == "A"
    assert near.loc[12, "footprint_m"] == pytest.approx(2.2)
    assert near.loc[13, "nearest_vehicle"] == "" and np.isnan(near.loc[13, "footprint_m"])
    assert (near["footprint_m"].dropna() <= near["centre_m"].dropna() + 1e-12).all()
    s = nearest_summary(near)
    assert s["rows"] == 3 and s["contact_share"] == 0.0
    assert s["footprint_p50_m"] == pytest.approx(1.0)


def test_nearest_vehicle_invariants(imap):
    """A random scene on the map: a pair's distances agree both ways; the footprint distance
    never exceeds the centre distance; a brute-force search over every pair finds the same."""
    rng = np.random.default_rng(0)
    n = 60
    f = _frame([(int(s), f"v{k}", x, y, h) for k, (s, x, y, h) in enumerate(zip(
        rng.integers(0, 4, n), rng.uniform(-30, 30, n), rng.uniform(-30, 30, n),
        rng.uniform(-np.pi, np.pi, n)))])
    near = nearest_vehicle(f, None)
    assert (near["footprint_m"] <= near["centre_m"] + 1e-12).all()
    xy, h = f[["x", "y"]].to_numpy(), f["heading"].to_numpy()
    for i in range(n):
        others = np.flatnonzero((f["step"] == f["step"].iloc[i]).to_numpy()
                                & (np.arange(n) != i))
        d = footprint_distance(np.repeat(xy[i:i + 1], len(others), 0), np.repeat(h[i], len(others)),
                               xy[others], h[others])
        assert near["footprint_m"].iloc[i] == pytest.approx(d.min())
        assert near["nearest_vehicle"].iloc[i] == f["vehicle_id"].iloc[others[np.argmin(d)]]
