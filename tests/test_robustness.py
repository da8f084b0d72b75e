"""The rough edges found by trying to break the command line (issue: the loop never crashes):
damaged or contended output folders, unwritable paths, out-of-range numbers, corrupted
sidecars and checkpoints, leftovers of killed runs, file modes, notebook parameters, the
training thread count, and a crash of SUMO reported as one clear error."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

from inttrajsim.cli import main
from inttrajsim.errors import InputError, SimulationCrashed
from inttrajsim.fileio import atomic_write_text, locked_folder


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def generate(capsys, out, *extra):
    return run(capsys, "generate", "--scale", "ci", "--seed", "3", "--duration", "30",
               "--out", str(out), "--quiet", *extra)


@pytest.fixture(scope="module")
def recording_dir(tmp_path_factory):
    from inttrajsim.pipeline import generate_recordings

    out = tmp_path_factory.mktemp("rec") / "rec"
    generate_recordings(out, "ci", 3, 30.0, progress=False)
    return out


@pytest.mark.parametrize("damage", ["truncated", "missing"])
def test_a_damaged_recording_is_regenerated_not_kept(tmp_path, capsys, recording_dir, damage):
    out = tmp_path / "rec"
    out.mkdir()
    for name in ("recording.parquet", "approaching.parquet", "recording.json"):
        (out / name).write_bytes((recording_dir / name).read_bytes())
    parquet = out / "recording.parquet"
    good = parquet.read_bytes()
    if damage == "truncated":
        parquet.write_bytes(good[: len(good) // 2])
    else:
        parquet.unlink()
    code, stdout, _ = generate(capsys, out)
    assert code == 0 and "damaged" in stdout and "regenerating" in stdout
    assert parquet.read_bytes() == good


def test_training_refuses_a_damaged_recording_even_with_cached_features(tmp_path, recording_dir):
    from inttrajsim.dataset import load_exemplars

    out = tmp_path / "rec"
    out.mkdir()
    for name in ("recording.parquet", "approaching.parquet", "recording.json"):
        (out / name).write_bytes((recording_dir / name).read_bytes())
    load_exemplars(out, progress=False)  # features now cached under the parquet's checksum
    (out / "recording.parquet").write_bytes(b"PAR1 truncated")
    with pytest.raises(InputError, match="does not match the checksum"):
        load_exemplars(out, progress=False)


def test_a_second_run_into_a_locked_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "rec"
    with locked_folder(out):
        code, _, err = generate(capsys, out)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "is being written by another inttrajsim run" in err
    assert not (out / "recording.json").exists()
    with locked_folder(out):  # released with its holder
        pass


def test_an_output_path_that_is_a_file_or_below_one_is_refused_before_any_work(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    start = time.perf_counter()
    for out, message in ((afile, "is a file, not a folder"), (afile / "sub", "cannot be written")):
        code, _, err = generate(capsys, out)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert time.perf_counter() - start < 5  # refused before SUMO ran


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--driver", "sumo", "--scale", "ci", "--seed", str(2**31)], "out of range"),
    (["simulate", "--driver", "sumo", "--scale", "ci", "--duration", "inf"], "finite"),
    (["simulate", "--driver", "sumo", "--scale", "ci", "--duration", "nan"], "finite"),
    (["train", "--model", "inttrajsim", "--scale", "ci", "--seed", str(2**64)], "out of range"),
    (["train", "--model", "inttrajsim", "--scale", "ci", "--threads", "0"], "not positive"),
    (["train", "--model", "inttrajsim", "--scale", "ci", "--epochs", "1001"], "from 1 to 1000"),
    (["train", "--model", "inttrajsim", "--scale", "ci", "--stop-line-weight", "nan"],
     "not a number"),
])
def test_out_of_range_numbers_are_one_line_and_exit_2(tmp_path, capsys, argv, message,
                                                      recording_dir):
    extra = ["--data", str(recording_dir)] if argv[0] == "train" else []
    code, _, err = run(capsys, *argv, *extra, "--out", str(tmp_path / "out"), "--quiet")
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_a_plan_phase_of_infinite_duration_is_refused(tmp_path, capsys):
    plan = tmp_path / "inf.add.xml"
    plan.write_text("<additional><tlLogic id='C' type='static' programID='x'>"
                    "<phase duration='inf' state='GGGGGGGGGGG'/></tlLogic></additional>")
    code, _, err = generate(capsys, tmp_path / "rec", "--plan", str(plan))
    assert code == 2 and "positive, finite number of seconds" in err


@pytest.mark.parametrize("sidecar", ["[1, 2]", "{}", "drop parquet_sha256"])
def test_a_corrupted_sidecar_is_named_not_a_traceback(tmp_path, capsys, recording_dir, sidecar):
    out = tmp_path / "rec"
    out.mkdir()
    (out / "recording.parquet").write_bytes((recording_dir / "recording.parquet").read_bytes())
    meta = json.loads((recording_dir / "recording.json").read_text())
    text = (json.dumps({k: v for k, v in meta.items() if k != "parquet_sha256"})
            if sidecar.startswith("drop") else sidecar)
    (out / "recording.json").write_text(text)
    for argv in (["evaluate", str(out), "--out", str(tmp_path / "ev")],
                 ["generate", "--scale", "ci", "--seed", "3", "--duration", "30", "--out",
                  str(out), "--quiet"]):
        code, _, err = run(capsys, *argv)
        assert code == 2 and "is corrupted" in err and len(err.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    from inttrajsim.models import ModelConfig, build_model
    from inttrajsim.checkpoint import default_config, save_checkpoint

    torch.manual_seed(0)
    config = default_config("inttrajsim", "ci", model_config=ModelConfig(hidden=32,
                                                                         future_hidden=16))
    model = build_model(config.model)
    folder = tmp_path_factory.mktemp("ckpt")
    save_checkpoint(folder / "last.pt", model, config, "sha", 1, [],
                    torch.optim.Adam(model.parameters()))
    return folder / "last.pt", model, config


def test_checkpoints_without_config_or_with_nan_weights_are_refused(tmp_path, small_checkpoint):
    from inttrajsim.drivers import make_driver
    from inttrajsim.checkpoint import content_checksum, read_checkpoint

    path, _, _ = small_checkpoint
    payload = torch.load(path, weights_only=True)
    no_config = {k: v for k, v in payload.items() if k != "config"}
    bad_config = {**payload, "config": [1, 2]}
    nan = {**payload, "state_dict": {k: torch.full_like(v, float("nan"))
                                     if v.is_floating_point() else v
                                     for k, v in payload["state_dict"].items()}}
    nan["checksum"] = content_checksum(nan)  # a run that diverged: its own, valid checksum
    flipped = {**payload, "state_dict": dict(payload["state_dict"])}
    name0 = next(k for k, v in flipped["state_dict"].items() if v.is_floating_point())
    weight = flipped["state_dict"][name0].clone()
    weight.view(-1)[0] = 2.8e36  # a bit flipped in storage: finite, but not what was trained
    flipped["state_dict"][name0] = weight
    heads = {**payload, "config": {**payload["config"],
                                   "model": {**payload["config"]["model"], "heads": 0}}}
    for name, content, message in (("noconfig", no_config, "corrupted .no config"),
                                   ("badconfig", bad_config, "corrupted config"),
                                   ("flipped", flipped, "fails its checksum"),
                                   ("heads", heads, "heads 0 is not a positive integer"),
                                   ("nan", nan, "NaN or infinite weights")):
        torch.save(content, tmp_path / f"{name}.pt")
        with pytest.raises(InputError, match=message):
            read_checkpoint(tmp_path / f"{name}.pt")
        with pytest.raises(InputError, match=message):
            make_driver("inttrajsim", str(tmp_path / f"{name}.pt"))


def test_resume_with_another_thread_count_is_refused(tmp_path, small_checkpoint):
    from inttrajsim.recipe import resume_config
    from inttrajsim.train import train

    path, _, _ = small_checkpoint
    recorded = torch.load(path, weights_only=True)["threads"]
    config = resume_config(path, "inttrajsim", {})
    with pytest.raises(InputError, match=f"trained with {recorded} torch threads"):
        train(config, tmp_path / "no-data", tmp_path / "out", resume=path, threads=recorded + 1)


def test_leftovers_of_killed_runs_are_cleaned(tmp_path, monkeypatch):
    from inttrajsim.fileio import build_cached

    out = tmp_path / "rec"
    out.mkdir()
    stale = out / ".recording.parquet.abc123.tmp"
    stale.write_text("half a file")
    with locked_folder(out):
        assert not stale.exists()
    monkeypatch.setenv("INTTRAJSIM_CACHE", str(tmp_path / "cache"))
    half_built = tmp_path / "cache" / ".demand-0123.xyz"
    half_built.mkdir(parents=True)
    (half_built / "trips.xml").write_text("<trips>")
    final = build_cached("demand-0123", lambda tmp: (tmp / "routes.rou.xml").write_text("ok"))
    assert (final / "routes.rou.xml").read_text() == "ok" and not half_built.exists()
    assert [p.name for p in final.parent.iterdir() if p.is_dir()] == ["demand-0123"]


def test_a_tool_child_dies_with_its_killed_parent(tmp_path):
    """randomTrips.py and netconvert run with PR_SET_PDEATHSIG: kill -9 of the command ends
    them too."""
    pidfile = tmp_path / "child.pid"
    script = textwrap.dedent(f"""
        import subprocess, sys
        from inttrajsim.scenario import die_with_parent
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"],
                                 preexec_fn=die_with_parent)
        open({str(pidfile)!r}, "w").write(str(child.pid))
        child.wait()
    """)
    parent = subprocess.Popen([sys.executable, "-c", script])
    for _ in range(100):
        if pidfile.exists() and pidfile.read_text():
            break
        time.sleep(0.1)
    child = int(pidfile.read_text())
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    for _ in range(50):
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the tool's child outlived its killed parent")


def test_outputs_get_the_users_umask_not_0600(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "table.csv", "a,b\n")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644


def test_notebook_parameters_are_checked():
    from inttrajsim.notebook import check_notebook_parameters, check_parameters

    for parts in (["evaluation"], "eval", []):
        with pytest.raises(InputError, match="parameter parts="):
            check_parameters("ci", 0, parts=parts)
    check_parameters("ci", 0, parts=["train", "eval"])
    with pytest.raises(InputError, match="notebook 01_data has no parameter scal"):
        check_notebook_parameters("01_data", {"scal": "ci"})
    check_notebook_parameters("01_data", {"scale": "ci", "parts": ["eval"]})


def test_a_sumo_crash_is_one_clear_error_with_the_last_placements(tmp_path):
    """The watcher's report of a child killed by a signal: which step, which time, which
    vehicles were just placed, and the placements kept in a file; no recording left."""
    from inttrajsim.closed_loop import PlacementLog
    from inttrajsim.pipeline import CRASH_PLACEMENTS_NAME, _PLACEMENT_LOG, _watch_rollout

    folder = tmp_path / "rollout"
    folder.mkdir()
    crashing_child = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        from inttrajsim.closed_loop import PlacementLog
        log = PlacementLog({str(folder / _PLACEMENT_LOG)!r})
        for step in range(100, 110):
            log.record(step, ["veh1", "veh2"], np.array([[1.0, step], [2.0, -step]]))
        os.kill(os.getpid(), signal.SIGSEGV)
    """)
    job = {"driver": "inttrajsim", "scenario_seed": 1007, "plan": "paper"}
    with pytest.raises(SimulationCrashed) as caught:
        _watch_rollout(folder, job, command=[sys.executable, "-c", crashing_child])
    message = str(caught.value)
    assert "SIGSEGV" in message and "step 110 (t = 11.0 s)" in message
    assert "placed 2 vehicles (veh1, veh2)" in message and CRASH_PLACEMENTS_NAME in message
    assert "\n" not in message
    kept = __import__("pandas").read_csv(folder / CRASH_PLACEMENTS_NAME)
    assert len(kept) == 20 and kept["step"].max() == 109
    assert sorted(p.name for p in folder.iterdir()) == [CRASH_PLACEMENTS_NAME]
    assert PlacementLog.CAPACITY > 0 and np.isfinite(kept["x"]).all()


