"""Run scales (docs/DESIGN.md section 10): `ci` for minutes on 2 cores, `paper` for the paper's sizes."""

from __future__ import annotations

from dataclasses import dataclass

from .errors import InputError

#: Seed of the training recording when the user gives none.
DEFAULT_SEED = 42
#: The evaluation recording uses ``seed + EVAL_SEED_OFFSET`` ("unseen traffic"); the large offset
#: keeps seed sweeps (1, 2, 3, ...) from evaluating one seed on another's training demand.
EVAL_SEED_OFFSET = 1000
#: Largest seed: SUMO's ``--seed`` is a 32-bit signed integer, and the evaluation demand adds
#: :data:`EVAL_SEED_OFFSET`.
MAX_SEED = 2**31 - 1 - EVAL_SEED_OFFSET


@dataclass(frozen=True)
class Scale:
    """Sizes of one scale. Durations are the demand horizons in simulated seconds."""

    name: str
    train_duration: float
    eval_duration: float
    description: str


SCALES: dict[str, Scale] = {
    "ci": Scale("ci", 600.0, 300.0, "plumbing only: minutes on 2 cores, numbers not meaningful"),
    "paper": Scale("paper", 21600.0, 4000.0, "the paper's sizes: 6 h training, 4000 s evaluation"),
}


def get_scale(name: str) -> Scale:
    """The scale called ``name``; an :class:`InputError` naming the valid ones otherwise."""
    try:
        return SCALES[name]
    except KeyError:
        raise InputError(
            f"unknown scale {name!r}: use one of {', '.join(sorted(SCALES))}"
        ) from None


def eval_seed(seed: int) -> int:
    """Seed of the evaluation demand that belongs to the training seed ``seed``."""
    return seed + EVAL_SEED_OFFSET
