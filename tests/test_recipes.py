"""Recipes as data: the shipped recipe files, malformed ones refused, and `train --recipe` at
ci scale running every stage, recording its recipe, inheriting options and resuming."""

from __future__ import annotations

import hashlib
import re
import shutil

import pytest

from inttrajsim import recipe as recipes
from inttrajsim.checkpoint import TrainConfig, read_checkpoint
from inttrajsim.cli import main
from inttrajsim.errors import InputError


def test_the_shipped_recipes_and_the_recommended_one():
    assert {recipes.AS_SPECIFIED, recipes.RECOMMENDED} <= set(recipes.recipe_names())
    rest = recipes.get_recipe(recipes.RECOMMENDED)
    assert [s.name for s in rest.stages] == ["base", "rest"]
    assert rest.stages[1].parent == "base" and rest.replan_steps == 5
    assert rest.recordings["train_stops"].duration("paper") == 10800.0
    assert rest.recordings["train_stops"].seed() == 43
    assert rest.record("rest", "abc") == {"name": "rest", "stage": "rest",
                                          "parent_sha256": "abc", "replan_steps": 5,
                                          "rules": []}
    values = recipes.stage_values(rest, rest.stages[0], "paper", 0)
    assert values["epochs"] == 8 and values["frame"] == "route" and values["seed"] == 0
    base = recipes.new_config("inttrajsim", "paper", values)
    assert base.model.frame == "route" and base.perturb_share == 0.3 and base.drop_forced_stops
    paper = recipes.get_recipe(recipes.AS_SPECIFIED)
    assert paper.replan_steps == 1 and len(paper.stages) == 1 and not paper.stages[0].options
    approach = recipes.get_recipe("approach")
    assert approach.extends == "rest" and approach.recordings == rest.recordings
    assert [(s.name, s.parent) for s in approach.stages] == [("approach", "rest")]


@pytest.mark.parametrize("text, message", [
    ("stages = [", "malformed"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n[recordings.train]\n'
     '[[stages]]\nname = "a"\ndata = ["train"]\noptions = { perturbb = 0.3 }\n',
     "no training option perturbb"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n[recordings.train]\n'
     '[[stages]]\nname = "a"\ndata = ["train"]\nparent = "b"\n', "no earlier stage"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n[recordings.train]\n'
     '[[stages]]\nname = "a"\ndata = ["stops"]\n', "not among its recordings"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 50\n[recordings.train]\n'
     '[[stages]]\nname = "a"\ndata = ["train"]\n', "replan_steps 50"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 5\nstages = []\n'
     '[recordings.train]\n', "no [[stages]]"),
    ('description = "x"\nextends = "nothing"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n'
     '[[stages]]\nname = "a"\ndata = ["train"]\n', "extends 'nothing', which is no other"),
    ('description = "x"\nextends = "rest"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n'
     '[[stages]]\nname = "a"\nparent = "c"\ndata = ["train"]\n', "nor one of rest"),
    ('description = "x"\nextends = "rest"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n'
     '[[stages]]\nname = "base"\nparent = "rest"\ndata = ["train"]\n', "stage base twice"),
    ('description = "x"\nextends = "approach"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n'
     '[[stages]]\nname = "a"\nparent = "approach"\ndata = ["train"]\n', "one level only"),
])
def test_a_malformed_recipe_file_is_one_clear_error(tmp_path, monkeypatch, text, message):
    for shipped in ("rest", "approach"):  # the recipes the cases extend
        shutil.copy(recipes.RECIPE_DIR / f"{shipped}.toml", tmp_path)
    monkeypatch.setattr(recipes, "RECIPE_DIR", tmp_path)
    (tmp_path / "mine.toml").write_text(text)
    with pytest.raises(InputError, match=re.escape(message)):
        recipes.get_recipe("mine")