def _edited_recording(source, out, edit, table="recording"):
    """A copy of the recording in ``source`` with its ``table`` (``recording`` or
    ``approaching``) edited by ``edit`` (a DataFrame to DataFrame function) and its sidecar's
    checksum and row count updated to match, so that only a check of the table itself can
    tell."""
    import hashlib
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    out.mkdir()
    shutil.copy(source / "recording.parquet", out)
    shutil.copy(source / "approaching.parquet", out)
    frame = edit(pq.read_table(source / f"{table}.parquet").to_pandas())
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), out / f"{table}.parquet")
    meta = json.loads((source / "recording.json").read_text())
    prefix = "" if table == "recording" else "approaching_"
    meta[f"{prefix or 'parquet_'}sha256"] = hashlib.sha256(
        (out / f"{table}.parquet").read_bytes()).hexdigest()
    meta[f"{prefix}rows"] = len(frame)
    (out / "recording.json").write_text(json.dumps(meta))
    return out


def _set(column, value, row=3):
    def edit(frame):
        frame = frame.copy()
        frame[column] = frame[column].astype(object)
        frame.loc[row, column] = value
        return frame.astype({column: type(value)}) if value is not None else frame
    return edit


@pytest.mark.parametrize("edit, message", [
    (_set("x", float("nan")), "column x has NaN, infinite or missing values"),
    (_set("speed", float("inf")), "column speed has NaN, infinite or missing values"),
    (lambda f: f.drop(columns=["x"]), "has no column x"),
    (lambda f: f.drop(columns=["lane_id"]), "has no column lane_id"),
    (lambda f: f.astype({"x": str}), "string, not double"),
    (_set("approach", "XX"), "column approach has 'XX'"),
    (_set("maneuver", "U"), "column maneuver has 'U'"),
    (_set("lane_id", "bogus_0"), "column lane_id has 'bogus_0'"),
    (_set("vehicle_id", None), "column vehicle_id has missing values"),
    (_set("approach", None), "column approach has missing values"),
    (lambda f: __import__("pandas").concat([f, f.head(10)]), "10 duplicated (vehicle_id, step)"),
], ids=["nan_x", "inf_speed", "no_x", "no_lane_id", "x_as_text", "approach", "maneuver",
        "lane", "null_vehicle", "null_approach", "duplicated_rows"])
