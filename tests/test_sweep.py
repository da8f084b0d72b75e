"""Sweeps on Dask (real SUMO, 30 s demands) and the seed intervals of their tables."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from inttrajsim.cli import main
from inttrajsim.intervals import (goal_table, headline_table, paired_difference,
                                  seed_intervals, t_interval, verdict)
from inttrajsim.tables import paper_table
from inttrajsim.scenario import plans_dir
from inttrajsim.errors import InputError
from inttrajsim.sweep import (DISTRIBUTIONS_PATH, ROLLOUTS_DIR, ROWS_NAME, divergence_table,
                              plan_sweep, run_sweep)

DURATION = 30.0


def _values(table: pd.DataFrame) -> pd.DataFrame:
    return table.drop(columns="wall_s")


@pytest.fixture(scope="module")
def one_by_one(tmp_path_factory):
    specs = plan_sweep(["sumo", "constant-velocity"], ["paper"], [3, 4])
    out = tmp_path_factory.mktemp("serial")
    table, lines = run_sweep(specs, out, scale="ci", duration=DURATION, workers=0,
                             progress=False)
    return specs, out, table, lines


def test_a_dask_sweep_gives_the_table_of_the_rollouts_run_one_by_one(one_by_one, tmp_path):
    specs, _, serial, lines = one_by_one
    assert (lines["status"] == "finished").all() and len(lines) == 4
    table, dask_lines = run_sweep(specs, tmp_path, scale="ci", duration=DURATION, workers=2,
                                  progress=False)
    assert (dask_lines["status"] == "finished").all()
    pd.testing.assert_frame_equal(_values(table), _values(serial))
    assert set(table["source"]) == {"table", "outcomes", "macro"}
    assert (table.groupby(["label", "seed"])["wall_s"].nunique() == 1).all()
    written = pd.read_parquet(tmp_path / "sweep.parquet")
    pd.testing.assert_frame_equal(written, table)
    # Every vehicle is accounted for in each rollout's outcome rows.
    outcome = table[(table["source"] == "outcomes") & (table["metric"] == "vehicles")]
    assert (outcome["value"] > 0).all()


def test_a_killed_sweep_resumes_and_runs_only_what_is_missing(one_by_one, tmp_path):
    specs, out, serial, _ = one_by_one
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    # A kill before a rollout's rows were written: the rollout is unfinished.
    (copy / ROLLOUTS_DIR / specs[1].name / ROWS_NAME).unlink()
    table, lines = run_sweep(specs, copy, scale="ci", duration=DURATION, workers=0,
                             progress=False)
    status = dict(zip(lines["rollout"], lines["status"]))
    assert status.pop(specs[1].name) == "finished"
    assert set(status.values()) == {"kept"}
    pd.testing.assert_frame_equal(_values(table), _values(serial))


def test_a_failing_rollout_is_reported_and_the_others_finish(tmp_path):
    plan = tmp_path / "mine.add.xml"
    shutil.copy(plans_dir() / "paper.add.xml", plan)
    specs = plan_sweep(["sumo"], ["paper", str(plan)], [5])
    plan.write_text("<additional><tlLogic")  # broken after the check: the rollout fails
    table, lines = run_sweep(specs, tmp_path / "out", scale="ci", duration=DURATION,
                             workers=2, progress=False)
    by_plan = lines.set_index("plan")
    assert by_plan.loc["paper", "status"] == "finished"
    assert by_plan.loc[str(plan), "status"] == "failed"
    assert "InputError" in by_plan.loc[str(plan), "error"]
    assert set(table["plan"]) == {"paper"}


@pytest.mark.parametrize("argv, message", [
    (["--driver", "sumo", "--plan", "no_such_plan", "--seeds", "1"], "no_such_plan"),
    (["--driver", "bus", "--seeds", "1"], "unknown driver"),
    (["--driver", "sumo+no_reverse", "--seeds", "1"], "takes no --rule"),
    (["--driver", "inttrajsim:missing.pt", "--seeds", "1"], "missing.pt"),
    (["--driver", "sumo", "--seeds", "1", "1"], "repeats a seed"),
    (["--driver", "sumo", "--seeds", "-4"], "out of range"),
    (["--driver", "sumo", "--driver", "sumo", "--seeds", "1"], "labels"),
    (["--driver", "sumo", "--seeds", "1", "--repetitions", "0"], "not positive"),
    (["--driver", "sumo@5", "--seeds", "1"], "makes no plan"),
    (["--driver", "inttrajsim:x.pt@five", "--seeds", "1"], "after @"),
    (["--driver", "sumo+no_reverse", "--seeds", "1"], "takes no --rule"),
    (["--driver", "inttrajsim:C@\u00b2", "--seeds", "1"], "after @"),
    (["--driver", "inttrajsim:runs/lr=1e-3/best.pt", "--seeds", "1"],
     "cannot be named in --driver: link or copy it"),
    (["--driver", "inttrajsim:a+b/best.pt", "--seeds", "1"], "'+b/best.pt' is no rule name"),
    (["--driver", "inttrajsim:x.pt+no_reverse+no_reverse", "--seeds", "1"], "repeats a +RULE"),
    (["--driver", "sumo", "--plan", "paper", "--plan", "paper", "--seeds", "1"],
     "names a plan twice"),
    (["--driver", "sumo", "--seeds", "1", "--scheduler", "bogus://x"], "unknown scheme 'bogus'"),
])
def test_bad_sweeps_are_refused_before_anything_runs(argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["sweep", *argv, "--scale", "ci", "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_goal_table_known_answers():
    """Two seeds of a driver against SUMO: every goal's measured mean and verdict by hand."""
    rows = []
    for seed, (exit_lane, back, red, mid, tt) in enumerate(
            [(99, 0, 3, 2, 33.0), (97, 0, 5, 4, 36.0)]):
        for label, values in (("m", dict(exit_lane=exit_lane, back=back, red=red, mid=mid,
                                          tt=tt)),
                              ("sumo", dict(exit_lane=100, back=0, red=0, mid=1, tt=30.0))):
            def add(source, cluster, metric, value):
                rows.append({"label": label, "plan": "paper", "seed": seed, "repetition": 0,
                             "source": source, "cluster": cluster, "metric": metric,
                             "value": float(value)})
            add("outcomes", "all", "vehicles", 100)
            add("outcomes", "all", "exit_lane", values["exit_lane"])
            add("outcomes", "all", "back_across_entry", values["back"])
            for metric in ("Reversing", "Unsafe Deceleration", "Pre-Stopbar Stoppage"):
                add("table", "Total", metric, 0)
            add("table", "Total", "Red Light Violation", values["red"])
            add("table", "Total", "Mid-Intersection Stoppage", values["mid"])
            add("macro", "movement EB T", "travel_time_mean_s", values["tt"])
            add("macro", "movement EB L", "travel_time_mean_s", 50.0)
    goals = goal_table(pd.DataFrame(rows), "m").set_index("goal")
    assert goals.loc["no vehicle leaves backwards", "met"] == "yes"
    assert goals.loc["leave through an exit lane (%)", "measured"].startswith("98.0")
    assert goals.loc["leave through an exit lane (%)", "met"] == "yes"
    assert goals.loc["Red Light Violation (%)", "measured"].startswith("4.0")
    assert goals.loc["Red Light Violation (%)", "met"] == "yes"
    assert goals.loc["Mid-Intersection Stoppage (%)", "met"] == "no"  # 3 % > 2 x 1 %
    travel = goals.loc["mean travel time of every movement vs sumo (the worst one, %)"]
    assert travel["measured"].startswith("EB T: 15.0") and travel["met"] == "no"  # +10, +20 %
    assert not goals.index.str.startswith("JS").any()  # no divergence table given
    assert "vehicles with a footprint contact (%)" not in goals.index  # not in the table
    contacts = [{**rows[0], "label": who, "seed": seed, "source": "outcomes", "cluster": "all",
                 "metric": "footprint contact %", "value": value}
                for who, values in (("m", (0.5, 0.7)), ("sumo", (0.4, 0.4)))
                for seed, value in enumerate(values)]
    contact = goal_table(pd.DataFrame(rows + contacts), "m").set_index("goal").loc[
        "vehicles with a footprint contact (%)"]
    assert contact["target"] == "<= sumo + 0.2 (0.6)" and contact["met"] == "yes"  # 0.6
    gaps = [{**rows[0], "label": who, "seed": seed, "source": "macro", "cluster": "spacing all",
             "metric": "standstill_gap_median_m", "value": value}
            for who, values in (("m", (1.6, 2.0)), ("sumo", (2.5, 2.5)))
            for seed, value in enumerate(values)]
    gap = goal_table(pd.DataFrame(rows + gaps), "m").set_index("goal").loc[
        "median standstill gap (m)"]
    assert gap["measured"].startswith("1.80 [") and gap["met"] == "no"  # 0.7 m closer
    accepted = [{**rows[0], "label": who, "seed": seed, "source": "macro", "cluster": "gaps all",
                 "metric": "accepted_median_s", "value": value}
                for who, values in (("m", (5.0, 5.6)), ("sumo", (5.5, 5.5)))
                for seed, value in enumerate(values)]
    lefts = goal_table(pd.DataFrame(rows + accepted), "m").set_index("goal").loc[
        "median accepted interval of permissive lefts (s)"]
    assert lefts["measured"].startswith("5.3 [") and lefts["met"] == "yes"  # 0.2 s off
    divergence = pd.DataFrame({"label": "m", "plan": "paper", "seed": [0, 1], "repetition": 0,
                               "speed_mps": [0.01, 0.03], "accel_mps2": [0.05, 0.07]})
    goals = goal_table(pd.DataFrame(rows), "m", divergence=divergence, divergence_bounds={
        "speed_mps": 0.025, "accel_mps2": 0.05}).set_index("goal")
    speed = goals.loc["JS divergence of speed_mps to sumo (bits)"]
    assert speed["measured"].startswith("0.020") and speed["met"] == "yes"
    assert goals.loc["JS divergence of accel_mps2 to sumo (bits)", "met"] == "no"  # 0.06
    # The headline row of the same driver, with TTC events (10 and 20) and footprint contact
    # (1 % and 3 %) added, beside the paper's published Table I.
    extra = [{**rows[0], "seed": seed, "source": source, "cluster": cluster, "metric": metric,
              "value": value}
             for seed, (ttc, contact) in enumerate([(10.0, 1.0), (20.0, 3.0)])
             for source, cluster, metric, value in (("table", "Total", "TTC Events", ttc),
                                                    ("outcomes", "all", "footprint contact %",
                                                     contact))]
    headline = headline_table(pd.DataFrame(rows + extra), {"m": "model"},
                              {"paper's": paper_table("inttrajsim")}).set_index("driver")
    assert headline.loc["model", "through an exit lane %"].startswith("98.0 [")
    assert headline.loc["model", "Red Light Violation %"].startswith("4.0 [")
    assert headline.loc["model", "TTC events"].startswith("15 [")
    assert headline.loc["model", "footprint contact %"].startswith("2.0 [")
    assert headline.loc["paper's", "Red Light Violation %"] == "16.5"  # 169 of 1026
    assert headline.loc["paper's", "TTC events"] == "378"


