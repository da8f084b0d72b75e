"""Open-loop metrics (`inttrajsim evaluate-open-loop`, run by :func:`.pipeline.evaluate_open_loop`):
ADE/FDE, minADE_25/minFDE_25 and NLL.

Every exemplar of a recording (2 s of history, 2 s of ground-truth future) is predicted once
by each model and by constant velocity. The paper argues these numbers are not enough; they
are reported beside the closed-loop metrics. Definitions, per exemplar then averaged:

* ADE / FDE: mean / final (t + 2 s) distance (m) between the most likely mode's mean and the
  ground truth;
* minADE_25 / minFDE_25: the same, minimised over the 25 modes' means (each independently);
* NLL: -log p(y|x) (nats) of the whole 20-step future under the 25-component mixture,
  positions in metres. Constant velocity is a point prediction: its min* equal its ADE/FDE
  (one hypothesis) and it has no NLL.

The same :func:`open_loop_metrics` validates every training epoch.

:func:`logged_contact` asks another open-loop question, for issue 26: does a future (the
logged one, or a model's most likely mode) drive the vehicle's footprint into the footprint of
a neighbour or foe along that vehicle's own logged future (:func:`contact_depth`)?
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .dataset import partner_futures
from .features import FUTURE_STEPS, HEADING_MIN_STEP, Features
from .fileio import atomic_write
from .footprints import axis_overlaps
from .models import Batch, TrajectoryModel, rotate, route_rotation, to_route_frame
from .constants import STEP_LENGTH, VEHICLE_LENGTH, VEHICLE_WIDTH
from .registry import DRIVERS

#: Exemplars per forward pass when all 25 modes are decoded (25 x this many sequences).
EVAL_BATCH = 1024
#: Name of the constant-velocity baseline in the table: its driver's name in the registry.
CONSTANT_VELOCITY = DRIVERS["constant-velocity"].name
#: Columns of the open-loop table, in order.
COLUMNS = ("predictor", "exemplars", "ade", "fde", "min_ade_25", "min_fde_25", "nll",
           "checkpoint", "data_sha256")
_TENSOR_KEYS = (*Features.names(), "future")
#: Footprints closer than this (m, along the separating axis) count as contact of a future
#: with a partner's logged one: a margin for the loop's own errors.
CONTACT_MARGIN_M = 0.3
#: A history speed (m/s) below which the actor's current heading is its route's direction.
_HEADING_SPEED = 0.5


def exemplar_tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The model inputs and targets of an :class:`.dataset.ExemplarSet` as CPU tensors."""
    return {k: torch.from_numpy(np.asarray(arrays[k])) for k in _TENSOR_KEYS}


def gather(tensors: dict[str, torch.Tensor], index: np.ndarray, device: torch.device) -> Batch:
    """The batch of exemplars ``index`` on ``device``."""
    idx = torch.as_tensor(index)
    return {k: v[idx].to(device, non_blocking=True) for k, v in tensors.items()}


def open_loop_metrics(model: TrajectoryModel, tensors: dict[str, torch.Tensor],
                      index: np.ndarray, device: torch.device, batch_size: int = EVAL_BATCH,
                      progress: bool = False) -> dict[str, float]:
    """Mean ADE, FDE, minADE, minFDE (m) and NLL (nats) of ``model`` on exemplars ``index``."""
    sums = dict.fromkeys(("ade", "fde", "min_ade_25", "min_fde_25", "nll"), 0.0)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for lo in tqdm(range(0, len(index), batch_size), desc="open-loop", unit="batch",
                       disable=not progress):
            batch = gather(tensors, index[lo:lo + batch_size], device)
            y = batch["future"]
            mix = model.mixture(batch)
            err = torch.linalg.vector_norm(mix.most_likely() - y, dim=-1)
            every = torch.linalg.vector_norm(mix.world_mean - y.unsqueeze(1), dim=-1)  # (B, K, T)
            sums["ade"] += float(err.mean(-1).sum())
            sums["fde"] += float(err[:, -1].sum())
            sums["min_ade_25"] += float(every.mean(-1).min(-1).values.sum())
            sums["min_fde_25"] += float(every[..., -1].min(-1).values.sum())
            sums["nll"] += float(-mix.log_prob(y).sum())
    model.train(was_training)
    return {k: v / max(len(index), 1) for k, v in sums.items()}


