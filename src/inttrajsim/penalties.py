"""Training terms that encode traffic rules: the kinematic penalty on the trained mode's mean.

The likelihood alone barely notices what SUMO's futures never show and the loop punishes at
once, so a recipe may add, on the mean of the mode that the loss trains (route frame: x is
forward along the route, relative to the current position):

* backward travel along the route (:data:`BACKWARD_SCALE_M`);
* braking harder than SUMO's passenger car can (:data:`.constants.SUMO_DECEL`);
* overrunning a stop line that holds the actor (:func:`held_stop_line`): red or yellow shows,
  the line is ahead and the logged future stops before it. Where the mean's 2 s end, braking
  at the limit from its last speed must still stop the vehicle by the line (or no later than
  the logged future would), so braking earlier than SUMO's late, hard-braking driver pays;
* overrunning a yield point (:func:`held_yield_point`): where the logged future comes to rest
  (at a permissive green, or wherever it rests), the mean must end able to stop there.

:class:`RulePenalty` weighs the four terms; :meth:`.models.TrajectoryModel.loss` adds it to the
CVAE objective. The recipes that use it are in docs/recipes.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .constants import STEP_LENGTH, SUMO_DECEL
from .features import PERMISSIVE_CLASS, SIGNAL_CLASSES

Batch = dict[str, torch.Tensor]

#: 1 mm of backward travel in a step and 1 m/s^2 of braking beyond SUMO's limit in a step cost
#: 1 each, and so does each metre that a plan's stopping point lies beyond a held line or point.
BACKWARD_SCALE_M = 1e-3
EXCESS_DECEL_SCALE = 1.0
STOP_LINE_SCALE_M = 1.0
#: A logged future whose last step's forward speed is below this (m/s) ends at rest.
REST_SPEED = 0.3
#: Columns of :func:`kinematic_penalty`: backward travel, braking, stop-line and yield overruns.
PENALTY_TERMS = ("backward", "braking", "stop_line", "yield")


def stopping_point(future: torch.Tensor) -> torch.Tensor:
    """Per row: where (m along x) a future (B, T, 2, route frame) would come to rest if it
    braked at SUMO's limit from its last step's forward speed."""
    speed = F.relu(future[:, -1, 0] - future[:, -2, 0]) / STEP_LENGTH
    return future[:, -1, 0] + speed**2 / (2.0 * SUMO_DECEL)


def held_stop_line(framed: Batch) -> torch.Tensor:
    """Per row of a route-frame batch with its ``future``: how far (m along x) a plan may
    leave the actor able to stop, where its stop line holds it, else +inf. The limit is the
    line, or the logged future's own :func:`stopping_point` where that lies beyond."""
    signal = framed["signal"]
    line = (signal[:, 0] + signal[:, 2]) / 2
    red_or_yellow = (signal[:, 4 + SIGNAL_CLASSES.index("r")]
                     + signal[:, 4 + SIGNAL_CLASSES.index("y")])
    future = framed["future"]
    held = (red_or_yellow > 0) & (line > 0) & (future[..., 0].amax(-1) < line)
    limit = torch.maximum(line, stopping_point(future))
    return torch.where(held, limit, torch.full_like(line, math.inf))


def held_yield_point(framed: Batch, everywhere: bool = False) -> torch.Tensor:
    """Per row of a route-frame batch with its ``future``: where (m along x) a plan must leave
    the actor able to stop, where its link shows a permissive green (``everywhere``: whatever
    it shows) and the logged future ends at rest (forward speed below :data:`REST_SPEED`): that
    future's own :func:`stopping_point`, where SUMO's driver waits for a gap in the oncoming
    traffic, or behind a leader that stands; else +inf."""
    future = framed["future"]
    held = (future[:, -1, 0] - future[:, -2, 0]) / STEP_LENGTH < REST_SPEED
    if not everywhere:
        held = held & (framed["signal"][:, 4 + PERMISSIVE_CLASS] > 0)
    limit = stopping_point(future)
    return torch.where(held, limit, torch.full_like(limit, math.inf))


def kinematic_penalty(mean: torch.Tensor, last_velocity: torch.Tensor,
                      stop_line: torch.Tensor | None = None,
                      yield_point: torch.Tensor | None = None) -> torch.Tensor:
    """Per row (B, 4, :data:`PENALTY_TERMS`): the backward travel along x of the future ``mean``
    (B, T, 2, route frame) in units of :data:`BACKWARD_SCALE_M`, its braking beyond SUMO's
    limit in units of :data:`EXCESS_DECEL_SCALE`, each summed over the steps (the first step
    brakes from the speed of ``last_velocity``, B, 2, m/s), and how far its
    :func:`stopping_point` lies beyond ``stop_line`` and ``yield_point`` (each (B,), m along
    x; +inf: nothing holds the row; None: nothing does) in units of :data:`STOP_LINE_SCALE_M`."""
    steps = torch.diff(mean, dim=1, prepend=torch.zeros_like(mean[:, :1]))
    backward = F.relu(-steps[..., 0]).sum(-1) / BACKWARD_SCALE_M
    # A small epsilon keeps the speed's gradient finite for a standing vehicle.
    speed = torch.sqrt((steps**2).sum(-1) + 1e-12) / STEP_LENGTH
    before = torch.cat([torch.sqrt((last_velocity**2).sum(-1, keepdim=True) + 1e-12),
                        speed[:, :-1]], dim=1)
    excess = F.relu((before - speed) / STEP_LENGTH - SUMO_DECEL).sum(-1)
    stop = stopping_point(mean)
    overruns = [torch.zeros_like(backward) if held is None else
                F.relu(stop - held) / STOP_LINE_SCALE_M for held in (stop_line, yield_point)]
    return torch.stack([backward, excess / EXCESS_DECEL_SCALE, *overruns], dim=-1)


@dataclass(frozen=True)
class RulePenalty:
    """The weighted :func:`kinematic_penalty` of a training run (weights in the order of
    :data:`PENALTY_TERMS`; ``yield_everywhere``: the yield term wherever the logged future
    rests). Called with a route-frame batch and the trained mode's mean, it gives the batch
    mean of the weighted sum and the unweighted sum for the training log."""

    weights: tuple[float, float, float, float]
    yield_everywhere: bool = False

    def __post_init__(self) -> None:
        if len(self.weights) != len(PENALTY_TERMS):
            raise ValueError(f"{len(self.weights)} penalty weights: pass {len(PENALTY_TERMS)} "
                             f"({', '.join(PENALTY_TERMS)})")

    @property
    def active(self) -> bool:
        return any(w > 0 for w in self.weights)

    def __call__(self, framed: Batch, mean: torch.Tensor) -> tuple[torch.Tensor, float]:
        stop_line = held_stop_line(framed) if self.weights[2] > 0 else None
        yield_point = (held_yield_point(framed, self.yield_everywhere)
                       if self.weights[3] > 0 else None)
        terms = kinematic_penalty(mean, framed["history"][:, -1, 2:4], stop_line,
                                  yield_point).mean(0)
        weighted = (terms * torch.tensor(self.weights, device=terms.device)).sum()
        return weighted, float(terms.detach().sum())