def test_t_interval_known_answer():
    """Values 1..5: mean 3, s = sqrt(2.5), t(0.975, 4) = 2.7764."""
    mean, low, high = t_interval(np.arange(1.0, 6.0))
    half = 2.7764451 * np.sqrt(2.5) / np.sqrt(5)
    assert mean == 3.0 and low == pytest.approx(3 - half) and high == pytest.approx(3 + half)
    assert np.isnan(t_interval(np.array([2.0]))[1])


def test_paired_differences_and_verdicts():
    """Two drivers on the same 4 demands: b is a plus 1 plus small noise, so b > a holds
    although their intervals side by side overlap."""
    seeds = [1, 2, 3, 4]
    a = np.array([10.0, 20.0, 30.0, 40.0])
    b = a + np.array([1.0, 1.1, 0.9, 1.0])
    rows = [{"label": label, "plan": "paper", "seed": s, "repetition": 0, "source": "table",
             "cluster": "Total", "metric": "Reversing", "value": v}
            for label, values in (("a", a), ("b", b)) for s, v in zip(seeds, values)]
    table = pd.DataFrame(rows)
    cells = seed_intervals(table).set_index("label")
    assert cells.loc["a", "high"] > cells.loc["b", "low"]  # overlapping
    diff = paired_difference(table, "b", "a", "paper", "table", "Total", "Reversing")
    assert diff["seeds"] == 4 and diff["difference"] == pytest.approx(1.0)
    assert verdict(diff["low"], diff["high"], 4, "higher") == "holds"
    assert verdict(diff["low"], diff["high"], 4, "lower") == "does not hold"
    assert verdict(-1.0, 2.0, 4, "lower") == "cannot tell at 4 seeds"
    assert verdict(-0.5, 0.5, 4, "within:2") == "holds"
    assert verdict(3.0, 4.0, 4, "within:2") == "does not hold"


