"""Run scales (docs/DESIGN.md section 10): `ci` for minutes on 2 cores, `paper` for the paper's sizes."""

from __future__ import annotations

from dataclasses import dataclass, field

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
    """Sizes of one scale. Durations are the demand horizons in simulated seconds;
    ``training``: the defaults of a training run (:class:`.checkpoint.TrainConfig` fields; the
    CLI's --epochs and --seed override them); ``open_loop_exemplars``: how many evaluation
    exemplars (evenly spaced) the notebooks' open-loop evaluation takes (None: all)."""

    name: str
    train_duration: float
    eval_duration: float
    description: str
    training: dict = field(default_factory=dict)
    open_loop_exemplars: int | None = None


#: ``ci`` training: 5,000 random exemplars an epoch (of about 36,000; 1,000 validate), enough
#: to exercise every stage of every recipe; its models are not meant to drive well. ``paper``
#: training: the 6 h recording with the last 10 % of its time held out (an evenly
#: spaced 10,000 of its exemplars validate each epoch). An epoch presents a fresh random 700,000
#: training exemplars (consecutive steps of one vehicle are nearly identical, so a subsample
#: loses little and gives more frequent validation and checkpoints). Its speed on 2 cores is in
#: docs/models.md.
SCALES: dict[str, Scale] = {
    "ci": Scale("ci", 600.0, 300.0, "plumbing only: minutes on 2 cores, numbers not meaningful",
                dict(epochs=2, batch_size=256, exemplars_per_epoch=5_000, learning_rate=1e-3,
                     lr_decay=0.9, grad_clip=5.0, beta_max=1.0, anneal_epochs=1.0,
                     val_fraction=0.1, val_exemplars=1_000), open_loop_exemplars=2_000),
    "paper": Scale("paper", 21600.0, 4000.0, "the paper's sizes: 6 h training, 4000 s evaluation",
                   dict(epochs=10, batch_size=512, exemplars_per_epoch=700_000,
                        learning_rate=1e-3, lr_decay=0.85, grad_clip=5.0, beta_max=1.0,
                        anneal_epochs=2.0, val_fraction=0.1, val_exemplars=10_000)),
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
