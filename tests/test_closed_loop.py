"""Simulation-in-the-loop with real SUMO: accounting, fidelity to the driver, determinism."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from inttrajsim.closed_loop import _Fleet, simulate
from inttrajsim.driver_base import WARMUP_STEPS, ConstantVelocityDriver, SumoDriver
from inttrajsim.drivers import make_driver
from inttrajsim.model_driver import SAMPLING
from inttrajsim.errors import InputError
from inttrajsim.recording import states_at
from inttrajsim.evaluation import evaluate
from inttrajsim.scenario import Scenario

DURATION = 240.0


class LoggingDriver(ConstantVelocityDriver):
    """Constant velocity that remembers what it returned, and breaks one vehicle on purpose."""

    name = "logging-cv"

    def __init__(self, poison: int | None = None) -> None:
        self.returned: dict[tuple[str, int], np.ndarray] = {}
        self.poison = poison  # the n-th vehicle it drives gets a NaN prediction
        self.seen: list[str] = []

    def predict(self, scene):
        out = super().predict(scene)
        ids = [v for v, c in zip(scene.vehicle_ids, scene.controlled) if c]
        for k, vid in enumerate(ids):
            if vid not in self.seen:
                self.seen.append(vid)
            if self.poison is not None and self.seen[self.poison:self.poison + 1] == [vid]:
                out[k] = np.nan
            self.returned[(vid, scene.step + 1)] = out[k].copy()
        assert scene.history.shape == (len(scene.vehicle_ids), self.history_steps, 2)
        assert np.isfinite(scene.history[scene.controlled]).all()  # full history when driven
        return out


@pytest.fixture(scope="module")
def scenario(paper_plan):
    return Scenario(paper_plan, 11, DURATION)


@pytest.fixture(scope="module")
def cv_run(scenario, imap):
    return simulate(scenario, ConstantVelocityDriver(), imap, progress=False)


def accounted(meta) -> int:
    v = meta["vehicles"]
    return (len(v["completed"]) + len(v["completed_by_sumo"])
            + sum(len(ids) for ids in v["removed"].values()) + len(v["never_in_study_area"])
            + len(v["still_in_network_at_end"]))


def test_fleet_slots_grow_keep_windows_and_are_reset_on_reuse():
    """The loop's slot arrays: more vehicles than the first allocation, a window with NaN before
    the entry, and a freed slot handed to a newcomer starts empty and not driven."""
    fleet = _Fleet(steps=4)
    ids = [f"v{k}" for k in range(100)]
    slots = fleet.push(ids, fleet.lookup(ids), 0, np.arange(200.0).reshape(100, 2),
                       lambda vid: int(vid[1:]) % 9)
    assert len(set(slots.tolist())) == 100 and (fleet.lookup(ids) == slots).all()
    assert fleet.movement[slots].tolist() == [k % 9 for k in range(100)]
    for step in (1, 2):
        fleet.push(ids[:1], fleet.lookup(ids[:1]), step, np.array([[step, -step]], float),
                   lambda vid: 0)
    window = fleet.window(fleet.lookup(ids[:1]), 2)[0]
    np.testing.assert_array_equal(window, [[np.nan, np.nan], [0, 1], [1, -1], [2, -2]])
    fleet.driven[slots[0]] = True
    fleet.drop("v0")
    assert fleet.lookup(["v0"]).tolist() == [-1]
    new = fleet.push(["w"], fleet.lookup(["w"]), 3, np.array([[5.0, 5.0]]), lambda vid: 4)
    assert new[0] == slots[0] and not fleet.driven[new[0]] and fleet.count[new[0]] == 1
    assert fleet.movement[new[0]] == 4


def test_sumo_driver_through_the_loop_is_the_ground_truth(scenario, imap):
    from inttrajsim.groundtruth import record_ground_truth

    truth = record_ground_truth(scenario, imap, progress=False)
    loop = simulate(scenario, SumoDriver(), imap, progress=False)
    pd.testing.assert_frame_equal(truth.frame, loop.frame)
    pd.testing.assert_frame_equal(evaluate(truth, imap).table, evaluate(loop, imap).table)
    assert loop.vehicles["driven_by_driver"] == 0
    assert accounted(loop.meta) == loop.vehicles["inserted"]


def test_every_inserted_vehicle_is_accounted_for(cv_run):
    frame, meta = cv_run.frame, cv_run.meta
    v = meta["vehicles"]
    assert v["inserted"] > 30 and v["driven_by_driver"] > 0
    assert accounted(meta) == v["inserted"]
    all_ids = (v["completed"] + v["completed_by_sumo"] + v["never_in_study_area"]
               + v["still_in_network_at_end"] + [i for ids in v["removed"].values() for i in ids])
    assert len(all_ids) == len(set(all_ids))  # each vehicle has exactly one outcome
    assert set(frame["controller"]) == {"sumo", "constant-velocity"}
    assert meta["driver"] == "constant-velocity" and meta["kind"] == "rollout"


def test_warmup_then_driver_and_same_seed_same_table(cv_run, scenario, imap):
    frame = cv_run.frame
    first_rows = frame.sort_values("step").groupby("vehicle_id").head(WARMUP_STEPS)
    assert set(first_rows["controller"]) == {"sumo"}
    again = simulate(scenario, ConstantVelocityDriver(), imap, progress=False)
    pd.testing.assert_frame_equal(frame, again.frame)
    pd.testing.assert_frame_equal(evaluate(cv_run, imap).table, evaluate(again, imap).table)


def test_recording_holds_exactly_what_the_driver_returned(scenario, imap):
    driver = LoggingDriver(poison=3)
    recording = simulate(scenario, driver, imap, progress=False)
    frame, meta = recording.frame, recording.meta
    driven = frame[frame["controller"] == driver.name]
    assert len(driven) > 100
    for row in driven.itertuples():
        np.testing.assert_array_equal([row.x, row.y], driver.returned[(row.vehicle_id, row.step)])
    poisoned = driver.seen[3]
    assert meta["vehicles"]["removed"]["invalid_prediction"] == [poisoned]
    assert accounted(meta) == meta["vehicles"]["inserted"]


def test_a_driver_that_reads_them_is_shown_the_approaching_vehicles_the_recording_keeps(
        scenario, imap):
    """The vehicles SUMO drives towards the study area, as the loop shows them live, are the
    rows of the rollout's approaching table at that step (training reads that table), and a
    driver that does not read them is shown none."""
    class Watching(ConstantVelocityDriver):
        reads_approaching = True

        def __init__(self) -> None:
            self.shown: dict[int, tuple] = {}

        def predict(self, scene):
            far = scene.approaching
            self.shown[scene.step] = (far.xy.copy(), far.speed.copy(), far.movement.copy(),
                                      "".join(far.signal[0]) if len(far.xy) else None)
            return super().predict(scene)

    driver = Watching()
    rollout = simulate(scenario, driver, imap, progress=False)
    table = rollout.approaching
    assert len(driver.shown) > 500 and sum(len(v[0]) for v in driver.shown.values()) > 2000
    for step, (xy, speed, movement, state) in driver.shown.items():
        rows = table[table["step"] == step].sort_values(["x", "y"])
        order = np.lexsort((xy[:, 1], xy[:, 0]))
        np.testing.assert_array_equal(xy[order], rows[["x", "y"]].to_numpy())
        np.testing.assert_allclose(speed[order], rows["speed"].to_numpy(), atol=1e-9)
        codes = imap.movement_code(rows["approach"].to_numpy(), rows["maneuver"].to_numpy())
        np.testing.assert_array_equal(movement[order], codes)
        assert state in (None, "".join(states_at(rollout.timeline, [step])[0]))
    assert not imap.in_study_area(table[["x", "y"]].to_numpy()).any()

    class Blind(ConstantVelocityDriver):
        def predict(self, scene):
            assert scene.approaching is None
            return super().predict(scene)

    simulate(Scenario(scenario.plan, scenario.seed, 60.0), Blind(), imap, progress=False)


def test_a_driver_that_returns_too_few_positions_is_named(scenario, imap):
    class Short(ConstantVelocityDriver):
        name = "short"

        def predict(self, scene):
            return super().predict(scene)[1:]

    with pytest.raises(ValueError, match="driver short returned .* positions for .* controlled"):
        simulate(scenario, Short(), imap, progress=False)


def test_driver_names_and_checkpoints_are_checked_before_sumo_starts():
    with pytest.raises(InputError, match="unknown driver 'magic'"):
        make_driver("magic")
    with pytest.raises(InputError, match="takes no --checkpoint"):
        make_driver("constant-velocity", "model.pt")


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A small, untrained IntTrajSim checkpoint."""
    import torch

    from inttrajsim.models import ModelConfig, build_model
    from inttrajsim.checkpoint import default_config, save_checkpoint

    torch.manual_seed(0)
    config = default_config("inttrajsim", "ci",
                            model_config=ModelConfig(hidden=32, future_hidden=16))
    path = tmp_path_factory.mktemp("checkpoint") / "best.pt"
    save_checkpoint(path, build_model(config.model), config, "sha", 1, [], None)
    return str(path)