def test_every_sweep_with_sumo_scores_realism(one_by_one):
    """SUMO run once per demand: the self-scored ceiling, marked; the rollouts' realism files
    are of this code's version; no repetitions, so no spread."""
    from inttrajsim.sweep import realism_current

    specs, out, _, _ = one_by_one
    realism = pd.read_csv(out / "sweep_realism.csv")
    assert list(realism["label"]) == ["constant-velocity", "constant-velocity"]
    assert ((realism["score"] > 0) & (realism["score"] <= realism["ceiling"])).all()
    assert (realism["ceiling_kind"] == "self").all() and (realism["rollouts"] == 1).all()
    assert (realism["ttc_s"] > 0).all()
    summary = pd.read_csv(out / "sweep_realism_summary.csv")
    assert summary[["label", "demands"]].values.tolist() == [["constant-velocity", 2]]
    assert summary["relative"].iloc[0] == pytest.approx(realism["relative"].mean())
    assert all(realism_current(out / ROLLOUTS_DIR / spec.name) for spec in specs)
    assert not (out / "sweep_spread.csv").exists()


def test_sumos_repetitions_give_the_ceiling_and_the_spread(one_by_one, tmp_path):
    """With SUMO's repetition 1 of a demand, the ceiling is SUMO against its other seed, lower
    than the truth against itself; both labels' spread over their two repetitions is written
    beside SUMO's (the repetitions 0 are the finished ones, kept)."""
    _, out, _, _ = one_by_one
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    specs = plan_sweep(["sumo", "constant-velocity"], ["paper"], [3], repetitions=2)
    _, lines = run_sweep(specs, copy, scale="ci", duration=DURATION, workers=0, progress=False)
    assert sorted(lines["status"]) == ["finished", "finished", "kept", "kept"]
    realism = pd.read_csv(copy / "sweep_realism.csv")
    assert realism[["label", "seed", "rollouts", "ceiling_kind"]].values.tolist() == [
        ["constant-velocity", 3, 1, "sumo seeds"]]
    self_scored = pd.read_csv(out / "sweep_realism.csv").set_index("seed").loc[3, "ceiling"]
    assert 0 < realism["ceiling"].iloc[0] < self_scored
    spread = pd.read_csv(copy / "sweep_spread.csv")
    assert sorted(set(spread["label"])) == ["constant-velocity", "sumo"] and len(spread) == 6
    assert (spread["repetitions"] == 2).all() and (spread["reference_repetitions"] == 2).all()
    assert (spread["reference_std"] > 0).any()


