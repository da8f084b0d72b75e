"""Recipes as data: the shipped recipe files, malformed ones refused, and `train --recipe` at
ci scale running every stage, recording its recipe, inheriting options and resuming."""

from __future__ import annotations

import hashlib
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


@pytest.mark.parametrize("text, message", [
    ("stages = [", "malformed"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n[recordings.train]\n'
     '[[stages]]\nname = "a"\ndata = ["train"]\noptions = { perturbb = 0.3 }\n',
     "no training option perturbb"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n[recordings.train]\n'
     '[[stages]]\nname = "a"\ndata = ["train"]\nparent = "b"\n', "from scratch"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 5\n[recordings.train]\n'
     '[[stages]]\nname = "a"\ndata = ["stops"]\n', "not among its recordings"),
    ('description = "x"\nmodels = ["inttrajsim"]\nreplan_steps = 50\n[recordings.train]\n'
     '[[stages]]\nname = "a"\ndata = ["train"]\n', "replan_steps 50"),
])
def test_a_malformed_recipe_file_is_one_clear_error(tmp_path, monkeypatch, text, message):
    monkeypatch.setattr(recipes, "RECIPE_DIR", tmp_path)
    (tmp_path / "mine.toml").write_text(text)
    with pytest.raises(InputError, match=message):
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
    assert main(argv) == 0  # finished: both stages kept
    assert capsys.readouterr().out.count("already trained, kept") == 2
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