@pytest.mark.parametrize("sample", [False, True], ids=["most-likely", "sample"])
def test_a_learned_driver_in_the_loop_is_accounted_for_and_seeded(sample, imap, paper_plan,
                                                                   tiny_checkpoint):
    """The checkpoint drives through the ONNX Runtime graph: every inserted vehicle is
    accounted for, and the same seed gives the same rollout."""
    short = Scenario(paper_plan, 11, 90.0)
    runs = [simulate(short, make_driver("inttrajsim", tiny_checkpoint, sample=sample, seed=5,
                                        imap=imap), imap, progress=False) for _ in range(2)]
    first, again = runs
    assert (first.frame["controller"] == "inttrajsim").sum() > 50
    assert accounted(first.meta) == first.vehicles["inserted"]
    assert first.meta["driver_settings"]["sample"] is sample
    pd.testing.assert_frame_equal(first.frame, again.frame)
    other = simulate(short, make_driver("inttrajsim", tiny_checkpoint, sample=sample, seed=6,
                                        imap=imap), imap, progress=False)
    # another seed: another rollout where the driver samples, the same one where it does not
    assert other.frame.equals(first.frame) is not sample
    if sample:
        assert first.meta["driver_settings"]["sampling"] == SAMPLING.to_json()


def test_a_rollout_is_kept_only_for_the_same_driver_settings(tiny_checkpoint, tmp_path, capsys):
    from inttrajsim.pipeline import run_rollout

    out = tmp_path / "rollout"
    run_rollout(out, "inttrajsim", tiny_checkpoint, scale="ci", duration=40.0, progress=False)
    run_rollout(out, "inttrajsim", tiny_checkpoint, scale="ci", duration=40.0, progress=False)
    assert "already present and verified, kept" in capsys.readouterr().out
    with pytest.raises(InputError, match="driver settings .*'sample': False.*--force"):
        run_rollout(out, "inttrajsim", tiny_checkpoint, scale="ci", duration=40.0, sample=True,
                    progress=False)


