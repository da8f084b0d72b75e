"""Bad inputs that ended in tracebacks or hangs, and outputs that could go stale (issue 30):
each ends in one line and exit 2 before any work, or runs correctly."""

from __future__ import annotations

import json
import shutil

import pytest

from inttrajsim.cli import main
from inttrajsim.fileio import locked_folder


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def ground_truth(tmp_path_factory):
    from inttrajsim.pipeline import generate_recordings

    out = tmp_path_factory.mktemp("gt") / "rec"
    generate_recordings(out, "ci", 3, 20.0, progress=False)
    return out


def _copy_with_meta(src, dst, **changes):
    """A copy of the recording ``src`` whose sidecar has ``changes`` (the parquet's checksum
    still holds: the sidecar vouches for the parquet, not for itself)."""
    dst.mkdir(parents=True)
    for table in ("recording.parquet", "approaching.parquet"):
        shutil.copy(src / table, dst / table)
    meta = json.loads((src / "recording.json").read_text())
    (dst / "recording.json").write_text(json.dumps({**meta, **changes}))
    return dst


@pytest.mark.parametrize("duration", ["1e300", "86401", "inf"])
def test_generate_refuses_a_duration_beyond_the_bound_before_any_work(tmp_path, capsys,
                                                                      duration):
    from inttrajsim.fileio import cache_dir

    before = set(cache_dir().iterdir()) if cache_dir().exists() else set()
    out = tmp_path / "out"
    code, _, err = run(capsys, "generate", "--scale", "ci", "--duration", duration, "--out",
                       str(out), "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--duration" in err and not out.exists()
    assert (set(cache_dir().iterdir()) if cache_dir().exists() else set()) == before


def test_a_half_built_cache_folder_is_removed_by_the_next_run_of_any_key(tmp_path,
                                                                         monkeypatch):
    import inttrajsim.fileio as fileio

    monkeypatch.setenv("INTTRAJSIM_CACHE", str(tmp_path))
    stale = tmp_path / ".demand-0123456789abcdef.k2j_x9q1"  # a killed build's folder
    (stale / "sub").mkdir(parents=True)
    (stale / "sub" / "routes.rou.xml").write_text("<routes>")
    (tmp_path / ".demand-0123456789abcdef.lock").touch()
    built = fileio.build_cached("other-key", lambda tmp: (tmp / "x").write_text("1"))
    assert (built / "x").read_text() == "1" and not stale.exists()


def test_a_half_built_cache_folder_being_built_is_left_alone(tmp_path):
    import fcntl
    import os

    from inttrajsim.fileio import remove_stale_builds

    building = tmp_path / ".net-abc.xyz"
    building.mkdir()
    lock = tmp_path / ".net-abc.lock"
    lock.touch()
    fd = os.open(lock, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # another process is building it
        assert remove_stale_builds(tmp_path) == [] and building.exists()
    finally:
        os.close(fd)
    assert remove_stale_builds(tmp_path) == [building] and not building.exists()


@pytest.mark.parametrize("changes, message", [
    ({"driver": "constant-velocity", "kind": "rollout"}, "was driven by constant-velocity"),
    ({"random_stops": {"share": 0.3}}, "is a --random-stops recording"),
])
def test_ssm_check_refuses_what_a_sumo_rerun_cannot_reproduce(tmp_path, capsys, ground_truth,
                                                              changes, message):
    rec = _copy_with_meta(ground_truth, tmp_path / "rec", **changes)
    code, _, err = run(capsys, "ssm-check", str(rec), "--out", str(tmp_path / "out"),
                       "--quiet")
    assert code == 2 and len(err.strip().splitlines()) == 1 and message in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", ["evaluate", "ssm-check", "evaluate-open-loop"])
def test_commands_that_write_an_output_folder_take_its_lock(tmp_path, capsys, ground_truth,
                                                            command):
    out = tmp_path / "out"
    argv = {"evaluate": ["evaluate", str(ground_truth)],
            "ssm-check": ["ssm-check", str(ground_truth), "--quiet"],
            "evaluate-open-loop": ["evaluate-open-loop", "--checkpoint", "missing.pt",
                                   "--data", str(ground_truth), "--quiet"]}[command]
    with locked_folder(out):
        code, _, err = run(capsys, *argv, "--out", str(out))
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "is being written by another inttrajsim run" in err


def test_evaluate_removes_the_paper_comparison_of_a_previous_recording(tmp_path, capsys,
                                                                       ground_truth):
    out = tmp_path / "out"
    assert run(capsys, "evaluate", str(ground_truth), "--out", str(out))[0] == 0
    assert (out / "table_vs_paper.csv").exists() and (out / "table_vs_paper.md").exists()
    other = _copy_with_meta(ground_truth, tmp_path / "cv", driver="constant-velocity",
                            kind="rollout")
    assert run(capsys, "evaluate", str(other), "--out", str(out))[0] == 0
    assert not (out / "table_vs_paper.csv").exists()
    assert not (out / "table_vs_paper.md").exists()
    assert json.loads((out / "evaluation.json").read_text())["driver"] == "constant-velocity"
    assert "constant" in (out / "table.md").read_text().lower()


def test_an_empty_out_is_refused(capsys):
    code, _, err = run(capsys, "generate", "--scale", "ci", "--duration", "20", "--out", "",
                       "--quiet")
    assert code == 2 and "--out is empty" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, message", [
    (["--sample-seed", "3"], "--sample-seed without --sample"),
    (["--sample", "--sample-seed", "-1"], "--sample-seed -1 is out of range"),
])
def test_a_sample_seed_needs_sampling_and_a_seed_sumo_can_take(tmp_path, capsys, argv,
                                                               message):
    out = tmp_path / "out"
    code, _, err = run(capsys, "simulate", "--driver", "inttrajsim", "--scale", "ci",
                       "--duration", "20", "--out", str(out), "--quiet", *argv)
    assert code == 2 and len(err.strip().splitlines()) == 1 and message in err
    assert not out.exists()
