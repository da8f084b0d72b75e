"""Ground-truth recordings from real SUMO: schema, study area, map matching, kinematics, I/O."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from inttrajsim.errors import InputError
from inttrajsim.sumo_run import DIAGNOSTIC_COLUMNS
from inttrajsim.intersection_map import STUDY_HALF_WIDTH
from inttrajsim.recording import COLUMNS, SCHEMA, Recording, read_recording, write_recording


@pytest.fixture(scope="module")
def by_vehicle(short_recording):
    frame = short_recording.frame
    return frame.sort_values(["vehicle_id", "step"], kind="stable").reset_index(drop=True)


def test_schema_no_nan_and_consecutive_steps(short_recording):
    frame = short_recording.frame
    assert tuple(c for c in frame.columns if c not in DIAGNOSTIC_COLUMNS) == COLUMNS
    assert len(frame) > 10_000 and frame["vehicle_id"].nunique() > 50
    assert not frame[list(COLUMNS)].isna().any().any()
    for name in ("x", "y", "heading", "speed", "accel", "time"):
        assert np.isfinite(frame[name]).all()
    gaps = frame.groupby("vehicle_id")["step"].diff().dropna()
    assert (gaps == 1).all()  # strictly increasing, one row per step while in the study area
    np.testing.assert_allclose(frame["time"], frame["step"] * 0.1, atol=1e-9)
    assert set(frame["controller"]) == {"sumo"}
    assert set(frame["approach"]) == {"EB", "WB", "NB"}
    assert set(frame["maneuver"]) == {"L", "T", "R"}
    assert set(frame["signal"]) <= {"r", "y", "g", "G", ""}


def test_rows_cover_the_study_area_from_entry_to_exit(by_vehicle):
    inside = np.max(np.abs(by_vehicle[["x", "y"]].to_numpy()), axis=1) <= STUDY_HALF_WIDTH
    assert inside.all()
    first = by_vehicle.groupby("vehicle_id").head(1)
    # the first row is within one step (<= 1.4 m at 13.4 m/s) of the study square's edge
    edge = STUDY_HALF_WIDTH - np.max(np.abs(first[["x", "y"]].to_numpy()), axis=1)
    assert edge.max() < 1.4


def test_positions_map_match_onto_the_lanes_sumo_has_them_on(by_vehicle, imap):
    """Away from lane ends (where SUMO's lane switch and our geometry can differ by one step)
    and off lane changes (lateral offset 0), our map matching agrees with SUMO everywhere."""
    f = by_vehicle
    same = (f["lane_id"] == f["sumo_lane_id"]).to_numpy()
    assert same.mean() > 0.995
    xy = f[["x", "y"]].to_numpy()
    ends = {lid: lane.centre_line.points[[0, -1]] for lid, lane in imap.lanes.items()}
    end_dist = np.array([np.min(np.linalg.norm(ends[lid] - p, axis=1))
                         for lid, p in zip(f["sumo_lane_id"], xy)])
    clear = (f["sumo_lateral"].to_numpy() == 0) & (end_dist > 1.5)
    assert clear.mean() > 0.5  # vehicles queued at a stop line stand near a lane end
    assert same[clear].all()
    assert (f["in_junction"] == f["sumo_lane_id"].str.startswith(":")).mean() > 0.995


def test_speed_and_accel_from_positions_agree_with_sumo(by_vehicle):
    """SUMO moves a vehicle by speed * 0.1 s along its lane (Euler update), so on straight lanes
    with no lateral motion our causal differences equal SUMO's speed and acceleration to
    rounding. Lane changes (1.6 m/s sideways over 2 s) and the curves of junction lanes add
    lateral displacement that SUMO's longitudinal speed leaves out: there we allow 0.15 m/s."""
    f = by_vehicle
    g = f.groupby("vehicle_id")
    on_leg = ~f["sumo_lane_id"].str.startswith(":")
    steady = (f["sumo_lateral"] == 0) & on_leg
    for lag in (1, 2):
        steady &= g["sumo_lateral"].shift(lag).eq(0) & on_leg.groupby(f["vehicle_id"]).shift(
            lag, fill_value=False)
    assert steady.mean() > 0.8
    np.testing.assert_allclose(f.loc[steady, "speed"], f.loc[steady, "sumo_speed"], atol=1e-9)
    np.testing.assert_allclose(f.loc[steady, "accel"], f.loc[steady, "sumo_accel"], atol=1e-6)
    speed_err = (f["speed"] - f["sumo_speed"]).abs()
    assert speed_err.quantile(0.99) < 0.15


def test_signal_and_links(by_vehicle):
    f = by_vehicle
    on_exit = f["lane_id"].str.endswith(tuple(f"_out_{i}" for i in range(3))) & ~f["in_junction"]
    assert (f.loc[on_exit, "signal"] == "").all()
    assert (f.loc[~on_exit & (f["lane_id"] != ""), "signal"] != "").all()
    wbl = f[(f["approach"] == "WB") & (f["maneuver"] == "L")]
    assert "g" in set(wbl["signal"])  # the permissive WB left
    assert "g" not in set(f.loc[f["approach"] != "WB", "signal"])


def test_sidecar_accounts_for_every_vehicle(short_recording, paper_plan):
    frame, meta = short_recording.frame, short_recording.meta
    v = meta["vehicles"]
    assert v["recorded"] == frame["vehicle_id"].nunique()
    assert v["inserted"] == v["recorded"] + len(v["never_in_study_area"])
    assert v["still_in_network_at_end"] == []
    scenario = meta["scenario"]
    assert scenario["seed"] == 1 and scenario["duration_s"] == 400.0
    assert scenario["plan"]["sha256"] == paper_plan.sha256
    assert meta["driver"] == "sumo" and meta["checkpoint_sha256"] is None
    assert meta["signal_timeline"][0][1] == paper_plan.phases[0].state


def test_write_read_roundtrip_and_corruption(short_recording, tmp_path):
    frame = short_recording.frame
    write_recording(short_recording, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["approaching.parquet",
                                                          "recording.json", "recording.parquet"]
    back = read_recording(tmp_path)
    expected = frame[list(COLUMNS)].sort_values(["step", "vehicle_id"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(back.frame, expected, check_dtype=False)
    assert [f.name for f in SCHEMA] == list(back.frame.columns)
    assert back.meta["rows"] == len(frame)
    pd.testing.assert_frame_equal(back.approaching, short_recording.approaching,
                                  check_dtype=False)

    extra = tmp_path / "approaching.parquet"
    whole = extra.read_bytes()
    extra.write_bytes(whole[:-10])
    with pytest.raises(InputError, match="approaching.parquet does not match the checksum"):
        read_recording(tmp_path)
    extra.write_bytes(whole)
    write_recording(Recording(frame, short_recording.meta), tmp_path)  # without the table
    assert not extra.exists() and "approaching_sha256" not in read_recording(tmp_path).meta

    parquet = tmp_path / "recording.parquet"
    data = parquet.read_bytes()
    parquet.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="checksum"):
        read_recording(tmp_path)
    (tmp_path / "recording.json").write_text("{not json")
    with pytest.raises(InputError, match="corrupted"):
        read_recording(tmp_path)
    (tmp_path / "recording.json").unlink()
    with pytest.raises(InputError, match="no complete recording"):
        read_recording(tmp_path)


def test_the_approaching_table_holds_each_vehicle_until_it_enters(short_recording, imap):
    """Every row of the approaching table lies outside the study area, and each vehicle that
    entered has its rows up to the step before its first recorded one, with the Recording's
    speed continuing from them."""
    frame, far = short_recording.frame, short_recording.approaching
    assert len(far) > 1000
    assert not imap.in_study_area(far[["x", "y"]].to_numpy()).any()
    last_far = far.groupby("vehicle_id")["step"].max()
    first = frame.groupby("vehicle_id")["step"].min()
    entered = last_far.index.intersection(first.index)
    assert len(entered) > 0.9 * len(first)
    assert (last_far[entered] + 1 == first[entered]).all()
    steps = far.groupby("vehicle_id")["step"].agg(["min", "max", "count"])
    assert (steps["max"] - steps["min"] + 1 == steps["count"]).all()  # every step, no gaps
    moving = far[far["speed"] > 0]
    assert 5.0 < moving["speed"].median() < 20.0


def test_failed_write_leaves_no_partial_file(short_recording, tmp_path, monkeypatch):
    import inttrajsim.recording as recording

    def broken(table, where, **kwargs):
        with open(where, "wb") as f:
            f.write(b"PAR1 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(recording.pq, "write_table", broken)
    with pytest.raises(OSError, match="disk full"):
        write_recording(short_recording, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_invalid_tables_are_refused(short_recording, tmp_path):
    frame, meta = short_recording.frame, short_recording.meta
    bad = frame.copy()
    bad.loc[3, "x"] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_recording(Recording(bad, meta), tmp_path)
    dup = pd.concat([frame.head(5), frame.head(1)])
    with pytest.raises(ValueError, match="repeated steps"):
        write_recording(Recording(dup, meta), tmp_path)
    assert not (tmp_path / "recording.json").exists()
    json.dumps(meta)  # the sidecar is plain JSON


def test_random_stops_make_vehicles_stand_on_a_free_road(imap, paper_plan):
    """Stop-and-go data: vehicles stand still far before the stop line with nobody ahead,
    then go on; the sidecar says so, and the same seed gives the same recording."""
    from inttrajsim.groundtruth import RandomStops, record_ground_truth
    from inttrajsim.metrics import rows_of
    from inttrajsim.scenario import Scenario

    scenario = Scenario(paper_plan, 8, 200.0)
    stops = RandomStops(1.0)
    recording = record_ground_truth(scenario, imap, progress=False, stops=stops)
    frame, meta = recording.frame, recording.meta
    again = record_ground_truth(scenario, imap, progress=False, stops=stops).frame
    pd.testing.assert_frame_equal(frame, again)
    assert meta["random_stops"] == stops.to_json()
    rows = rows_of(recording, imap)
    f = rows.frame
    far = (f["speed"].to_numpy() < 0.1) & (rows.along < -10.0) & (rows.along > -55.0)
    assert f.loc[far, "vehicle_id"].nunique() >= 3
    # every vehicle still reaches its exit: the stops end
    leaving = set(f["vehicle_id"]) - set(meta["vehicles"]["still_in_network_at_end"])
    last = f.groupby("vehicle_id").tail(1).set_index("vehicle_id")
    assert (last.loc[sorted(leaving), "lane_id"].map(lambda lane: imap.lanes[lane].kind)
            == "exit").all()
    # The sidecar's forced stops are SUMO's standing at the stop: no progress along the lane
    # (a lane change under way may still slide the car sideways; checked where the stop lies
    # inside the study area: up to 55 m before the line it may not).
    forced = meta["forced_stops"]
    along = pd.Series(rows.along, index=pd.MultiIndex.from_frame(f[["vehicle_id", "step"]]))
    checked = 0
    for vid, (first, last_step) in forced.items():
        standing = along.loc[vid].loc[first:last_step] if vid in along.index else []
        if len(standing) == last_step - first + 1:
            assert np.ptp(standing.to_numpy()) < 0.05, vid
            checked += 1
    assert checked >= 3


def test_forced_stop_exemplars_known_answer():
    """The exemplars whose future is a forced stop, by hand; none without random stops; a
    stop-and-go recording without the record is refused."""
    from inttrajsim.dataset import (FORCED_KEEP_STEPS, FORCED_LEAD_STEPS, ExemplarSet,
                                    forced_stop_exemplars)

    steps = np.arange(0, 400)
    ex = ExemplarSet({"vehicle": np.r_[np.zeros(400, int), np.ones(400, int)],
                      "step": np.r_[steps, steps]}, {"vehicle_ids": ["a", "b"]})
    meta = {"random_stops": {"fraction": 0.3}, "forced_stops": {"a": [200, 300]}}
    mask = forced_stop_exemplars(ex, meta, "rec")
    expected = np.r_[(steps >= 200 - FORCED_LEAD_STEPS) & (steps < 300 - FORCED_KEEP_STEPS),
                     np.zeros(400, bool)]
    np.testing.assert_array_equal(mask, expected)
    assert not forced_stop_exemplars(ex, {"random_stops": None}, "rec").any()
    with pytest.raises(InputError, match="regenerate it"):
        forced_stop_exemplars(ex, {"random_stops": {"fraction": 0.3}}, "rec")