def test_every_sweep_with_sumo_measures_divergences_and_refuses_stale_bins(one_by_one,
                                                                           tmp_path):
    specs, out, _, _ = one_by_one
    divergence = pd.read_csv(out / "sweep_divergence.csv")
    assert list(divergence["label"]) == ["constant-velocity", "constant-velocity"]
    assert ((divergence[["speed_mps", "accel_mps2"]] > 0)
            & (divergence[["speed_mps", "accel_mps2"]] <= 1)).all().all()
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    stale = copy / ROLLOUTS_DIR / specs[0].name / DISTRIBUTIONS_PATH
    d = pd.read_csv(stale)
    d.loc[d["quantity"] == "accel_mps2", "bin_lo"] += 0.125  # the bins of an older version
    d.to_csv(stale, index=False)
    with pytest.raises(InputError, match="bins are not this code's; evaluate it again"):
        divergence_table(copy, specs)


def test_driver_specs_parse_label_checkpoint_plan_steps_and_rules():
    from inttrajsim.sweep import parse_driver

    assert parse_driver("sumo") == ("sumo", "sumo", None, None, ())
    assert parse_driver("fix=inttrajsim:a/best.pt@5+no_reverse+hold_at_red") == (
        "fix", "inttrajsim", "a/best.pt", 5, ("no_reverse", "hold_at_red"))