def constant_velocity_metrics(tensors: dict[str, torch.Tensor], index: np.ndarray
                              ) -> dict[str, float]:
    """ADE and FDE of going on at the last causal velocity (min* = the same; no NLL)."""
    idx = torch.as_tensor(index)
    velocity = tensors["history"][idx, -1, 2:4].double()
    y = tensors["future"][idx].double()
    k = torch.arange(1, FUTURE_STEPS + 1, dtype=torch.float64)
    pred = velocity[:, None, :] * (k[None, :, None] * STEP_LENGTH)
    err = torch.linalg.vector_norm(pred - y, dim=-1)
    ade, fde = float(err.mean(-1).mean()), float(err[:, -1].mean())
    return {"ade": ade, "fde": fde, "min_ade_25": ade, "min_fde_25": fde, "nll": float("nan")}


def write_table(rows: list[dict], path: Path) -> Path:
    """Write the open-loop table atomically (temporary file, then rename)."""
    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            writer.writeheader()
            for row in rows:
                writer.writerow({k: (f"{v:.4f}" if isinstance(v, float) and np.isfinite(v) else
                                     "" if isinstance(v, float) else v) for k, v in row.items()})

    return atomic_write(path, write)


def mean_headings(mean: torch.Tensor, last_velocity: torch.Tensor) -> torch.Tensor:
    """Unit headings (B, T, 2) along a future ``mean`` (B, T, 2, route frame): each step's
    direction where longer than :data:`.features.HEADING_MIN_STEP`, else the last one,
    starting from the direction of ``last_velocity`` (B, 2) or, slower than 0.5 m/s, the
    route's (x)."""
    speed = torch.linalg.vector_norm(last_velocity, dim=-1, keepdim=True)
    heading = torch.where(speed > _HEADING_SPEED, last_velocity / speed.clamp(min=1e-6),
                          last_velocity.new_tensor([1.0, 0.0]))
    previous, out = torch.zeros_like(mean[:, 0]), []
    for t in range(mean.shape[1]):
        step = mean[:, t] - previous
        length = torch.linalg.vector_norm(step, dim=-1, keepdim=True)
        heading = torch.where(length > HEADING_MIN_STEP, step / length.clamp(min=1e-6), heading)
        out.append(heading)
        previous = mean[:, t]
    return torch.stack(out, 1)


def contact_depth(framed: Batch, mean: torch.Tensor, margin: float = CONTACT_MARGIN_M
                  ) -> torch.Tensor:
    """Per row (B,): over the steps of the future ``mean`` (B, T, 2, route frame), the mean of
    the summed penetration depths plus ``margin`` (where positive) of the actor's footprint (a
    :data:`.constants.VEHICLE_LENGTH` x :data:`.constants.VEHICLE_WIDTH` box behind its front
    bumper, along :func:`mean_headings`) into each known partner's footprint along its logged
    future (``partner_future``, ``partner_heading``, ``partner_known``: route frame)."""
    half_length, half_width = VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2
    heading = mean_headings(mean, framed["history"][:, -1, 2:4]).unsqueeze(1)  # (B, 1, T, 2)
    other = framed["partner_heading"]  # (B, 4, T, 2)
    d = ((framed["partner_future"] - half_length * other)
         - (mean.unsqueeze(1) - half_length * heading))
    depth = torch.stack(axis_overlaps(d, heading, other, half_length, half_width)).amin(0)
    paid = F.relu(depth + margin) * framed["partner_known"].unsqueeze(-1)
    return paid.sum(1).mean(-1)


def logged_contact(arrays: dict[str, np.ndarray], model: TrajectoryModel | None = None,
                   index: np.ndarray | None = None, margin: float = CONTACT_MARGIN_M,
                   partners: dict[str, np.ndarray] | None = None, batch_size: int = EVAL_BATCH
                   ) -> np.ndarray:
    """:func:`contact_depth` (len(index),) of the exemplars ``index`` (default: all) of an
    ExemplarSet's ``arrays``: of each one's logged future (``model`` None) or of ``model``'s
    most likely mode, against its partners' logged futures (``partners``: those of
    :func:`.dataset.partner_futures`, computed if not given)."""
    partners = partner_futures(arrays) if partners is None else partners
    tensors = {**exemplar_tensors(arrays),
               **{k: torch.from_numpy(v) for k, v in partners.items()}}
    index = np.arange(len(arrays["step"])) if index is None else np.asarray(index)
    if model is not None:
        model.eval()
    out = []
    with torch.no_grad():
        for lo in range(0, len(index), batch_size):
            batch = gather(tensors, index[lo:lo + batch_size], torch.device("cpu"))
            rotation = route_rotation(batch)
            framed = to_route_frame(batch, rotation)
            future = (framed["future"] if model is None
                      else rotate(model.most_likely(batch), rotation))
            out.append(contact_depth(framed, future, margin).numpy())
    return np.concatenate(out) if out else np.empty(0)
