"""The drivers by name: what `inttrajsim simulate --driver`, the notebooks and the benchmarks
build a driver with. It sits above the Driver protocol and the drivers without parameters
(:mod:`.driver_base`) and the learned driver (:mod:`.model_driver`).
"""

from __future__ import annotations

from pathlib import Path

from .driver_base import ConstantVelocityDriver, Driver, SumoDriver
from .errors import InputError
from .intersection_map import IntersectionMap
from .model_driver import ModelDriver
from .registry import LEARNED_DRIVERS


def make_driver(name: str, checkpoint: str | None = None, sample: bool = False,
                seed: int = 0, imap: IntersectionMap | None = None,
                rules: tuple[str, ...] | None = None, replan_steps: int | None = None) -> Driver:
    """The driver called ``name``, its checkpoint loaded and checked before SUMO starts.

    A learned driver without ``checkpoint`` drives the recommended recipe's
    (:func:`recommended_checkpoint`); ``replan_steps`` (steps it drives of each plan) and
    ``rules`` default to what its checkpoint records (:class:`.ModelDriver`).
    :class:`InputError` for an unknown name, a missing or mismatched checkpoint, a checkpoint,
    rules (:data:`.model_driver.RULES`), sampling or replanning given to a driver that takes
    none."""
    simple = {"sumo": SumoDriver, "constant-velocity": ConstantVelocityDriver}
    if name in simple:
        if checkpoint:
            raise InputError(f"driver {name} takes no --checkpoint: drop it, or use driver "
                             f"inttrajsim or earlier")
        if rules:
            raise InputError(f"driver {name} takes no --rule: rules apply to the learned "
                             f"drivers inttrajsim and earlier")
        if sample:
            raise InputError(f"driver {name} does not sample: --sample is for the learned "
                             f"drivers inttrajsim and earlier")
        if replan_steps not in (None, 1):
            raise InputError(f"driver {name} makes no plan: --replan-steps is for the learned "
                             f"drivers inttrajsim and earlier")
        return simple[name]()
    if name in LEARNED_DRIVERS:
        checkpoint = checkpoint or str(recommended_checkpoint(name))
        return ModelDriver(checkpoint, imap or IntersectionMap(), name, sample=sample, seed=seed,
                           rules=None if rules is None else tuple(rules),
                           replan_steps=replan_steps)
    raise InputError(f"unknown driver {name!r}: use one of "
                     f"{', '.join([*simple, *LEARNED_DRIVERS])}")


def recommended_checkpoint(model: str) -> Path:
    """The recommended recipe's committed checkpoint of ``model`` (``results/paper/
    checkpoints/RECIPE/MODEL/best.pt`` in the checkout); :class:`InputError` if absent."""
    from .recipe import RECOMMENDED, checkpoint_dir

    path = checkpoint_dir(RECOMMENDED, root=Path(__file__).resolve().parents[2]) / model / "best.pt"
    if not path.is_file():
        raise InputError(f"no recommended checkpoint at {path}: pass --checkpoint, or train it "
                         f"with `inttrajsim train --recipe {RECOMMENDED} --model {model} --out "
                         f"{path.parent.parent}`")
    return path