def test_a_sweep_drives_a_checkpoint_as_it_records_and_the_recommended_one_by_default():
    """No @N: the plan steps the checkpoint records (the recommended one's 5); no checkpoint:
    the recommended one. Both resolve to the same rollouts as the explicit spec."""
    from inttrajsim.drivers import recommended_checkpoint

    path = str(recommended_checkpoint("inttrajsim"))
    implicit, explicit, default = (plan_sweep([spec], ["paper"], [1])[0] for spec in (
        f"inttrajsim:{path}", f"inttrajsim:{path}@5", "inttrajsim"))
    assert implicit == explicit == default and implicit.replan_steps == 5
    assert implicit.checkpoint == path


def test_a_plan_named_by_another_spelling_is_a_repeat_and_an_empty_out_is_refused(tmp_path,
                                                                                   capsys):
    path = str(plans_dir() / "paper.add.xml")
    with pytest.raises(InputError, match="names a plan twice"):
        plan_sweep(["sumo"], ["paper", path], [1])
    assert main(["sweep", "--driver", "sumo", "--seeds", "1", "--out", ""]) == 2
    err = capsys.readouterr().err
    assert "--out is empty" in err and len(err.strip().splitlines()) == 1


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_closed_scheduler_port_is_one_line_at_once(tmp_path, capsys):
    import time

    port = _free_port()
    start = time.perf_counter()
    assert main(["sweep", "--driver", "sumo", "--seeds", "1", "--scheduler",
                 f"tcp://127.0.0.1:{port}", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert time.perf_counter() - start < 5
    assert f"127.0.0.1:{port}' : nothing answers there".replace("' :", "':") in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_a_scheduler_address_that_is_an_http_server_is_one_line_within_the_timeout(
        tmp_path, capsys, monkeypatch):
    import http.server
    import threading
    import time

    import inttrajsim.sweep as sweep

    monkeypatch.setattr(sweep, "SCHEDULER_TIMEOUT_S", 2.0)
    class Quiet(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):  # the server's own log is not the command's output
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1},
                              daemon=True)
    thread.start()
    try:
        start = time.perf_counter()
        code = main(["sweep", "--driver", "sumo", "--seeds", "1", "--scheduler",
                     f"tcp://127.0.0.1:{server.server_address[1]}", "--out",
                     str(tmp_path / "out")])
        elapsed = time.perf_counter() - start
    finally:
        server.shutdown()
        server.server_close()
    err = capsys.readouterr().err
    assert code == 2 and elapsed < 8, (code, elapsed, err)
    assert "not a Dask scheduler" in err or "no Dask scheduler answered within 2 s" in err
    assert len(err.strip().splitlines()) == 1


