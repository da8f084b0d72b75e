"""The realism score over many rollouts (realism.py) and the sweep's tables of it, of the spread
over repetitions and of the plans' ranking under sampling noise: known answers on hand-made
quantities and tidy tables, and synthetic vehicles on the real map."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from inttrajsim.errors import InputError
from inttrajsim.realism import (EVENTS, GROUPS, QUANTITIES, SMOOTHING, TTC_CAP_S,
                                WAYMO_2025_WEIGHTS, WAYMO_TERMS, WEIGHTS, realism_score,
                                step_quantities, time_to_collision)
from inttrajsim.sweep import (EVENTS_NAME, QUANTITIES_NAME, ROLLOUTS_DIR, ROWS_NAME,
                              VEHICLES_PATH, RolloutSpec, ranking_agreement, realism_current,
                              realism_inputs, realism_summary, realism_table, spread_table,
                              write_realism)
from synthetic import constant_speed, link_of, recording, stop_line_s, vehicle


def quantities(speeds, events, ids=("a", "b")):
    """Per-step quantities of len(ids) vehicles (``speeds`` split evenly among them, the other
    quantities constant) and their event flags."""
    rows = pd.DataFrame({"vehicle_id": np.repeat(list(ids), len(speeds) // len(ids)),
                         "speed_mps": speeds, "accel_mps2": 0.0, "nearest_vehicle_m": 20.0,
                         "ttc_s": TTC_CAP_S, "off_lane_m": 0.1})
    flags = pd.DataFrame(events, index=pd.Index(list(ids), name="vehicle_id"))
    return rows, flags


NO_EVENTS = {"collision": [False, False], "off_map": [False, False],
             "red_light_violation": [False, False]}


# --------------------------------------------------------------------------- weights


def test_weights_are_the_2025_challenge_weights_on_our_terms():
    """The challenge's groups (kinematic 0.20, interactive 0.45, map 0.35) and every feature
    taken by exactly one term; each term scored and weighted."""
    assert sum(WAYMO_2025_WEIGHTS.values()) == pytest.approx(1.0)
    assert sum(WEIGHTS.values()) == pytest.approx(1.0)
    taken = [f for features in WAYMO_TERMS.values() for f in features]
    assert sorted(taken) == sorted(WAYMO_2025_WEIGHTS)
    groups = {g: sum(WEIGHTS[t] for t in terms) for g, terms in GROUPS.items()}
    assert groups == pytest.approx({"kinematic": 0.20, "interactive": 0.45, "map": 0.35})
    assert WEIGHTS == pytest.approx({
        "speed_mps": 0.10, "accel_mps2": 0.10, "nearest_vehicle_m": 0.10, "collision": 0.25,
        "ttc_s": 0.10, "off_map": 0.25, "off_lane_m": 0.05, "red_light_violation": 0.05})
    assert set(WEIGHTS) == set(QUANTITIES) | set(EVENTS)


# --------------------------------------------------------------------------- the score


def test_realism_score_known_answers():
    """A driver identical to SUMO scores the ceiling; one bin off in speed and the opposite
    event lowers exactly those terms."""
    events = {**NO_EVENTS, "off_map": [False, True]}
    truth = quantities(np.full(10, 5.2), events)
    same = realism_score(truth, [truth])
    n_bins = len(QUANTITIES["speed_mps"]) - 1
    assert same["speed_mps"] == pytest.approx((5 + SMOOTHING) / (5 + SMOOTHING * n_bins))
    assert same["off_map"] == pytest.approx((1 + SMOOTHING) / (1 + 2 * SMOOTHING))
    assert same["score"] == pytest.approx(sum(WEIGHTS[t] * same[t] for t in WEIGHTS))
    other = realism_score(truth, [quantities(np.full(10, 6.2), NO_EVENTS)])
    assert other["speed_mps"] == pytest.approx(SMOOTHING / (5 + SMOOTHING * n_bins))
    assert other["accel_mps2"] == same["accel_mps2"] and other["ttc_s"] == same["ttc_s"]
    assert other["off_map"] < same["off_map"] and other["score"] < same["score"]


def test_more_rollouts_that_cover_the_truth_score_higher():
    """Two rollouts in SUMO's speed bin beat one in it and one a bin off."""
    truth = quantities(np.full(10, 5.2), NO_EVENTS)
    off = quantities(np.full(10, 6.2), NO_EVENTS)
    both = realism_score(truth, [truth, truth])
    half = realism_score(truth, [truth, off])
    assert both["rollouts"] == half["rollouts"] == 2
    assert both["speed_mps"] > half["speed_mps"] and both["score"] > half["score"]


