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
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .features import FUTURE_STEPS, Features
from .fileio import atomic_write
from .models import Batch, TrajectoryModel
from .constants import STEP_LENGTH
from .registry import DRIVERS

#: Exemplars per forward pass when all 25 modes are decoded (25 x this many sequences).
EVAL_BATCH = 1024
#: Name of the constant-velocity baseline in the table: its driver's name in the registry.
CONSTANT_VELOCITY = DRIVERS["constant-velocity"].name
#: Columns of the open-loop table, in order.
COLUMNS = ("predictor", "exemplars", "ade", "fde", "min_ade_25", "min_fde_25", "nll",
           "checkpoint", "data_sha256")
_TENSOR_KEYS = (*Features.names(), "future")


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