def test_a_local_sweep_dashboard_listens_on_loopback_only(tmp_path, monkeypatch):
    import distributed

    seen = {}

    class Refused(Exception):
        pass

    def fake_cluster(**kwargs):
        seen.update(kwargs)
        raise Refused

    monkeypatch.setattr(distributed, "LocalCluster", fake_cluster)
    specs = plan_sweep(["sumo"], ["paper"], [1])
    with pytest.raises(Refused):
        run_sweep(specs, tmp_path, scale="ci", duration=DURATION, workers=1, progress=False)
    assert seen["dashboard_address"].startswith("127.0.0.1:") and seen["host"] == "127.0.0.1"


def test_a_local_clusters_servers_and_workers_run_with_the_quiet_settings():
    """The scheduler and every worker process have :data:`LOCAL_CLUSTER_CONFIG` (a nanny
    hands the config to the process it spawns), and this process's config is left as it was."""
    import dask
    from distributed import Client

    from inttrajsim.sweep import LOCAL_CLUSTER_CONFIG, local_cluster

    before = {key: dask.config.get(key) for key in LOCAL_CLUSTER_CONFIG}
    assert before != LOCAL_CLUSTER_CONFIG  # else the test proves nothing
    with local_cluster(1) as cluster, Client(cluster) as client:
        seen = client.run(lambda: {key: dask.config.get(key) for key in LOCAL_CLUSTER_CONFIG})
        assert cluster.scheduler.periodic_callbacks["monitor"].callback_time == 1000
        assert cluster.scheduler.WORKER_SATURATION == 1.0  # one rollout per worker at a time
    assert list(seen.values()) == [LOCAL_CLUSTER_CONFIG]
    assert {key: dask.config.get(key) for key in LOCAL_CLUSTER_CONFIG} == before


def test_a_cluster_is_given_the_learned_drivers_rollouts_first():
    from inttrajsim.sweep import RolloutSpec, submission_order

    def spec(label, checkpoint, rules=()):
        return RolloutSpec(label, "x", checkpoint, "paper", 1, rules=rules)

    specs = [spec("sumo", None), spec("mode", "a.pt"), spec("cv", None),
             spec("layers", "a.pt", ("keep_clear",)), spec("mode2", "b.pt")]
    assert [s.label for s in submission_order(specs)] == ["layers", "mode", "mode2", "sumo",
                                                          "cv"]


def _lines(lines: pd.DataFrame) -> dict:
    return {r: (s, n) for r, s, n in zip(lines["rollout"], lines["status"], lines["note"])}


def test_a_damaged_rollout_is_reported_and_run_again_and_never_blocks_the_table(one_by_one,
                                                                               tmp_path):
    """A truncated rows file and a truncated recording sidecar: each is found, named on one
    line and that rollout alone runs again; the table is the undamaged sweep's."""
    from inttrajsim.sweep import gather_table

    specs, out, serial, _ = one_by_one
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    rows = copy / ROLLOUTS_DIR / specs[0].name / ROWS_NAME
    rows.write_bytes(rows.read_bytes()[:100])
    partial = gather_table(copy, specs)  # the damaged rows are left out, the others read
    assert set(partial["seed"].astype(str) + partial["label"]) == {
        f"{s.seed}{s.label}" for s in specs[1:]}
    sidecar = copy / ROLLOUTS_DIR / specs[1].name / "recording.json"
    sidecar.write_text(sidecar.read_text()[:50])
    table, lines = run_sweep(specs, copy, scale="ci", duration=DURATION, workers=0,
                             progress=False)
    status = _lines(lines)
    for spec in specs[:2]:
        state, note = status.pop(spec.name)
        assert state == "finished" and note.startswith("damaged: ") and "\n" not in note
    assert {s for s, _ in status.values()} == {"kept"}
    pd.testing.assert_frame_equal(_values(table), _values(serial))


