"""Signal plans: shipped names, user files, and clear errors for bad ones."""

from __future__ import annotations

import numpy as np
import pytest

from inttrajsim.errors import InputError
from inttrajsim.groundtruth import record_ground_truth
from inttrajsim.recording import states_at
from inttrajsim.scenario import Scenario, load_plan, plan_names, plans_dir

TWO_PHASE = """<additional>
  <tlLogic id="C" type="static" programID="twophase" offset="0">
    <phase duration="30" state="GGGgrrrGGGg"/>
    <phase duration="{d2}" state="{s2}"/>
  </tlLogic>
</additional>"""


def write(tmp_path, text, name="plan.add.xml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_shipped_plan_names():
    assert "paper" in plan_names()
    assert load_plan("paper").path == plans_dir() / "paper.add.xml"


@pytest.mark.parametrize("text, message", [
    ("<additional><tlLogic id='C'", "not well-formed XML"),
    ("<additional/>", "0 <tlLogic id=\"C\">"),
    ("<additional><tlLogic id='C'/></additional>", "no <phase>"),
    (TWO_PHASE.format(d2="0", s2="rrrrGGGrrrr"), "positive, finite number"),
    (TWO_PHASE.format(d2="abc", s2="rrrrGGGrrrr"), "positive, finite number"),
    (TWO_PHASE.format(d2="20", s2="rrrrGGG"), "7 characters but the network has 11"),
    (TWO_PHASE.format(d2="20", s2="rrrrGGGrrrX"), "invalid characters ['X']"),
    (TWO_PHASE.format(d2="1e300", s2="rrrrGGGrrrr"), "outside 0.1 s (one simulation step) to 3600 s"),
    (TWO_PHASE.format(d2="inf", s2="rrrrGGGrrrr"), "positive, finite number"),
    (TWO_PHASE.format(d2="0.01", s2="rrrrGGGrrrr"), "outside 0.1 s"),
    (TWO_PHASE.replace('type="static"', 'type="bogus"').format(d2="20", s2="rrrrGGGrrrr"),
     "is not one of SUMO's types static, actuated, delay_based, NEMA"),
    (TWO_PHASE.replace('duration="30"', 'duration="30" minDur="nan"').format(
        d2="20", s2="rrrrGGGrrrr"), "minDur 'nan'"),
    (TWO_PHASE.replace("</additional>", '<tlLogic id="C" programID="b"><phase duration="5" '
                       'state="GGGGGGGGGGG"/></tlLogic></additional>').format(
        d2="20", s2="rrrrGGGrrrr"), "2 <tlLogic id=\"C\">"),
    (TWO_PHASE.replace("</additional>", '<tlLogic id="D" programID="b"><phase duration="5" '
                       'state="GGGGGGGGGGG"/></tlLogic></additional>').format(
        d2="20", s2="rrrrGGGrrrr"), "<tlLogic> for D"),
    (TWO_PHASE.replace('<phase duration="{d2}" state="{s2}"/>',
                       '<param key="x" value="1"><phase duration="{d2}" state="{s2}"/></param>')
     .format(d2="20", s2="rrrrGGGrrrr"), "<phase> nested in another element"),
    ("<additional><group>" + TWO_PHASE.removeprefix("<additional>").replace(
        "</additional>", "</group></additional>").format(d2="20", s2="rrrrGGGrrrr"),
     "<tlLogic> is nested in another element"),
])
def test_malformed_plan_files_name_the_problem(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(InputError) as info:
        load_plan(path, n_links=11)
    assert message in str(info.value) and str(path) in str(info.value)


def test_a_comma_in_the_plan_path_is_refused(tmp_path):
    """SUMO splits --additional-files on commas: such a path would name two files."""
    path = write(tmp_path, TWO_PHASE.format(d2="20", s2="rrrrGGGrrrr"), name="a,b.add.xml")
    with pytest.raises(InputError, match="has a comma, and SUMO splits its file lists"):
        load_plan(path, n_links=11)


def test_a_link_that_never_gets_green_is_warned_about_on_one_line(tmp_path, capsys):
    """A plan whose link 10 (the EB left) is never green runs (a what-if may close a
    movement), with one warning line naming the link."""
    path = write(tmp_path, TWO_PHASE.format(d2="20", s2="rrrrGGGrrrr").replace(
        'state="GGGgrrrGGGg"', 'state="GGGgrrrGGGr"'))
    plan = load_plan(path, n_links=11)
    load_plan(path, n_links=11)  # warned once per process
    err = capsys.readouterr().err
    assert len(plan.phases) == 2 and len(err.strip().splitlines()) == 1
    assert "link 10 never gets a green" in err and str(path) in err
    load_plan("paper", n_links=11)
    assert capsys.readouterr().err == ""


def test_bad_plans_end_in_one_line_and_exit_2_before_sumo_starts(tmp_path, capsys):
    from inttrajsim.cli import main

    path = write(tmp_path, TWO_PHASE.format(d2="1e300", s2="rrrrGGGrrrr"))
    out = tmp_path / "out"
    assert main(["generate", "--scale", "ci", "--duration", "30", "--plan", str(path),
                 "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "phase 1 has duration '1e300'" in err


def test_unknown_plan_name_lists_the_known_ones():
    with pytest.raises(InputError, match="unknown signal plan 'rush'.*paper"):
        load_plan("rush")


def test_a_user_plan_file_drives_sumo(tmp_path, imap):
    """A what-if plan is one file: SUMO runs it and the recording's timeline follows it."""
    plan = load_plan(write(tmp_path, TWO_PHASE.format(d2="20", s2="rrrrGGGrrrr")),
                     n_links=imap.n_links)
    assert plan.name == "plan" and plan.cycle == 50.0
    recording = record_ground_truth(Scenario(plan, 5, 120.0), imap, progress=False)
    frame, timeline = recording.frame, recording.timeline
    changes = [step for step, _ in timeline]
    assert [state for _, state in timeline[:3]] == ["GGGgrrrGGGg", "rrrrGGGrrrr", "GGGgrrrGGGg"]
    assert changes[1] - changes[0] == 300 and changes[2] - changes[1] == 200
    # each row's signal is its link's character of the state in force
    rows = frame[frame["signal"] != ""]
    states = states_at(timeline, rows["step"].to_numpy())
    assert set(np.unique(states)) <= set("Ggr")
    assert set(rows["signal"]) <= {"G", "g", "r"}


@pytest.mark.parametrize("name", ["actuated", "long_cycle", "paper", "permissive_lefts"])
def test_every_shipped_plan_loads_and_sumo_runs_it(name, imap):
    """Each plan beside paper.add.xml is valid for the network, and SUMO's signal timeline
    follows its phases."""
    from inttrajsim.scenario import plan_names

    assert name in plan_names()
    plan = load_plan(name, n_links=imap.n_links)
    assert plan.program_id == name and plan.type == ("actuated" if name == "actuated"
                                                     else "static")
    recording = record_ground_truth(Scenario(plan, 5, plan.cycle + 10.0), imap, progress=False)
    states = [state for _, state in recording.timeline]
    assert states[:len(plan.phases)] == [p.state for p in plan.phases]


def _phase_durations(timeline) -> list[tuple[str, int]]:
    steps = [step for step, _ in timeline]
    return [(state, b - a) for (a, state), b in zip(timeline, steps[1:])]


def test_the_actuated_plan_follows_where_the_loop_puts_the_vehicles(imap):
    """SUMO's actuated control sees the loop's vehicles: with the SUMO driver through the loop
    its timeline is the plain ground truth's; with a driver that stops every vehicle where it
    takes it over (upstream of the stop lines, on the approach lanes' detectors) the greens
    run differently, each within its minDur..maxDur (steps of 0.1 s)."""
    from adversarial import StandingStill

    from inttrajsim.closed_loop import simulate
    from inttrajsim.driver_base import SumoDriver

    plan = load_plan("actuated", n_links=imap.n_links)
    scenario = Scenario(plan, 8, 300.0)
    truth = record_ground_truth(scenario, imap, progress=False)
    through_loop = simulate(scenario, SumoDriver(), imap, progress=False)
    standing = simulate(scenario, StandingStill(seed=8), imap, progress=False)
    assert through_loop.timeline == truth.timeline
    durations = _phase_durations(standing.timeline)
    assert durations != _phase_durations(truth.timeline)[:len(durations)]
    bounds = {"rrrrrrrGGGG": (50, 200), "GGGgrrrGGGr": (100, 600), "rrrrGGGrrrr": (80, 400)}
    for state, steps in durations:
        low, high = bounds.get(state, (0, 10**6))
        assert low <= steps <= high, (state, steps)