def test_an_edited_parquet_with_its_checksum_updated_is_one_line_and_exit_2(
        tmp_path, capsys, recording_dir, edit, message):
    """Issue 30: a parquet edited and its sidecar's checksum updated passes the checksum, so
    the table itself is checked as a whole before any command uses it."""
    from inttrajsim.dataset import load_exemplars
    from inttrajsim.recording import read_recording

    rec = _edited_recording(recording_dir, tmp_path / "rec", edit)
    code, _, err = run(capsys, "evaluate", str(rec), "--out", str(tmp_path / "ev"))
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert "inttrajsim generate" in err and "--force" in err
    assert not (tmp_path / "ev" / "table.csv").exists()
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_recording(rec)
    with pytest.raises(InputError, match="inttrajsim generate"):
        load_exemplars(rec, progress=False)


@pytest.mark.parametrize("edit, message", [
    (_set("speed", float("inf")), "column speed has NaN or infinite values"),
    (lambda f: f.drop(columns=["y"]), "has no column y"),
    (_set("maneuver", "U"), r"has the movement [EWN]BU, which the map does not have"),
    (_set("vehicle_id", None), "column vehicle_id has missing values"),
], ids=["inf_speed", "no_y", "movement", "null_vehicle"])
def test_an_edited_approaching_table_with_its_checksum_updated_is_refused(
        tmp_path, recording_dir, edit, message):
    from inttrajsim.recording import read_recording

    rec = _edited_recording(recording_dir, tmp_path / "rec", edit, table="approaching")
    with pytest.raises(InputError, match=message) as info:
        read_recording(rec)
    assert "approaching.parquet" in str(info.value) and "--force" in str(info.value)