def test_a_changed_plan_file_is_run_again_and_its_folder_stays_inside_out(tmp_path,
                                                                         monkeypatch):
    """A plan named by a path that climbs out of the working folder: its rollout folder is a
    sanitised name under --out; an edit of the file under the same path is a new rollout."""
    plan = tmp_path / "plans" / "other" / "paper.add.xml"
    plan.parent.mkdir(parents=True)
    shutil.copy(plans_dir() / "paper.add.xml", plan)
    nested = tmp_path / "a" / "b" / "c"
    nested.mkdir(parents=True)
    monkeypatch.chdir(nested)
    specs = plan_sweep(["sumo"], ["../../../plans/other/paper.add.xml"], [5])
    _, lines = run_sweep(specs, "sw", scale="ci", duration=20.0, workers=0, progress=False)
    assert list(lines["status"]) == ["finished"]
    folder, = {p.parent for p in tmp_path.rglob("recording.json")}
    assert folder.parent.parent.parent == nested / "sw" / ROLLOUTS_DIR
    assert folder.parent.name.startswith("paper-") and folder.name == "seed5-rep0"
    _, lines = run_sweep(specs, "sw", scale="ci", duration=20.0, workers=0, progress=False)
    assert list(lines["status"]) == ["kept"]
    plan.write_text(plan.read_text() + "<!-- edited -->\n")
    table, lines = run_sweep(specs, "sw", scale="ci", duration=20.0, workers=0,
                             progress=False)
    assert _lines(lines)[specs[0].name] == ("finished", "made from other inputs; run again")
    assert len(table) and set(table["plan"]) == {"../../../plans/other/paper.add.xml"}


def test_rollout_keys_hold_contents_not_paths(tmp_path):
    from inttrajsim.sweep import RolloutSpec, rollout_key

    checkpoint = tmp_path / "best.pt"
    checkpoint.write_bytes(b"weights 1")
    spec = RolloutSpec("m", "inttrajsim", str(checkpoint), "paper", 3)
    first = rollout_key(spec, "ci", None)
    assert first["duration_s"] == 300.0 and first["plan_sha256"] and "checkpoint" not in first
    checkpoint.write_bytes(b"weights 2")
    second = rollout_key(spec, "ci", None)
    assert second["checkpoint_sha256"] != first["checkpoint_sha256"]
    moved = tmp_path / "elsewhere.pt"
    checkpoint.rename(moved)
    assert rollout_key(RolloutSpec("m", "inttrajsim", str(moved), "paper", 3), "ci",
                       None) == second  # the same contents at another path: the same key
    ruled = rollout_key(RolloutSpec("m", "inttrajsim", str(moved), "paper", 3,
                                    rules=("no_reverse",)), "ci", None)
    assert ruled != second and "rules_version" not in second and ruled["rules_version"]
    assert rollout_key(RolloutSpec("m", "inttrajsim", str(moved), "paper", 3), "ci",
                       20.0) != second
    assert rollout_key(RolloutSpec("m", "inttrajsim", str(moved), "paper", 3, sample=True),
                       "ci", None) != second
    # --sample changes nothing for a driver that does not sample: its rollouts are kept
    assert (rollout_key(RolloutSpec("sumo", "sumo", None, "paper", 3, sample=True), "ci", None)
            == rollout_key(RolloutSpec("sumo", "sumo", None, "paper", 3), "ci", None))


from test_closed_loop import tiny_checkpoint  # noqa: E402,F401  (the fixture, shared)


def test_the_same_label_with_another_rule_replaces_its_rollout(tiny_checkpoint, tmp_path,
                                                               monkeypatch):
    """``m=...+no_reverse``, then ``m=...`` without the rule: the rerun runs the rollout again
    (no "already holds a recording of another run ... pass --force") and its table holds it;
    so does the same rule once the rules' behaviour changed (``RULES_VERSION``)."""
    from inttrajsim import model_driver

    out = tmp_path / "sw"
    ruled, plain = f"m=inttrajsim:{tiny_checkpoint}+no_reverse", f"m=inttrajsim:{tiny_checkpoint}"
    # (driver, rules version, the rollout's status, run again over the last one's rollout)
    for driver, version, status, again in ((ruled, 2, "finished", False),
                                           (ruled, 3, "finished", True),
                                           (plain, 3, "finished", True)):
        monkeypatch.setattr(model_driver, "RULES_VERSION", version)
        table, lines = run_sweep(plan_sweep([driver], ["paper"], [5]), out, scale="ci",
                                 duration=20.0, workers=0, progress=False)
        assert list(lines["status"]) == [status], lines["error"].tolist()
        assert (list(lines["note"]) == ["made from other inputs; run again"]) == again
    assert set(table["label"]) == {"m"} and len(table)