# --------------------------------------------------------------------------- time to collision


def test_time_to_collision_of_pairs_known_answers():
    """Eastbound at 10 m/s: a vehicle 15 m ahead (front to rear) at 5 m/s is 3 s away; one
    driving away is the cap; behind, beside, or crossing at a right angle is no one ahead."""
    east, north = 0.0, np.pi / 2
    offset = np.array([[20.0, 0.0], [20.0, 0.0], [-20.0, 0.0], [20.0, 3.0], [20.0, 0.0]])
    heading = np.full(5, east)
    other_heading = np.array([east, east, east, east, north])
    other_speed = np.array([5.0, 12.0, 5.0, 5.0, 5.0])
    ttc, gap = time_to_collision(offset, heading, other_heading, np.full(5, 10.0), other_speed)
    assert ttc[:2] == pytest.approx([3.0, TTC_CAP_S]) and gap[:2] == pytest.approx([15.0, 15.0])
    assert np.isinf(ttc[2:]).all() and np.isinf(gap[2:]).all()


def test_per_step_ttc_of_a_follower_closing_in_on_its_leader(imap):
    """Fronts 20 m apart on one lane, 10 m/s behind 5 m/s: the gap of 15 m closes 0.5 m a
    step, so the TTC is 3 s, then 0.1 s less each step; the leader has no one ahead."""
    ebt = link_of(imap, "EB", "T", "EBT")
    stop = stop_line_s(imap, ebt)
    rows, flags = _quantities_of(imap, [
        vehicle(imap, "lead", ebt, constant_speed(stop - 60, 5.0, 30)),
        vehicle(imap, "follow", ebt, constant_speed(stop - 80, 10.0, 30))])
    follow = rows[rows["vehicle_id"] == "follow"]
    assert follow["ttc_s"].to_numpy() == pytest.approx(3.0 - 0.1 * np.arange(30))
    assert (rows.loc[rows["vehicle_id"] == "lead", "ttc_s"] == TTC_CAP_S).all()
    assert follow["nearest_vehicle_m"].to_numpy() == pytest.approx(20.0 - 0.5 * np.arange(30))
    assert not flags["collision"].any()


def _quantities_of(imap, vehicles):
    from inttrajsim.evaluation import evaluate

    result = evaluate(recording(imap, vehicles).with_meta(vehicles={"removed": {}}), imap)
    return step_quantities(result.rows, result.vehicles, imap)


def test_a_footprint_collision_of_rotated_boxes_whose_centres_are_apart(imap):
    """Two cars in the eastbound left turn, fronts 4 m apart along the curve: their boxes,
    turned 46 and 71 degrees, overlap although their centres are more than 4 m apart (the
    old centre test, closer than 1.8 m, saw nothing)."""
    left = imap.movements[("EB", "L")][0]
    start = stop_line_s(imap, left) + 8.0
    rows, flags = _quantities_of(imap, [
        vehicle(imap, "lead", left, constant_speed(start, 2.0, 10)),
        vehicle(imap, "follow", left, constant_speed(start - 4.0, 2.0, 10))])
    assert (rows["nearest_vehicle_m"] > 4.0).all()
    assert flags["collision"].to_dict() == {"follow": True, "lead": True}


# --------------------------------------------------------------------------- the sweep's table


def _rollout(root, spec, rows, flags):
    folder = root / ROLLOUTS_DIR / spec.name
    folder.mkdir(parents=True)
    write_realism(folder, rows, flags)
    (folder / ROWS_NAME).touch()  # finished (realism_table reads no rows)


def _specs(label, reps):
    return [RolloutSpec(label, label, None, "paper", 1, r) for r in range(reps)]


