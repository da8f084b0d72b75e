"""The `inttrajsim generate` command: outputs, layout, and one clear line for bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from inttrajsim.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_generate_one_recording_then_keep_or_refuse(tmp_path, capsys):
    out = tmp_path / "rec"
    code, stdout, _ = run(capsys, "generate", "--scale", "ci", "--seed", "3", "--duration", "60",
                          "--out", str(out), "--quiet")
    assert code == 0 and "recording.parquet" in stdout
    assert sorted(p.name for p in out.iterdir()) == ["approaching.parquet", "recording.json",
                                                     "recording.parquet"]
    meta = json.loads((out / "recording.json").read_text())
    assert meta["scenario"]["seed"] == 3 and meta["scale"] == "ci"
    before = (out / "recording.parquet").stat().st_mtime_ns

    # same scenario again: kept, nothing rewritten (an interrupted paper run resumes this way)
    code, stdout, _ = run(capsys, "generate", "--scale", "ci", "--seed", "3", "--duration", "60",
                          "--out", str(out), "--quiet")
    assert code == 0 and "already present" in stdout
    assert (out / "recording.parquet").stat().st_mtime_ns == before

    # another scenario into the same folder: refused, folder untouched
    code, _, err = run(capsys, "generate", "--scale", "ci", "--seed", "4", "--duration", "60",
                       "--out", str(out), "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "already holds a recording" in err and "--force" in err
    assert (out / "recording.parquet").stat().st_mtime_ns == before

    code, _, _ = run(capsys, "generate", "--scale", "ci", "--seed", "4", "--duration", "60",
                     "--out", str(out), "--quiet", "--force")
    assert code == 0
    assert json.loads((out / "recording.json").read_text())["scenario"]["seed"] == 4


def test_scale_without_duration_writes_train_and_eval(tmp_path, capsys):
    code, _, _ = run(capsys, "generate", "--scale", "ci", "--seed", "5", "--out", str(tmp_path),
                     "--quiet")
    assert code == 0
    train = json.loads((tmp_path / "train" / "recording.json").read_text())["scenario"]
    evaluation = json.loads((tmp_path / "eval" / "recording.json").read_text())["scenario"]
    assert (train["seed"], train["duration_s"]) == (5, 600.0)
    assert (evaluation["seed"], evaluation["duration_s"]) == (1005, 300.0)


@pytest.mark.parametrize("args, message", [
    (["--scale", "huge"], "unknown scale 'huge': use one of ci, paper"),
    (["--duration", "0"], "--duration 0.0 is not a positive, finite number"),
    (["--duration", "-5"], "--duration -5.0 is not a positive, finite number"),
    (["--duration", "inf"], "--duration inf is not a positive, finite number"),
    (["--seed", "-1", "--duration", "10"], "--seed -1 is out of range"),
    (["--seed", str(2**31 - 1000), "--duration", "10"], "is out of range: pass an integer"),
    (["--plan", "nosuchplan", "--duration", "10"], "unknown signal plan 'nosuchplan'"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, args, message):
    out = tmp_path / "rec"
    code, _, err = run(capsys, "generate", *args, "--out", str(out), "--quiet")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and message in err
    assert not out.exists()


def test_malformed_plan_file_from_the_command_line(tmp_path, capsys):
    plan = tmp_path / "broken.add.xml"
    plan.write_text("<additional><tlLogic id='C'><phase duration='5' state='GGG'/>"
                    "</tlLogic></additional>")
    code, _, err = run(capsys, "generate", "--plan", str(plan), "--duration", "10", "--out",
                       str(tmp_path / "rec"))
    assert code == 2 and "3 characters but the network has 11" in err


def test_console_script_is_installed():
    exe = shutil.which("inttrajsim", path=str(__import__("pathlib").Path(sys.executable).parent))
    assert exe is not None
    proc = subprocess.run([exe, "generate", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "--scale" in proc.stdout