def test_an_unedited_recording_reads_back_unchanged(tmp_path, recording_dir):
    from inttrajsim.recording import read_recording

    rec = _edited_recording(recording_dir, tmp_path / "rec", lambda f: f)
    assert read_recording(rec).frame.equals(read_recording(recording_dir).frame)


def test_a_full_disk_is_one_line_before_the_rollout_starts_and_leaves_no_litter(
        tmp_path, capsys, monkeypatch):
    """The rollout's memory-mapped placement log is allocated before the child starts, so a
    disk that cannot hold it is exit 2 and one line, not a SIGBUS reported as SUMO's crash."""
    import errno
    import os

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "posix_fallocate", full)
    out = tmp_path / "run"
    code, _, err = run(capsys, "simulate", "--driver", "sumo", "--scale", "ci", "--duration",
                       "10", "--out", str(out), "--quiet")
    assert code == 2 and "cannot reserve" in err and "No space left" in err
    assert len(err.strip().splitlines()) == 1
    assert not list(out.iterdir())


_BREAK_ROUTES = "<routes>\n  <route id=\"r\" edges=\"EB_in EB_out\"/>\n  {extra}\n</routes>\n"


@pytest.mark.parametrize("extra, message", [
    ('<vehicle id="a" route="r" depart="5"/><vehicle id="b" route="r" depart="1"/>',
     "departs at 1 s, before <vehicle id='a'> at 5 s"),
    ('<vehicle id="a" route="r" depart="0"/><vehicle id="a" route="r" depart="1"/>',
     "id 'a' twice"),
    ('<flow id="f" route="r" begin="0" end="20"/>', "no vehsPerHour, period, probability"),
    ('<flow id="f" route="r" begin="0" end="20" vehsPerHour="-3"/>', "vehsPerHour='-3'"),
    ('<flow id="f" route="r" begin="0" end="20" probability="7"/>', "probability='7'"),
    ('<flow id="f" route="r" begin="10" end="5" number="5"/>', "ends before it begins"),
    ('<flow id="f" route="r" begin="0" end="20" number="2.5"/>', "number='2.5'"),
], ids=["unsorted", "duplicate_id", "flow_without_rate", "negative_rate", "probability",
        "end_before_begin", "fractional_number"])
