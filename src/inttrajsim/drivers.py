"""The drivers by name: what `inttrajsim simulate --driver`, the notebooks and the benchmarks
build a driver with. It sits above the Driver protocol and the drivers without parameters
(:mod:`.driver_base`) and the learned driver (:mod:`.model_driver`).
"""

from __future__ import annotations

from .driver_base import ConstantVelocityDriver, Driver, SumoDriver
from .errors import InputError
from .intersection_map import IntersectionMap
from .model_driver import ModelDriver
from .registry import LEARNED_DRIVERS


def make_driver(name: str, checkpoint: str | None = None, sample: bool = False,
                seed: int = 0, imap: IntersectionMap | None = None,
                rules: tuple[str, ...] = (), replan_steps: int = 1) -> Driver:
    """The driver called ``name``, its checkpoint loaded and checked before SUMO starts;
    ``replan_steps``: steps a learned driver drives of each plan (:class:`.ModelDriver`);
    :class:`InputError` for an unknown name, a missing or mismatched checkpoint, a checkpoint,
    rules (:data:`.model_driver.RULES`) or replanning given to a driver that takes none."""
    simple = {"sumo": SumoDriver, "constant-velocity": ConstantVelocityDriver}
    if name in simple:
        if checkpoint:
            raise InputError(f"driver {name} takes no --checkpoint: drop it, or use driver "
                             f"inttrajsim or earlier")
        if rules:
            raise InputError(f"driver {name} takes no --rule: rules apply to the learned "
                             f"drivers inttrajsim and earlier")
        if replan_steps != 1:
            raise InputError(f"driver {name} makes no plan: --replan-steps is for the learned "
                             f"drivers inttrajsim and earlier")
        return simple[name]()
    if name in LEARNED_DRIVERS:
        if not checkpoint:
            raise InputError(f"driver {name} needs --checkpoint: the best.pt written by "
                             f"`inttrajsim train --model {name}`")
        return ModelDriver(checkpoint, imap or IntersectionMap(), name, sample=sample, seed=seed,
                           rules=tuple(rules), replan_steps=replan_steps)
    raise InputError(f"unknown driver {name!r}: use one of "
                     f"{', '.join([*simple, *LEARNED_DRIVERS])}")