def test_train_recipe_runs_every_stage_records_it_and_resumes(tmp_path, monkeypatch, capsys,
                                                               private_cache):
    """`inttrajsim train --recipe rest --model earlier --scale ci`: both recordings generated,
    the base stage, then the fine-tuning stage from its best checkpoint; killed in the second
    stage, the same command keeps the first and finishes the second."""
    import inttrajsim.train as train_module

    monkeypatch.chdir(tmp_path)
    argv = ["train", "--recipe", "rest", "--model", "earlier", "--scale", "ci", "--threads", "1",
            "--quiet"]
    real_train, calls = train_module.train, []

    def killed_in_second_stage(*args, **kwargs):
        calls.append(kwargs["recipe"]["stage"])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_train(*args, **kwargs)

    monkeypatch.setattr(train_module, "train", killed_in_second_stage)
    with pytest.raises(KeyboardInterrupt):
        main(argv)
    monkeypatch.setattr(train_module, "train", real_train)
    out = tmp_path / "results" / "ci" / "checkpoints" / "rest" / "earlier"
    base = out / "stages" / "base" / "best.pt"
    base_bytes = base.read_bytes()
    assert main(argv) == 0
    assert "stage base of rest already trained, kept" in capsys.readouterr().out
    assert base.read_bytes() == base_bytes
    ckpt = read_checkpoint(out / "best.pt", "earlier")
    assert ckpt["recipe"] == {"name": "rest", "stage": "rest", "replan_steps": 5, "rules": [],
                              "parent_sha256": hashlib.sha256(base_bytes).hexdigest()}
    assert read_checkpoint(base)["recipe"]["stage"] == "base"
    config = TrainConfig.from_dict(ckpt["config"])
    assert config.model.frame == "route" and config.model.foes and config.perturb_share == 0.3
    assert config.yield_everywhere and config.permissive_foe_repeats == 10
    assert {p.name for p in (tmp_path / "data" / "ci").iterdir()} == {"train", "train_stops"}
    shutil.rmtree(base.parent)  # a finished recipe needs its last stage only
    assert main(argv) == 0
    assert capsys.readouterr().out.count("already trained, kept") == 1
    # A recipe that extends rest keeps rest's last stage and fine-tunes its checkpoint.
    assert main([*argv[:2], "approach", *argv[3:]]) == 0
    assert capsys.readouterr().out.count("stage rest of rest already trained, kept") == 1
    extended = read_checkpoint(tmp_path / "results" / "ci" / "checkpoints" / "approach" /
                               "earlier" / "best.pt", "earlier")
    assert extended["recipe"] == {"name": "approach", "stage": "approach", "replan_steps": 5,
                                  "rules": [], "parent_sha256": hashlib.sha256(
                                      (out / "best.pt").read_bytes()).hexdigest()}
    config = TrainConfig.from_dict(extended["config"])
    assert config.model.approach and config.model.foes and config.permissive_foe_repeats == 10
    shutil.rmtree(tmp_path / "data")


def _named_checkpoints() -> dict[str, set]:
    """Every checkpoint a paper-scale sweep or benchmark variant names, by who names it."""
    import importlib.util

    from inttrajsim.notebook import REPO_ROOT, SWEEPS
    from inttrajsim.sweep import parse_driver

    spec = importlib.util.spec_from_file_location("recipes_benchmark",
                                                  REPO_ROOT / "benchmarks" / "recipes.py")
    benchmark = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(benchmark)
    named = {f"sweep {name}": {parse_driver(d).checkpoint for d in config["drivers"]} - {None}
             for name, config in SWEEPS["paper"].items()}
    named["benchmarks/recipes.py"] = {v[1] for v in benchmark.VARIANTS.values() if v[1]}
    return named


def test_every_checkpoint_a_sweep_or_variant_names_exists_and_no_other_is_committed():
    from inttrajsim.drivers import recommended_checkpoint
    from inttrajsim.notebook import REPO_ROOT

    named = _named_checkpoints()
    missing = sorted(f"{who}: {path}" for who, paths in named.items() for path in paths
                     if not (REPO_ROOT / path).is_file())
    assert not missing, f"named but not committed: {missing}"
    used = {str(REPO_ROOT / p) for paths in named.values() for p in paths}
    used |= {str(recommended_checkpoint(m)) for m in ("inttrajsim", "earlier")}
    committed = {str(p) for p in (REPO_ROOT / "results" / "paper").rglob("*.pt")}
    assert committed <= used, f"committed but used by nothing: {sorted(committed - used)}"