def test_the_ceiling_is_sumo_against_its_own_seeds_with_as_many_rollouts(tmp_path):
    """SUMO's repetition 0 is the truth, its repetitions 1 and 2 the ceiling's rollouts. A
    driver whose first two repetitions are those scores the ceiling (its third is not used);
    one a speed bin off scores lower; with SUMO's repetition 0 alone, the ceiling is the
    truth against itself."""
    truth = quantities(np.full(10, 5.2), NO_EVENTS)
    seeds = [quantities(np.r_[np.full(5, 5.2), np.full(5, 7.7)], NO_EVENTS),
             quantities(np.full(10, 4.6), NO_EVENTS)]
    off = quantities(np.full(10, 9.9), NO_EVENTS)
    sumo, copy, wrong = _specs("sumo", 3), _specs("copy", 3), _specs("wrong", 1)
    for spec, data in zip(sumo + copy + wrong, [truth, *seeds, *seeds, off, off]):
        _rollout(tmp_path, spec, *data)
    table = realism_table(tmp_path, sumo + copy + wrong).set_index("label")
    ceiling = realism_score(truth, seeds)["score"]
    assert table.loc["copy", "ceiling_kind"] == "sumo seeds"
    assert table.loc["copy", "rollouts"] == 2
    assert table.loc["copy", "score"] == pytest.approx(ceiling)
    assert table.loc["copy", "ceiling"] == pytest.approx(ceiling)
    assert table.loc["copy", "relative"] == pytest.approx(1.0)
    # one rollout: scored against SUMO's repetition 1 alone, the same K
    assert table.loc["wrong", "rollouts"] == 1
    assert table.loc["wrong", "ceiling"] == pytest.approx(
        realism_score(truth, seeds[:1])["score"])
    assert table.loc["wrong", "relative"] < 1.0
    assert set(WEIGHTS) <= set(table.columns)
    # SUMO without repetitions: the fallback, marked
    alone = realism_table(tmp_path, sumo[:1] + copy).set_index("label")
    assert alone.loc["copy", "ceiling_kind"] == "self" and alone.loc["copy", "rollouts"] == 3
    assert alone.loc["copy", "ceiling"] == pytest.approx(
        realism_score(truth, [truth] * 3)["score"])


def test_realism_summary_interval_over_demands():
    realism = pd.DataFrame({"label": "m", "plan": "paper", "seed": [1, 2, 3],
                            "rollouts": [2.0, 2.0, 3.0], "score": [0.4, 0.45, 0.5],
                            "ceiling": 0.5, "ceiling_kind": ["sumo seeds", "sumo seeds", "self"],
                            "relative": [0.8, 0.9, 1.0]})
    row = realism_summary(realism).iloc[0]
    half = 4.30265273 * 0.1 / np.sqrt(3)  # t(0.975, 2) x s / sqrt(n)
    assert (row["demands"], row["rollouts"], row["ceiling_kind"]) == (3, 2, "self+sumo seeds")
    assert row["relative"] == pytest.approx(0.9)
    assert (row["relative_low"], row["relative_high"]) == pytest.approx((0.9 - half, 0.9 + half))


# --------------------------------------------------------------------------- old rollout folders


def test_a_rollout_with_older_realism_files_is_computed_again_and_kept(imap, tmp_path):
    """Files without the version (as a finished rollout of the older code left them: no TTC,
    the centre-distance collision) are computed again from the recording and the evaluation,
    written back, and then read as stored; an evaluation without footprint contact names the
    command that fixes it."""
    from inttrajsim.evaluation import evaluate_dir
    from inttrajsim.recording import write_recording

    ebt = link_of(imap, "EB", "T", "EBT")
    s = constant_speed(stop_line_s(imap, ebt) - 40, 10.0, 30)
    rec = recording(imap, [vehicle(imap, "lead", ebt, s), vehicle(imap, "close", ebt, s - 4.0)])
    folder = tmp_path / "rollout"
    write_recording(rec.with_meta(kind="synthetic", vehicles={"removed": {}}), folder)
    result, _ = evaluate_dir(folder, folder / "evaluation", imap)
    rows, flags = step_quantities(result.rows, result.vehicles, imap)
    rows.drop(columns="ttc_s").to_parquet(folder / QUANTITIES_NAME, index=False)
    flags.assign(collision=False).to_parquet(folder / EVENTS_NAME)
    assert not realism_current(folder)
    again, again_flags = realism_inputs(folder, imap)
    assert realism_current(folder)
    pd.testing.assert_frame_equal(again, rows)
    pd.testing.assert_frame_equal(again_flags, flags)
    assert again_flags["collision"].all()  # 4 m apart: the boxes overlap by 1 m
    stored, stored_flags = realism_inputs(folder, imap)
    pd.testing.assert_frame_equal(stored, rows)
    pd.testing.assert_frame_equal(stored_flags, flags)
    # an evaluation from before footprint contact
    (folder / QUANTITIES_NAME).unlink()
    vehicles = pd.read_parquet(folder / VEHICLES_PATH)
    vehicles.drop(columns="footprint_contact").to_parquet(folder / VEHICLES_PATH, index=False)
    with pytest.raises(InputError, match="evaluate it again: `inttrajsim evaluate"):
        realism_inputs(folder, imap)


