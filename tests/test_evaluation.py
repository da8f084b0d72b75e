"""`inttrajsim evaluate` and `ssm-check`, the table writers, macro statistics and divergences."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from inttrajsim.cli import main
from inttrajsim.evaluation import evaluate
from inttrajsim.macro import compare_distributions, js_divergence, kl_divergence
from inttrajsim.recording import write_recording
from inttrajsim.ssm import ttc_cross_check
from inttrajsim.tables import paper_table, side_by_side, to_latex, to_markdown


@pytest.fixture(scope="module")
def evaluated(short_recording, imap):
    return evaluate(short_recording, imap)


def test_divergences_on_known_distributions():
    p = np.array([5, 5])
    assert kl_divergence(p, p) == pytest.approx(0.0, abs=1e-12)
    assert js_divergence(p, p) == pytest.approx(0.0, abs=1e-12)
    assert kl_divergence([0.5, 0.5], [0.9, 0.1]) == pytest.approx(
        0.5 * np.log(0.5 / 0.9) + 0.5 * np.log(0.5 / 0.1), rel=1e-4)
    assert js_divergence([1, 0], [0, 1]) == pytest.approx(1.0, abs=1e-4)
    assert js_divergence([1, 0], [0, 1]) == js_divergence([0, 1], [1, 0])
    # a shifted histogram is farther than a slightly perturbed one
    base = np.array([1, 4, 6, 4, 1])
    assert js_divergence(base, np.roll(base, 2)) > js_divergence(base, base + [0, 1, 0, 0, 0])


def test_standing_still_and_sub_millimetre_noise_share_the_acceleration_bin():
    from inttrajsim.macro import ACCEL_BINS, _histogram

    still = _histogram(np.zeros(100), ACCEL_BINS)
    noise = _histogram(np.random.default_rng(0).normal(0.0, 1e-3, 100), ACCEL_BINS)
    assert js_divergence(still, noise) == pytest.approx(0.0, abs=1e-9)
    assert still.argmax() == len(ACCEL_BINS) // 2 - 1 and still.max() == 100


def test_distributions_compare_to_themselves_as_zero(evaluated):
    d = evaluated.distributions
    assert set(d["quantity"]) == {"speed_mps", "accel_mps2", "travel_time_s"}
    per_row = d[(d["quantity"] == "speed_mps") & (d["group"] == "all")]["count"].sum()
    assert per_row == len(evaluated.rows.frame)  # every row in some bin
    same = compare_distributions(d, d)
    assert np.allclose(same[["kl_nats", "js_bits"]], 0.0, atol=1e-12)


def test_macro_statistics(evaluated, short_recording):
    frame = short_recording.frame
    m = evaluated.macro
    movement = m[m["scope"] == "movement"].pivot(index="key", columns="statistic", values="value")
    assert movement.loc["all", "vehicles"] == frame["vehicle_id"].nunique()
    assert len(movement) == 10  # nine movements and all
    assert (movement["travel_time_p95_s"] >= movement["travel_time_mean_s"] - 1e-9).all()
    assert (movement["control_delay_mean_s"] > 0).all()
    queues = m[m["scope"] == "approach"].pivot(index="key", columns="statistic", values="value")
    assert set(queues.index) == {"EB", "WB", "NB"}
    assert (queues["queue_max_veh"] >= 1).all()  # a red phase queues someone on each approach


def test_table_writers(evaluated):
    table = evaluated.table
    body = table[table["Trajectory Cluster"] != "Total"]
    total = table[table["Trajectory Cluster"] == "Total"].iloc[0]
    assert total["Total Count"] == body["Total Count"].sum()
    assert total["TTC Events"] == body["TTC Events"].sum()
    md = to_markdown(table)
    assert md.count("\n") == len(table) + 2 and "| L on WBL |" in md
    assert to_markdown(table, "Caption").startswith("Caption\n\n|")
    tex = to_latex(table, "caption", "tab:x")
    for token in (r"\toprule", r"\midrule", r"\bottomrule", r"\label{tab:x}", r"(0.0\%)"):
        assert token in tex
    paper = paper_table("sumo")
    assert paper["Total Count"].iloc[-1] == 1026
    both = side_by_side(table, paper)
    assert {"Total Count (ours)", "Total Count (paper)"} <= set(both.columns)


def test_evaluate_command_writes_every_file(short_recording, tmp_path, capsys):
    frame = short_recording.frame
    rec = tmp_path / "rec"
    write_recording(short_recording, rec)
    out = tmp_path / "eval"
    assert main(["evaluate", str(rec), "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert names == {"table.csv", "table.md", "table.tex", "vehicles.parquet", "events.csv",
                     "macro.csv", "distributions.csv", "table_vs_paper.csv", "table_vs_paper.md",
                     "evaluation.json", "outcomes.csv", "startup.csv"}
    vehicles = pd.read_parquet(out / "vehicles.parquet")
    assert len(vehicles) == frame["vehicle_id"].nunique()
    assert json.loads((out / "evaluation.json").read_text())["recording_sha256"] == \
        json.loads((rec / "recording.json").read_text())["parquet_sha256"]
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "no complete recording" in capsys.readouterr().err


def test_ssm_cross_check_reruns_the_same_traffic(short_recording, imap):
    pairs, summary = ttc_cross_check(short_recording, imap)
    assert list(summary.columns) == ["movement_pair", "ssm_conflicts", "our_events",
                                     "ssm_min_ttc_s", "our_min_ttc_s"]
    assert (pairs["ssm_min_ttc_s"].dropna() < 1.0).all()
    assert summary["ssm_conflicts"].sum() == (pairs["ssm_type"] != "").sum()