def test_simulate_with_no_other_flag_drives_the_recommended_checkpoint(tmp_path, capsys):
    """`inttrajsim simulate --driver inttrajsim --scale ci --out DIR` from a fresh clone: the
    sidecar names the recommended checkpoint, its recipe and its 0.5 s plans."""
    import json

    from inttrajsim.drivers import recommended_checkpoint

    out = tmp_path / "run"
    assert main(["simulate", "--driver", "inttrajsim", "--scale", "ci", "--duration", "20",
                 "--out", str(out), "--quiet"]) == 0
    meta = json.loads((out / "recording.json").read_text())
    assert meta["checkpoint"] == str(recommended_checkpoint("inttrajsim"))
    assert meta["recipe"]["name"] == recipes.RECOMMENDED
    assert meta["driver_settings"]["replan_steps"] == 5
    assert meta["checkpoint_sha256"] == hashlib.sha256(
        recommended_checkpoint("inttrajsim").read_bytes()).hexdigest()
    # An explicit --replan-steps overrides the record.
    assert main(["simulate", "--driver", "inttrajsim", "--scale", "ci", "--duration", "20",
                 "--replan-steps", "1", "--out", str(tmp_path / "every-step"), "--quiet"]) == 0
    meta = json.loads((tmp_path / "every-step" / "recording.json").read_text())
    assert "replan_steps" not in meta["driver_settings"]


_ROUTES = """<routes>
  <vType id="car" length="5" minGap="2.5"/>
  <route id="eb_through" edges="EB_in EB_out"/>
  {extra}
</routes>
"""


@pytest.mark.parametrize("extra, message", [
    ('<vehicle id="a" route="eb_through" depart="0"/><route id="r2" edges="EB_in Main_St"/>',
     "names edge 'Main_St', not on the map"),
    ('<vehicle id="a" route="nowhere" depart="0"/>', "uses route 'nowhere'"),
    ('<vehicle id="a" route="eb_through" type="truck" depart="0"/>', "vehicle type 'truck'"),
    ('<trip id="t" from="NB_in" to="Exit_7" depart="1"/>', "names edge 'Exit_7'"),
    ('<vehicle id="a" route="eb_through" depart="soon"/>', "not a time"),
    ('<route id="u" edges="EB_in WB_out"/><vehicle id="a" route="u" depart="0"/>',
     "which the map does not connect"),
    ('<trip id="t" from="NB_in" to="SB_out" depart="1"/>', "no route on the map connects"),
    ('', "nothing to simulate"),
])
def test_a_route_file_with_an_unknown_edge_route_or_type_is_refused_before_sumo(
        tmp_path, capsys, extra, message):
    routes = tmp_path / "mine.rou.xml"
    routes.write_text(_ROUTES.format(extra=extra))
    assert main(["simulate", "--driver", "sumo", "--scale", "ci", "--routes", str(routes),
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()  # refused before the folder, the child or SUMO


def test_your_own_route_file_runs_its_vehicles_through_the_api(tmp_path):
    """`inttrajsim.simulate(routes=...)` runs exactly the file's vehicles (a flow and a trip
    included) and `inttrajsim.evaluate` tabulates them."""
    import inttrajsim

    routes = tmp_path / "mine.rou.xml"
    routes.write_text(_ROUTES.format(extra=(
        '<vehicle id="v0" type="car" route="eb_through" depart="0"/>'
        '<trip id="t0" from="NB_in" to="NB_out" depart="2"/>'
        '<flow id="f" route="eb_through" begin="4" end="10" number="3"/>')))
    rollout = inttrajsim.simulate(driver="sumo", scale="ci", routes=routes,
                                  out=tmp_path / "run", progress=False)
    assert set(rollout.frame["vehicle_id"].unique()) == {"v0", "t0", "f.0", "f.1", "f.2"}
    assert rollout.meta["scenario"]["demand"]["tool"] == "route file"
    table = inttrajsim.evaluate(rollout)
    assert int(table.set_index("Trajectory Cluster").loc["Total", "Total Count"]) == 5