# --------------------------------------------------------------------------- spread, ranking


def _tidy(label, plan, seed, rep, delay, p95=30.0, queues=(3.0, 4.0)):
    rows = [("movement all", "control_delay_mean_s", delay),
            ("movement all", "travel_time_p95_s", p95),
            *((f"approach {a}", "queue_max_veh", q) for a, q in zip(("EB", "NB"), queues)),
            ("approach EB", "cycles", 99.0)]
    return [{"label": label, "plan": plan, "seed": seed, "repetition": rep, "source": "macro",
             "cluster": c, "metric": m, "value": v} for c, m, v in rows]


def test_spread_over_repetitions_beside_sumos():
    """SUMO's delays 10, 12, 14 (std 2), the driver's 10, 14, 18 (std 4): ratio 2; the
    longest queue is the largest of any approach; a demand run once has no spread."""
    rows = []
    for r, (ref, own) in enumerate(zip((10.0, 12.0, 14.0), (10.0, 14.0, 18.0))):
        rows += _tidy("sumo", "paper", 1, r, ref, queues=(5.0, 7.0 + r))
        rows += _tidy("m", "paper", 1, r, own, p95=30.0 + 2 * r, queues=(9.0 + 3 * r, 1.0))
    rows += _tidy("m", "paper", 2, 0, 50.0)
    spread = spread_table(pd.DataFrame(rows)).set_index(["label", "metric"])
    assert set(spread["seed"]) == {1}
    delay = spread.loc[("m", "control_delay_mean_s")]
    assert (delay["repetitions"], delay["reference_repetitions"]) == (3, 3)
    assert (delay["mean"], delay["std"], delay["reference_std"], delay["ratio"]) == (
        pytest.approx(14.0), pytest.approx(4.0), pytest.approx(2.0), pytest.approx(2.0))
    queue = spread.loc[("m", "queue_max_veh")]
    assert (queue["std"], queue["reference_std"], queue["ratio"]) == (
        pytest.approx(3.0), pytest.approx(1.0), pytest.approx(3.0))
    p95 = spread.loc[("m", "travel_time_p95_s")]
    assert p95["std"] == pytest.approx(2.0) and np.isnan(p95["ratio"])  # SUMO's is 0
    assert spread.loc[("sumo", "control_delay_mean_s"), "ratio"] == pytest.approx(1.0)


def test_ranking_agreement_under_sampling_noise():
    """SUMO ranks plan a (delay 10) before b (20). Driver 'steady' always does: share 1, tau
    1. Driver 'coin' has a's repetitions at 10 and 30 on one demand: half the resamples rank
    a last (tau -1), so the mean tau is 2 x share - 1. A driver on one plan has no ranking."""
    rows = _tidy("sumo", "a", 1, 0, 10.0) + _tidy("sumo", "a", 1, 1, 12.0)
    rows += _tidy("sumo", "b", 1, 0, 20.0)
    rows += _tidy("steady", "a", 1, 0, 11.0) + _tidy("steady", "a", 1, 1, 13.0)
    rows += _tidy("steady", "b", 1, 0, 25.0)
    rows += _tidy("coin", "a", 1, 0, 10.0) + _tidy("coin", "a", 1, 1, 30.0)
    rows += _tidy("coin", "b", 1, 0, 20.0)
    rows += _tidy("lonely", "a", 1, 0, 10.0)
    table = pd.DataFrame(rows)
    ranking = ranking_agreement(table).set_index("label")
    assert list(ranking.index) == ["coin", "steady"]
    assert ranking.loc["steady", ["identical_share", "mean_tau"]].tolist() == [1.0, 1.0]
    coin = ranking.loc["coin"]
    assert (coin["plans"], coin["demands"], coin["resamples"]) == (2, 1, 1000)
    assert coin["identical_share"] == pytest.approx(0.5, abs=0.06)  # 1000 fair coins: sd 0.016
    assert coin["mean_tau"] == pytest.approx(2 * coin["identical_share"] - 1)
    again = ranking_agreement(table).set_index("label")
    assert again.loc["coin", "identical_share"] == coin["identical_share"]  # seeded