def test_repetitions_of_a_demand_run_sumo_with_seeds_of_their_own(one_by_one, tmp_path):
    """``--repetitions 2``: repetition 0 is the demand's own run (the same rows as without
    repetitions), repetition 1 runs SUMO with another seed, recorded in its sidecar and key,
    and its vehicles drive otherwise; the demand (who enters, where to) stays."""
    from inttrajsim.recording import read_recording
    from inttrajsim.scenario import repetition_seed
    from inttrajsim.sweep import rollout_key

    specs = plan_sweep(["sumo"], ["paper"], [3], repetitions=2, sample=True)  # SUMO ignores it
    assert [s.repetition for s in specs] == [0, 1] and not any(s.sample for s in specs)
    assert specs[0].sumo_seed is None and specs[1].sumo_seed == repetition_seed(1003, 1)
    assert repetition_seed(1003, 1) != repetition_seed(1004, 1) != repetition_seed(1003, 2)
    assert "sumo_seed" in rollout_key(specs[1], "ci", DURATION)
    assert "sumo_seed" not in rollout_key(specs[0], "ci", DURATION)
    table, lines = run_sweep(specs, tmp_path, scale="ci", duration=DURATION, workers=0,
                             progress=False)
    assert (lines["status"] == "finished").all()
    _, _, serial, _ = one_by_one
    first = _values(serial[(serial["label"] == "sumo") & (serial["seed"] == 3)])
    pd.testing.assert_frame_equal(_values(table[table["repetition"] == 0]).reset_index(drop=True),
                                  first.reset_index(drop=True))
    runs = [read_recording(tmp_path / ROLLOUTS_DIR / s.name) for s in specs]
    assert runs[1].scenario["sumo_seed"] == specs[1].sumo_seed
    assert "sumo_seed" not in runs[0].scenario
    assert set(runs[0].frame["vehicle_id"]) == set(runs[1].frame["vehicle_id"])
    merged = runs[0].frame.merge(runs[1].frame, on=["vehicle_id", "step"])
    assert len(merged) and (merged["x_x"] - merged["x_y"]).abs().max() > 0.1


def test_a_rollout_evaluated_by_an_older_version_is_evaluated_again_not_run_again(one_by_one,
                                                                                  tmp_path):
    """Rows without this code's evaluation version (a sweep finished before the evaluation
    changed): the rerun evaluates that rollout again from its kept recording (status
    "evaluated again", the recording's bytes and the wall time unchanged), keeps the others, and
    its rows now include the permissive-gap statistics of every evaluation."""
    import pyarrow.parquet as pq

    from inttrajsim.evaluation import EVALUATION_VERSION
    from inttrajsim.sweep import ROWS_EVALUATION

    specs, out, serial, _ = one_by_one
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    folder = copy / ROLLOUTS_DIR / specs[0].name
    rows_path = folder / ROWS_NAME
    table = pq.read_table(rows_path)
    meta = {k: v for k, v in table.schema.metadata.items() if k != ROWS_EVALUATION}
    pq.write_table(table.replace_schema_metadata(meta), rows_path)
    recording = (folder / "recording.parquet").read_bytes()
    again, lines = run_sweep(specs, copy, scale="ci", duration=DURATION, workers=0,
                             progress=False)
    status = dict(zip(lines["rollout"], lines["status"]))
    assert status.pop(specs[0].name) == "evaluated again"
    assert set(status.values()) == {"kept"}
    assert (folder / "recording.parquet").read_bytes() == recording
    assert pq.read_schema(rows_path).metadata[ROWS_EVALUATION] == str(EVALUATION_VERSION).encode()
    pd.testing.assert_frame_equal(again, serial)
    assert (serial["cluster"] == "gaps all").any()
