"""Training recipes as data: the registry of named recipes (``recipes/NAME.toml``), the
configurations of their stages, fine-tuning and resuming.

A recipe lists the recordings it trains on (how to generate each at any scale), its stages in
order (data, options of :mod:`.options`, epochs per scale, parent stage) and how its
checkpoints are driven (plan steps, rules). A stage with a parent starts from the parent's best
checkpoint and inherits every option it does not set (:func:`fine_tune_config`). Each
checkpoint records its recipe, stage and parent's hash (:meth:`Recipe.record`), and the loop
drives it as recorded. :data:`RECOMMENDED` is the recipe that every default uses.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from . import options
from .checkpoint import TrainConfig, default_config, read_checkpoint
from .errors import InputError
from .scales import DEFAULT_SEED, get_scale

RECIPE_DIR = Path(__file__).resolve().parent / "recipes"
#: The recommended recipe: the default driver's checkpoints (docs/recipes.md says why).
RECOMMENDED = "rest"
#: The recipe of the paper as specified (the tables' as-specified rows).
AS_SPECIFIED = "as_specified"


@dataclass(frozen=True)
class RecordingSpec:
    """A training recording of a recipe: ``generate --seed (DEFAULT_SEED + seed_offset)
    --duration (duration_share x the scale's training horizon) [--random-stops SHARE]``."""

    name: str
    seed_offset: int = 0
    duration_share: float = 1.0
    random_stops: float | None = None

    def duration(self, scale: str) -> float:
        return self.duration_share * get_scale(scale).train_duration

    def seed(self) -> int:
        return DEFAULT_SEED + self.seed_offset


@dataclass(frozen=True)
class Stage:
    """One training run of a recipe; ``epochs`` per scale (absent: the scale's default)."""

    name: str
    data: tuple[str, ...]
    options: dict[str, Any]
    epochs: dict[str, int]
    parent: str | None = None

    def epochs_at(self, scale: str) -> int | None:
        return self.epochs.get(scale)


@dataclass(frozen=True)
class Recipe:
    name: str
    description: str
    models: tuple[str, ...]
    replan_steps: int
    rules: tuple[str, ...]
    recordings: dict[str, RecordingSpec]
    stages: tuple[Stage, ...]
    #: The recipe this one goes on from (``extends``): its recordings are this one's too, and a
    #: stage here may name one of its stages as parent (that recipe's checkpoint of it).
    extends: str | None = None

    def stage(self, name: str) -> Stage:
        return next(s for s in self.stages if s.name == name)

    def stage_folders(self, model: str, out: Path) -> dict[str, Path]:
        """Where each stage's checkpoints live under a run's ``out``: the last stage in
        ``out/MODEL``, the others in ``out/MODEL/stages/STAGE``."""
        folders = {s.name: out / model / "stages" / s.name for s in self.stages[:-1]}
        folders[self.stages[-1].name] = out / model
        return folders

    def record(self, stage: str, parent_sha256: str | None) -> dict:
        """What a checkpoint of ``stage`` records of its recipe (:func:`.checkpoint.
        save_checkpoint`): the loop reads ``replan_steps`` and ``rules`` from it."""
        return {"name": self.name, "stage": stage, "parent_sha256": parent_sha256,
                "replan_steps": self.replan_steps, "rules": list(self.rules)}


def _parse(path: Path) -> Recipe:
    """A recipe file, checked as a whole (ValueError naming the file and the problem)."""
    raw = tomllib.loads(path.read_text())
    where = f"recipe {path}"
    extends = raw.get("extends")
    inherited: dict[str, RecordingSpec] = {}
    base_stages: set[str] = set()
    if extends is not None:
        if extends not in recipe_names() or extends == path.stem:
            raise ValueError(f"{where}: extends {extends!r}, which is no other recipe (use one "
                             f"of {', '.join(n for n in recipe_names() if n != path.stem)})")
        base = _parse(RECIPE_DIR / f"{extends}.toml")
        if base.extends is not None:
            raise ValueError(f"{where}: extends {extends}, which extends {base.extends}: one "
                             f"level only")
        inherited, base_stages = dict(base.recordings), {st.name for st in base.stages}
    recordings = {**inherited, **{name: RecordingSpec(name, **spec)
                                  for name, spec in raw.get("recordings", {}).items()}}
    stages, seen = [], set()
    for entry in raw["stages"]:
        stage = Stage(entry["name"], tuple(entry["data"]), dict(entry.get("options", {})),
                      dict(entry.get("epochs", {})), entry.get("parent"))
        options.check_names(stage.options, f"{where}, stage {stage.name}")
        if "epochs" in stage.options or "seed" in stage.options:
            raise ValueError(f"{where}, stage {stage.name}: epochs and seed are no stage options")
        unknown = sorted(set(stage.data) - set(recordings))
        if unknown or not stage.data:
            raise ValueError(f"{where}, stage {stage.name}: data {unknown or '[]'} not among "
                             f"its recordings {sorted(recordings)}")
        if stage.parent is not None and stage.parent not in seen | base_stages:
            raise ValueError(f"{where}, stage {stage.name}: parent {stage.parent!r} is no "
                             f"earlier stage{f' nor one of {extends}' if extends else ''}")
        if stage.name in seen or stage.name in base_stages:
            raise ValueError(f"{where}: stage {stage.name} twice")
        seen.add(stage.name)
        stages.append(stage)
    if not stages:  # the first stage has no earlier one to start from: it trains from scratch
        raise ValueError(f"{where}: no [[stages]]")
    recipe = Recipe(path.stem, raw["description"], tuple(raw["models"]), int(raw["replan_steps"]),
                    tuple(raw.get("rules", ())), recordings, tuple(stages), extends)
    if extends is not None and not set(recipe.models) <= set(base.models):
        raise ValueError(f"{where}: models {list(recipe.models)}, but {extends} trains only "
                         f"{list(base.models)}")
    if not 1 <= recipe.replan_steps <= 20:  # the rules are checked where a driver is made
        raise ValueError(f"{where}: replan_steps {recipe.replan_steps} outside 1-20")
    return recipe


def checkpoint_dir(recipe: str, scale: str = "paper", seed: int = 0,
                   root: str | Path = ".") -> Path:
    """Where a recipe run's checkpoints live: ``results/SCALE/checkpoints/RECIPE[_seedN]/``,
    one folder per model (its last stage; earlier stages under ``MODEL/stages/STAGE``)."""
    return Path(root) / "results" / scale / "checkpoints" / (
        recipe if seed == 0 else f"{recipe}_seed{seed}")


def recipe_names() -> list[str]:
    return sorted(p.stem for p in RECIPE_DIR.glob("*.toml"))


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name``; :class:`InputError` naming the recipes otherwise."""
    path = RECIPE_DIR / f"{name}.toml"
    if name not in recipe_names():
        raise InputError(f"no recipe {name!r}: use one of {', '.join(recipe_names())}")
    try:
        return _parse(path)
    except (ValueError, KeyError, TypeError) as exc:  # tomllib's errors are ValueErrors
        raise InputError(f"recipe {path} is malformed ({type(exc).__name__}: {exc}): fix the "
                         f"file (docs/recipes.md shows the format)") from None


def checked(config: TrainConfig | None = None, **fields: Any) -> TrainConfig:
    """A TrainConfig from ``fields`` (or ``config`` with them replaced), its problems as one
    :class:`InputError` (:func:`.options.problems`)."""
    try:
        return replace(config, **fields) if config is not None else TrainConfig(**fields)
    except ValueError as exc:
        raise InputError(str(exc)) from None


def _with(config: TrainConfig, values: dict[str, Any]) -> TrainConfig:
    """``config`` with the options ``values`` (by option name) set."""
    model, top = {}, {}
    for name, value in values.items():
        holder, _, key = options.BY_NAME[name].field.rpartition(".")
        (model if holder else top)[key] = value
    try:
        model_config = replace(config.model, **model)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    return checked(config, model=model_config, **top)


def new_config(model: str, scale: str, values: dict[str, Any]) -> TrainConfig:
    """A run from scratch: the scale's defaults with the options ``values`` set."""
    _check_values(values)
    base = default_config(model, scale, seed=values.get("seed", 0))
    return _with(base, values)


def fine_tune_config(checkpoint: str | Path, model: str, values: dict[str, Any]) -> TrainConfig:
    """A run that goes on from the weights of ``checkpoint`` (not its optimizer) for
    ``values["epochs"]`` epochs with every option of its run that ``values`` does not set; the
    learning rate goes on from where its decay left it and beta stays at its maximum (the
    annealing is over). Options fixed by the architecture must keep their value; the foe and
    approach branches may be added (initialised to change nothing). The seed is 0 unless
    ``values`` sets it (a recipe stage sets the run's)."""
    _check_values(values)
    if "epochs" not in values:
        raise InputError("fine-tuning needs --epochs: how many epochs to go on for")
    parent = TrainConfig.from_dict(read_checkpoint(checkpoint, model)["config"])
    for name, value in values.items():
        option = options.BY_NAME[name]
        before = options.get(parent, option)
        if option.fine_tune == "fixed" and value != before:
            raise InputError(f"{option.flag} {value}: {checkpoint} was trained with "
                             f"{before!r}, which fine-tuning cannot change")
        if option.fine_tune == "add" and before and not value:
            raise InputError(f"{option.flag}: {checkpoint} has it; fine-tuning cannot remove it")
    config = _with(parent, {"seed": 0, **values})
    return checked(config, anneal_epochs=0.0,
                   learning_rate=parent.learning_rate * parent.lr_decay**parent.epochs,
                   init_sha256=hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest())


def resume_config(checkpoint: str | Path, model: str, values: dict[str, Any]) -> TrainConfig:
    """The configuration of the run in ``checkpoint``; ``values`` may raise its epochs and
    must otherwise repeat its options (a changed option is refused, not ignored)."""
    _check_values(values)
    ckpt = read_checkpoint(checkpoint, model)
    config = TrainConfig.from_dict(ckpt["config"])
    changed = [options.BY_NAME[n].flag for n, v in values.items()
               if n != "epochs" and options.get(config, options.BY_NAME[n]) != v]
    if changed:
        raise InputError(f"{', '.join(changed)}: {checkpoint} was trained with other values, "
                         f"and a resumed run keeps its own; start a new run or fine-tune")
    if "epochs" in values and values["epochs"] <= ckpt["epoch"]:
        raise InputError(f"--epochs {values['epochs']}: {checkpoint} has trained "
                         f"{ckpt['epoch']} epochs already; pass more to go on with it")
    return replace(config, epochs=values.get("epochs", config.epochs))


def _check_values(values: dict[str, Any]) -> None:
    for name, value in values.items():
        problem = options.BY_NAME[name].check(value)
        if problem:
            raise InputError(problem)


def stage_values(recipe: Recipe, stage: Stage, scale: str, seed: int) -> dict[str, Any]:
    """The options a stage sets at ``scale``: its own, its epochs and the run's seed."""
    epochs = stage.epochs_at(scale)
    return {**stage.options, "seed": seed, **({"epochs": epochs} if epochs else {})}