def test_a_route_file_sumo_would_drop_or_refuse_is_one_line_before_sumo(
        tmp_path, capsys, extra, message):
    """Break-it pass: SUMO drops an unsorted departure silently (its warning is switched off)
    and refuses these flows and repeated ids with a traceback of the rollout child."""
    routes = tmp_path / "mine.rou.xml"
    routes.write_text(_BREAK_ROUTES.format(extra=extra))
    code, _, err = run(capsys, "simulate", "--driver", "sumo", "--scale", "ci", "--routes",
                       str(routes), "--duration", "20", "--out", str(tmp_path / "out"))
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("extra, said", [
    ('<vehicle id="a" route="r" depart="0" departLane="7"/>', "departLane"),
    ('<vType id="t" length="-4"/><vehicle id="a" type="t" route="r" depart="0"/>', "length"),
], ids=["depart_lane", "negative_length"])
def test_a_route_file_that_sumo_refuses_is_one_line_with_sumos_reason(
        tmp_path, capsys, extra, said):
    """Whatever else SUMO refuses in a route file ends in one line and exit 2, not a
    traceback of the rollout child."""
    routes = tmp_path / "mine.rou.xml"
    routes.write_text(_BREAK_ROUTES.format(extra=extra))
    code, _, err = run(capsys, "simulate", "--driver", "sumo", "--scale", "ci", "--routes",
                       str(routes), "--duration", "20", "--out", str(tmp_path / "out"))
    last = err.strip().splitlines()[-1]
    assert code == 2 and "SUMO refused route file" in last and said in last, err
    assert "Traceback" not in err


def test_train_recipe_into_an_empty_out_is_refused(tmp_path, capsys, monkeypatch):
    """Break-it pass: `train --recipe rest --out ''` trained into the working directory."""
    monkeypatch.chdir(tmp_path)
    code, _, err = run(capsys, "train", "--recipe", "rest", "--scale", "ci", "--out", "",
                       "--quiet")
    assert code == 2 and "--out is empty" in err
    assert list(tmp_path.iterdir()) == []


def test_the_api_names_a_wrong_argument_and_leaves_no_temporary_folder(
        tmp_path, monkeypatch, recording_dir):
    """Break-it pass: `inttrajsim.evaluate(None)` was an AttributeError, a failed
    `inttrajsim.simulate()` left its empty temporary folder behind."""
    import tempfile

    import inttrajsim

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(InputError, match="unknown driver"):
        inttrajsim.simulate(driver="bogus", progress=False)
    with pytest.raises(TypeError, match="routes"):
        inttrajsim.simulate(driver="sumo", scale="ci", routes=123, progress=False)
    assert list(tmp_path.iterdir()) == []
    for bad in (None, 42):
        with pytest.raises(TypeError, match="a Recording"):
            inttrajsim.evaluate(bad)
    with pytest.raises(InputError, match="no complete recording"):
        inttrajsim.evaluate(tmp_path / "nowhere")
    table = inttrajsim.evaluate(str(recording_dir))  # a recording folder is read
    assert "Total" in set(table["Trajectory Cluster"])


@pytest.mark.parametrize("driver", ["sumo", "constant-velocity"])
def test_a_demand_too_short_to_bring_a_vehicle_is_one_line(tmp_path, capsys, driver):
    code, _, err = run(capsys, "simulate", "--driver", driver, "--scale", "ci", "--duration", "2",
                       "--out", str(tmp_path / "run"), "--quiet")
    assert code == 2 and "recorded no vehicle" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run" / "recording.json").exists()