def test_the_no_reverse_rule_never_steps_backwards(imap, tiny_checkpoint):
    """An untrained model drives every which way; with ``no_reverse`` the exam sees no backward
    travel anywhere, and the rule is in the driver's settings."""
    from inttrajsim.exam import run_exam

    plain = make_driver("inttrajsim", tiny_checkpoint, imap=imap)
    ruled = make_driver("inttrajsim", tiny_checkpoint, imap=imap, rules=("no_reverse",))
    assert ruled.settings["rules"] == ["no_reverse"] and "rules" not in plain.settings
    starts = run_exam(ruled, imap).query("kind == 'start_from_rest'")
    assert (starts["backward_m"] <= 0.02).all()
    with pytest.raises(InputError, match="unknown driver rule"):
        make_driver("inttrajsim", tiny_checkpoint, imap=imap, rules=("teleport",))
    with pytest.raises(InputError, match="takes no --rule"):
        make_driver("constant-velocity", rules=("no_reverse",))


def test_the_decel_limit_rule_brakes_at_most_as_hard_as_sumo_cars(imap, paper_plan,
                                                                  tiny_checkpoint):
    """Known answer: at 10 m/s a planned 0.5 m step (braking at 50 m/s^2) becomes the step of
    braking at 4.5 m/s^2 in the same direction; a step from rest and a gentle one are kept. In
    the loop no driven step is slower than the one before by more than the limit."""
    from inttrajsim.constants import SUMO_DECEL as DECEL_LIMIT

    driver = make_driver("inttrajsim", tiny_checkpoint, imap=imap, rules=("decel_limit",))
    current = np.array([[0.0, 0.0], [5.0, 5.0], [9.0, 9.0]])
    previous = np.array([[-1.0, 0.0], [5.0, 5.0], [8.3, 9.0]])
    step = np.array([[0.5, 0.0], [0.0, 0.0], [0.69, 0.0]])
    ruled = driver._apply_rules(step, current, previous, np.zeros(3, dtype=np.int64))
    np.testing.assert_allclose(ruled, [[1.0 - DECEL_LIMIT * 0.01, 0.0], [0, 0], [0.69, 0]])

    rollout = simulate(Scenario(paper_plan, 11, 60.0), driver, imap, progress=False)
    driven = rollout.frame.query("controller == 'inttrajsim'").sort_values(
        ["vehicle_id", "step"])
    steps = np.hypot(driven.groupby("vehicle_id")["x"].diff(),
                     driven.groupby("vehicle_id")["y"].diff())
    slowing = -steps.groupby(driven["vehicle_id"]).diff() / 0.1**2
    assert len(driven) > 100 and slowing.max() <= DECEL_LIMIT + 1e-3


