"""History perturbation of training exemplars: learning to recover from one's own errors.

In the loop a learned driver's history is its own output, which drifts off SUMO's lanes and, for
a standing car, creeps a few centimetres a step. Trained on SUMO's exact histories
only, the models never saw either and extrapolate the drift. After ChauffeurNet (Bansal et
al., arXiv 1812.03079) and DART (Laskey et al., arXiv 1703.09327), a share of every batch is
perturbed, each exemplar by one of two perturbations, both described in the actor's route frame
(:func:`.models.route_rotation`: x along its route, y to its left):

* **lateral drift**: over its 2 s history the actor drifted, linearly, to a lateral offset d
  (uniform in +-:data:`LATERAL_OFFSET_M`) from where SUMO had it; everything seen relative to
  it (neighbours, lane vectors, stop line) moves by -d, its absolute position by +d, its
  history velocities by the drift's; the target returns linearly to SUMO's future over the 2 s
  horizon (d/2 per second), so the model learns to steer back onto the lane;
* **creep**: an actor that stands (history speed below :data:`STANDING_SPEED`) is given a
  history of creeping along its route at a speed uniform in +-:data:`CREEP_SPEED` ending at its
  true current position; the target is SUMO's future unchanged, so the model learns that a
  creeping history does not mean "go on creeping" (the backward launches at green).

Only the inputs and targets of the exemplar change; the data and the feature builder do not.
"""

from __future__ import annotations

import torch

from .features import HISTORY_STEPS
from .models import Batch, rotate, route_rotation
from .constants import STEP_LENGTH

#: Largest lateral offset (m) of the drift: a third of a 3.2 m lane, the size of the loop's
#: lateral errors before a vehicle is lost.
LATERAL_OFFSET_M = 1.0
#: Largest creep speed (m/s): ten times the creep bias of a standing car in the loop.
CREEP_SPEED = 0.4
#: A history whose last second is slower than this (m/s) is a standing vehicle.
STANDING_SPEED = 0.1


def perturb(batch: Batch, share: float, generator: torch.Generator) -> Batch:
    """``batch`` (world axes, with ``future``) with a random ``share`` of its exemplars
    perturbed (module docstring); the same generator state gives the same perturbation."""
    if share <= 0:
        return batch
    n = len(batch["history"])
    device = batch["history"].device
    draws = torch.rand((n, 3), generator=generator, device=device)
    chosen = draws[:, 0] < share
    speed = torch.linalg.vector_norm(batch["history"][:, HISTORY_STEPS // 2:, 2:4], dim=-1)
    standing = (speed.amax(-1) < STANDING_SPEED) & batch["history_mask"].all(-1)
    creep = chosen & standing
    drift = chosen & ~standing
    rotation = route_rotation(batch)
    out = dict(batch)
    dt = STEP_LENGTH
    k = torch.arange(HISTORY_STEPS, device=device, dtype=torch.float32)
    mask = batch["history_mask"].unsqueeze(-1).float()
    history = batch["history"].clone()

    # Creep: positions (k - 19) dt u along the route, constant velocity u, no acceleration.
    u = (2 * draws[:, 1] - 1) * CREEP_SPEED * creep
    along = rotate(torch.stack([u, torch.zeros_like(u)], -1).unsqueeze(1), rotation, True)[:, 0]
    history[..., 0:2] += (k - (HISTORY_STEPS - 1))[None, :, None] * dt * along[:, None] * mask
    history[..., 2:4] += along[:, None] * mask
    # Lateral drift: from 0 at the oldest step to d now; relative to now that is -(1 - w) d.
    d_lat = (2 * draws[:, 2] - 1) * LATERAL_OFFSET_M * drift
    d = rotate(torch.stack([torch.zeros_like(d_lat), d_lat], -1).unsqueeze(1), rotation,
               True)[:, 0]
    w = k / (HISTORY_STEPS - 1)
    drift_velocity = d / ((HISTORY_STEPS - 1) * dt)
    history[..., 0:2] -= (1 - w)[None, :, None] * d[:, None] * mask
    history[..., 2:4] += drift_velocity[:, None] * mask
    out["history"] = history

    neighbours = batch["neighbours"].clone()
    step_mask = batch["neighbour_step_mask"].unsqueeze(-1).float()
    neighbours[..., 0:2] -= d[:, None, None] * step_mask
    neighbours[..., 2:4] -= (drift_velocity + along)[:, None, None] * step_mask
    out["neighbours"] = neighbours
    lanes = batch["lanes"].clone()
    lanes[..., 0:2] -= d[:, None, None] * batch["lane_mask"][..., None, None].float()
    out["lanes"] = lanes
    signal = batch["signal"].clone()
    known = batch["signal_mask"].unsqueeze(-1).float()
    signal[:, 0:2] -= d * known
    signal[:, 2:4] -= d * known
    out["signal"] = signal
    position = batch["position"].clone()
    position[:, 0:2] += d
    out["position"] = position
    horizon = batch["future"].shape[1]
    back = torch.arange(1, horizon + 1, device=device, dtype=torch.float32) / horizon
    out["future"] = batch["future"] - d[:, None] * back[None, :, None]
    return out
