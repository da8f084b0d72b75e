"""The training options: the one definition behind `inttrajsim train`'s flags, the recipe files'
stage options (:mod:`.recipe`), their checks, what a fine-tuning stage inherits, and the fields
of :class:`.checkpoint.TrainConfig` that a checkpoint stores.

Each :class:`Option` names its TrainConfig field (``model.X``: a :class:`.models.ModelConfig`
field), its type and range, its help and what a fine-tuning stage may do with it
(:attr:`Option.fine_tune`). :func:`problems` checks a whole configuration, the rules between
options included, so a checkpoint's config is checked by the same code as the command line.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from .models import FRAMES
from .scales import MAX_SEED

#: Most epochs of one stage, and most exemplars an epoch draws: sane bounds, far above any run.
MAX_EPOCHS = 1000
MAX_EXEMPLARS_PER_EPOCH = 100_000_000
MAX_WEIGHT = 100.0
MAX_REPEATS = 100


@dataclass(frozen=True)
class Option:
    """One training option. ``name``: the flag (``--name`` with ``-`` for ``_``) and the key in a
    recipe stage's ``options``; ``field``: where :class:`.checkpoint.TrainConfig` keeps it.
    ``fine_tune``: ``"set"`` (a stage may set it; otherwise it keeps its parent's value),
    ``"fixed"`` (the architecture: a stage that differs is refused) or ``"add"`` (a switch a
    stage may turn on, never off). ``none_ok``: None is a value (its help says what it means).
    """

    name: str
    field: str
    kind: type
    help: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    fine_tune: str = "set"
    none_ok: bool = False

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def check(self, value: Any) -> str | None:
        """What is wrong with ``value``, or None."""
        if value is None and self.none_ok:
            return None
        if self.kind is bool:
            return (None if isinstance(value, bool) else
                    f"{self.flag} {value!r} is not true or false")
        if self.choices is not None:
            return (None if value in self.choices else
                    f"{self.flag} {value!r}: use one of {', '.join(self.choices)}")
        numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not numeric or (self.kind is int and value != int(value)) or value != value:
            kind = "an integer" if self.kind is int else "a number"
            return f"{self.flag} {value!r} is not {kind}"
        if not self.low <= value <= self.high:
            shown = (lambda x: f"{int(x)}") if self.kind is int else (lambda x: f"{x:g}")
            return (f"{self.flag} {value} is out of range: pass a value from {shown(self.low)} "
                    f"to {shown(self.high)}")
        return None


_WEIGHT = dict(kind=float, low=0.0, high=MAX_WEIGHT)
OPTIONS: tuple[Option, ...] = (
    Option("frame", "model.frame", str, "world (the paper's) or route: inputs and outputs in "
           "each vehicle's route frame (x along its route)", choices=FRAMES, fine_tune="fixed"),
    Option("foes", "model.foes", bool, "the model also reads the two nearest vehicles on "
           "crossing or merging links (a fine-tuning stage may add the branch)", fine_tune="add"),
    Option("approach", "model.approach", bool, "the model also reads the approaching stream "
           "a yielding vehicle faces, out to 200 m before the stop lines (a fine-tuning stage "
           "may add the branch; its recordings must keep the approaching vehicles)",
           fine_tune="add"),
    Option("epochs", "epochs", int, "epochs of this run or stage (default: the scale's)",
           low=1, high=MAX_EPOCHS),
    Option("seed", "seed", int, "weights, data order, latent noise", low=0, high=MAX_SEED),
    Option("exemplars_per_epoch", "exemplars_per_epoch", int, "random training exemplars per "
           "epoch (default: the scale's)", low=1, high=MAX_EXEMPLARS_PER_EPOCH, none_ok=True),
    Option("perturb", "perturb_share", float, "share of each batch whose history is perturbed "
           "(lateral drift, creep at rest; 0: the paper's)", low=0.0, high=1.0),
    Option("drop_forced_stops", "drop_forced_stops", bool, "leave out the exemplars whose "
           "future is a forced stop of a --random-stops recording"),
    Option("feasibility_weight", "feasibility_weight", help="weight of the kinematic penalty "
           "on the trained mode's mean: backward travel along the route (route frame)",
           **_WEIGHT),
    Option("braking_weight", "braking_weight", help="weight of its braking term, braking "
           "beyond SUMO's 4.5 m/s^2 (default: the feasibility weight)", none_ok=True, **_WEIGHT),
    Option("stop_line_weight", "stop_line_weight", help="weight of its stop-line term: end "
           "each 2 s able to stop by a line that red or yellow holds (route frame)", **_WEIGHT),
    Option("yield_weight", "yield_weight", help="weight of its yield term: end each 2 s able "
           "to stop where the logged future rests at a permissive green (route frame)",
           **_WEIGHT),
    Option("yield_everywhere", "yield_everywhere", bool, "the yield term wherever the logged "
           "future rests, not only at a permissive green"),
    Option("permissive_foe_repeats", "permissive_foe_repeats", int, "times as often as the "
           "others an exemplar at a permissive green that shows a foe is drawn (needs --foes)",
           low=1, high=MAX_REPEATS),
)
BY_NAME = {option.name: option for option in OPTIONS}


def get(config: Any, option: Option) -> Any:
    """The option's value in a :class:`.checkpoint.TrainConfig`."""
    holder, _, key = option.field.rpartition(".")
    return getattr(config.model if holder else config, key)


def problems(config: Any) -> list[str]:
    """Everything wrong with a :class:`.checkpoint.TrainConfig`: each option's range, then the
    rules between options."""
    found = [p for p in (o.check(get(config, o)) for o in OPTIONS) if p]
    if found:
        return found
    weights = ("feasibility_weight", "braking_weight", "stop_line_weight", "yield_weight")
    if any((get(config, BY_NAME[w]) or 0) > 0 for w in weights) and config.model.frame != "route":
        found.append(f"{', '.join('--' + w.replace('_', '-') for w in weights)} need the route "
                     f"frame: pass --frame route")
    if config.yield_everywhere and config.yield_weight == 0:
        found.append("--yield-everywhere widens the yield term: pass --yield-weight too")
    if config.permissive_foe_repeats > 1 and not config.model.foes:
        found.append("--permissive-foe-repeats repeats the exemplars that show foes to a model "
                     "that reads none: pass --foes too")
    return found


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per option; each defaults to None, so that :func:`given` knows what was set."""
    for option in OPTIONS:
        if option.kind is bool:
            parser.add_argument(option.flag, action="store_const", const=True, default=None,
                                help=option.help)
        else:
            parser.add_argument(option.flag, type=option.kind, default=None, help=option.help,
                                metavar=option.name.upper())


def given(args: argparse.Namespace) -> dict[str, Any]:
    """The options set on the command line, by name."""
    return {o.name: getattr(args, o.name) for o in OPTIONS if getattr(args, o.name) is not None}


def check_names(values: dict[str, Any], where: str) -> None:
    """ValueError for a key that is no option (a recipe file's typo)."""
    unknown = sorted(set(values) - set(BY_NAME))
    if unknown:
        raise ValueError(f"{where}: no training option {', '.join(unknown)} (options: "
                         f"{', '.join(BY_NAME)})")