def test_the_safety_layers_in_the_loop_only_shorten_and_are_reported(imap, paper_plan,
                                                                     tiny_checkpoint):
    """In a live run, every step each layer (give_way, then keep_clear) gives is the step it
    was handed or a shorter one along the same direction, and the sidecar counts what each
    acted (that they act is tests/test_safety.py's)."""
    from inttrajsim.safety import STAGES, GiveWay, KeepClear

    driver = make_driver("inttrajsim", tiny_checkpoint, imap=imap,
                         rules=("keep_clear", "give_way"))
    assert driver.settings["rules"] == ["give_way", "keep_clear"]
    calls = {layer: layer.__call__ for layer in (GiveWay, KeepClear)}
    seen = dict.fromkeys(calls, 0)

    def checked(layer):
        def call(self, scene, step, *links):
            out = calls[layer](self, scene, step, *links)
            ratio = np.hypot(*out.T) / np.maximum(np.hypot(*step.T), 1e-12)
            assert np.all(ratio <= 1.0 + 1e-9)
            np.testing.assert_allclose(out, step * np.minimum(ratio, 1.0)[:, None], atol=1e-9)
            seen[layer] += len(step)
            return out
        return call

    for layer in calls:
        layer.__call__ = checked(layer)
    try:
        rollout = simulate(Scenario(paper_plan, 11, 40.0), driver, imap, progress=False)
    finally:
        for layer, call in calls.items():
            layer.__call__ = call
    assert min(seen.values()) > 100
    shortened = rollout.meta["loop"]["keep_clear_shortened"]
    assert set(shortened) == set(STAGES) and min(shortened.values()) >= 0
    assert rollout.meta["loop"]["give_way_held"] >= 0
    assert accounted(rollout.meta) == rollout.vehicles["inserted"]


class ReferenceDriver:
    """The learned driver's planning written as plainly as it can be: every step the features
    of every controlled vehicle (:meth:`.ModelDriver.features`), each vehicle's plan held as a
    list of steps it still has to drive, cut at the next replanning step (a multiple of N) when
    it is made, and the model called on the rows that plan, in the scene's order. The loop's
    driver must drive exactly this (it builds features only for the vehicles that plan, at the
    steps where one does, and keeps each plan's step of making instead)."""

    def __init__(self, driver) -> None:
        self.driver, self.name = driver, driver.name
        self.history_steps, self.moves_vehicles = driver.history_steps, True
        self.left: dict[str, list[np.ndarray]] = {}
        self.calls: list[tuple[int, int]] = []  # (step, batch) of each model call

    def predict(self, scene):
        driver, n = self.driver, self.driver.replan_steps
        feats, current = driver.features(scene)
        ids = [v for v, c in zip(scene.vehicle_ids, scene.controlled) if c]
        self.left = {v: self.left[v] for v in ids if self.left.get(v)}
        planners = [k for k, v in enumerate(ids) if v not in self.left]
        if planners:
            arrays = {name: a[planners] for name, a in feats.arrays().items()}
            if driver.sample:
                arrays["uniform"] = driver.rng.random(len(planners), dtype=np.float32)
            plan = driver.plan(arrays).astype(np.float64)
            self.calls.append((scene.step, len(planners)))
            for k, steps in zip(planners, np.diff(plan, axis=1, prepend=0.0)):
                self.left[ids[k]] = list(steps[:n - scene.step % n])
        if not ids:
            return np.empty((0, 2))
        return current + np.stack([self.left[v].pop(0) for v in ids])


@pytest.mark.parametrize("sample, duration", [(False, 300.0), (True, 120.0)],
                         ids=["most-likely", "sample"])
def test_the_recommended_driver_drives_what_the_plain_reference_drives(sample, duration, imap,
                                                                      paper_plan):
    """The recommended checkpoint (0.5 s plans) on a ci-scale demand: the loop's driver gives
    the same rollout, row for row, as :class:`ReferenceDriver`; the model is called at the
    replanning steps with every driven vehicle and in between only for vehicles just taken
    over, so at most one call in N steps plus one per vehicle driven."""
    scenario = Scenario(paper_plan, 12, duration)
    fast = make_driver("inttrajsim", imap=imap, sample=sample, seed=3)
    n = fast.replan_steps
    assert n == 5 and fast.recipe.get("replan_steps") == 5
    calls = []
    plan = fast.plan
    fast.plan = lambda arrays: calls.append(len(arrays["history"])) or plan(arrays)
    reference = ReferenceDriver(make_driver("inttrajsim", imap=imap, sample=sample, seed=3))
    ours = simulate(scenario, fast, imap, progress=False)
    theirs = simulate(scenario, reference, imap, progress=False)
    pd.testing.assert_frame_equal(ours.frame, theirs.frame)
    assert ours.vehicles == theirs.vehicles
    assert (ours.frame["controller"] == "inttrajsim").sum() > 500
    assert calls == [batch for _, batch in reference.calls]
    driven = ours.vehicles["driven_by_driver"]
    between = [batch for step, batch in reference.calls if step % n]
    assert len(between) <= driven and sum(between) <= driven
    steps = ours.frame["step"].nunique()
    assert len(calls) <= steps / n + driven + 1
