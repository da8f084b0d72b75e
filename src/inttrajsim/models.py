"""The two CVAE trajectory models (docs/DESIGN.md section 6, paper section IV).

Both share ONE latent, decoder and likelihood (:class:`LatentDecoder`) and differ only in how
they encode the scene into ``h_enc``:

* :class:`IntTrajSim` (the paper's model): LSTM history encoder, LSTM neighbour encoder (one
  set of weights for both neighbours), LSTM polyline encoder, MLP signal encoder, each
  ``hidden`` (128) wide; 4-head attention with query = Linear(h_hist), keys and values =
  Linear(neighbour, polyline and signal embeddings), masked keys getting exactly zero weight;
  ``h_enc = h_hist + MultiHead(Q, K, V)``. (The paper's Linear before each head's W_i is folded
  into one Linear per role: the composition of two linear maps is one.)
* :class:`EarlierModel`: our reconstruction of the paper's reference [Ranjan2025PAKDD], whose
  details are not public: a Trajectron++-style CVAE with the same latent and decoder, an LSTM
  history encoder, the neighbour LSTM embeddings summed (no attention), an "intersection
  position encoder" (MLP of the absolute position and heading in the intersection frame) and
  the one-hot signal state, all concatenated; no lane polylines, no stop line.

Latent and decoder: discrete z with ``modes`` (25) values, prior p(z|x) from h_enc, posterior
q(z|x,y) from [h_enc, h_fut] (h_fut: Bi-LSTM over the future, training only). A GRU (hidden
128) decodes 20 steps from input [y_{t-1}, z, h_enc], y_{t-1} being its own previous mean (the
paper's hat-y; the same in training and inference, so no exposure bias); a mixture-density
head gives a bivariate Gaussian per step, whose mean advances by a predicted displacement.
Over z this is a 25-component GMM of whole 2 s trajectories with weights p(z|x).

Objective (:meth:`TrajectoryModel.loss`): -(E_q[log p(y|x,z)] - beta KL(q||p)). The
expectation uses ONE z drawn from q with the straight-through Gumbel-softmax estimator (hard
one-hot forward, soft gradient into q), not the exact sum over all 25 modes: decoding every mode
for every exemplar costs 25 times the decoder, far beyond 2 CPU cores. Inference decodes all
modes (:meth:`mixture`) or just the one needed (:meth:`most_likely`, :meth:`sample_mode`).

A training run may add a penalty on the trained mode's mean (:mod:`.penalties`: the traffic
rules), passed to :meth:`TrajectoryModel.loss`.

Foes (:attr:`ModelConfig.foes`): the neighbours are the vehicles ahead in the actor's
lane, so neither model sees the oncoming traffic a permissive left turn yields to. With
``foes`` both models add the same branch to h_enc: a :class:`NeighbourEncoder` of their own over
the two nearest vehicles on crossing or merging links (the ``foes`` features), summed and
projected by a Linear initialised to zero, so that a model fine-tuned with the branch starts
from exactly the predictions of the checkpoint it starts from.

Approach (:attr:`ModelConfig.approach`): the foes are the nearest vehicles within 50 m, and
SUMO's permissive turners wait for oncoming cars 50-150 m out. With ``approach`` both models
add a second branch to h_enc: an MLP over the two slots of the approaching stream (the
``approach`` features: distance to their stop line and speed, scaled, with the slot mask), projected
by a Linear initialised to zero, for the same reason as the foes'.

Inputs are the :mod:`.features` arrays as torch tensors (:func:`to_batch`), in SI units; the
models scale them by the fixed constants below.

Frame (:attr:`ModelConfig.frame`): the features are translation invariant but keep the world's
axes. With ``frame="route"`` a model rotates every relative vector of its inputs (history,
neighbours, lane vectors, stop line) and its training target into each actor's own frame, x
along its route's centre line at its projection (:func:`route_rotation`), and rotates its
predictions back: "forward" then means the same on every approach, and a standing vehicle looks
the same everywhere. The absolute position input of the earlier model stays in the intersection
frame (it says which approach the actor is on). Inputs and outputs of every public method stay
in world axes, so datasets, drivers and metrics do not know the frame.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .features import (APPROACH_FEATURES, FUTURE_STEPS, HISTORY_STEPS, N_APPROACH, N_FOES,
                       N_NEIGHBOURS, N_POLYLINES,
                       POSITION_FEATURES, SIGNAL_CLASSES, STEP_FEATURES,
                       VECTOR_FEATURES, VECTOR_LENGTH, VECTORS_PER_POLYLINE, Features)
from .constants import STEP_LENGTH
from .intersection_map import STUDY_HALF_WIDTH

#: Input scales: metres, m/s and m/s^2 divided by these are of order one for urban traffic.
POSITION_SCALE = 10.0
VELOCITY_SCALE = 10.0
ACCELERATION_SCALE = 5.0
#: Absolute positions (earlier model) are scaled by the study area's half width.
INTERSECTION_SCALE = STUDY_HALF_WIDTH
#: Bounds of each step's standard deviation (m): 1 cm to 20 m. The floor keeps the likelihood
#: of SUMO's very regular motion finite; the ceiling exceeds any 2 s error.
SIGMA_FLOOR_M = 0.01
LOG_SIGMA_MAX = math.log(20.0)
#: |correlation| of each step's Gaussian stays below this, keeping its covariance invertible.
RHO_LIMIT = 0.95
#: Temperature of the Gumbel-softmax relaxation behind the straight-through gradient.
GUMBEL_TEMPERATURE = 1.0
#: Precisions the encoders may be trained in (:attr:`ModelConfig.encoder_precision`).
ENCODER_PRECISIONS = ("bfloat16", "float32")
#: Frames a model may work in (:attr:`ModelConfig.frame`, module docstring).
FRAMES = ("world", "route")


Batch = dict[str, torch.Tensor]
#: Prefixes of the foe branch's weights (:attr:`ModelConfig.foes`): the weights a fine-tuning
#: run that adds the branch does not find in its start checkpoint.
FOE_BRANCH = ("foe_encoder.", "foe_projection.")
#: The same for the approach branch (:attr:`ModelConfig.approach`).
APPROACH_BRANCH = ("approach_encoder.", "approach_projection.")
#: Scales of the approach slots: distance to the stop line (m), speed (m/s).
APPROACH_SCALE = (50.0, 10.0)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of one model; docs/DESIGN.md section 6 fixes the defaults."""

    model: str = "inttrajsim"
    hidden: int = 128
    heads: int = 4
    modes: int = 25
    future_hidden: int = 64  # per direction: h_fut = [forward, backward] is 128 wide
    horizon: int = FUTURE_STEPS
    # In training the LSTM encoders (scene and future) run under bfloat16 autocast by
    # default: faster on CPUs with native bfloat16 (docs/models.md), and the recurrences stay
    # numerically harmless. The decoder, whose means accumulate over 20 steps with centimetre
    # standard deviations, and the likelihood always run in float32. Inference (eval mode)
    # runs everything in float32, the precision of the weights themselves.
    encoder_precision: str = "bfloat16"
    # "world" (the paper's recipe) or "route" (the module docstring); checkpoints from before
    # the option have no such key and are "world".
    frame: str = "world"
    # Read the foe features (module docstring); checkpoints from before the option have none.
    foes: bool = False
    # Read the approaching stream (module docstring); checkpoints from before have none.
    approach: bool = False

    def __post_init__(self) -> None:
        """The whole architecture checked before any model is built (ValueError)."""
        problems = []
        if self.frame not in FRAMES:
            problems.append(f"frame {self.frame!r} is not one of {', '.join(FRAMES)}")
        if self.model not in ("inttrajsim", "earlier"):
            problems.append(f"model {self.model!r} is not one of inttrajsim, earlier")
        if self.encoder_precision not in ENCODER_PRECISIONS:
            problems.append(f"encoder_precision {self.encoder_precision!r} is not one of "
                            f"{', '.join(ENCODER_PRECISIONS)}")
        for name in ("hidden", "heads", "modes", "future_hidden", "horizon"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not 0 < value <= 4096:
                problems.append(f"{name} {value!r} is not a positive integer")
        if not problems and self.hidden % self.heads:
            problems.append(f"hidden {self.hidden} is not divisible by heads {self.heads}")
        if not problems and self.horizon > FUTURE_STEPS:
            problems.append(f"horizon {self.horizon} exceeds the {FUTURE_STEPS} future steps")
        for name in ("foes", "approach"):
            if not isinstance(getattr(self, name), bool):
                problems.append(f"{name} {getattr(self, name)!r} is not true or false")
        if problems:
            raise ValueError("; ".join(problems))


@functools.cache
def bfloat16_lstm_runs(device_type: str) -> bool:
    """Whether this machine trains an LSTM under bfloat16 autocast on ``device_type``: oneDNN's
    bfloat16 LSTM needs AVX-512 on a CPU and refuses to run on an AVX2-only one ("could not
    create a primitive descriptor"), so a tiny LSTM is tried once, forward and backward (with
    torch's random state put back: the weights of a seeded run must not depend on it)."""
    with torch.random.fork_rng(devices=[]):
        try:
            lstm = nn.LSTM(2, 4, batch_first=True).to(device_type)
            with torch.autocast(device_type, dtype=torch.bfloat16):
                out, _ = lstm(torch.ones(1, 3, 2, device=device_type))
            out.float().sum().backward()
        except RuntimeError:
            return False
    return True


def encoder_precision_used(precision: str, device: torch.device) -> str:
    """The precision the encoders train in, given :attr:`ModelConfig.encoder_precision`:
    float32 where bfloat16 was asked for but the machine cannot run it
    (:func:`bfloat16_lstm_runs`)."""
    if precision not in ENCODER_PRECISIONS:
        raise ValueError(f"encoder precision {precision!r}: one of {ENCODER_PRECISIONS}")
    return ("bfloat16" if precision == "bfloat16" and bfloat16_lstm_runs(device.type)
            else "float32")


def _encoder_autocast(precision: str, device: torch.device, training: bool) -> torch.autocast:
    """Autocast context of the encoders (:func:`encoder_precision_used`): bfloat16 only in
    training."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=training and (
        encoder_precision_used(precision, device) == "bfloat16"))


def to_batch(features: Features | dict[str, np.ndarray], device: torch.device | str = "cpu",
             future: np.ndarray | None = None) -> Batch:
    """Feature arrays (and optionally the training target ``future``) as tensors on ``device``."""
    arrays = features.arrays() if isinstance(features, Features) else dict(features)
    if future is not None:
        arrays["future"] = future
    return {k: torch.as_tensor(np.asarray(v)).to(device) for k, v in arrays.items()}


# --------------------------------------------------------------------------- the route frame


def route_rotation(batch: Batch) -> torch.Tensor:
    """(B, 2) cos, sin of each actor's route direction at its projection on the route centre
    line: the direction of its first lane vector; where the actor has no lane (off every
    route), its heading (the ``position`` feature); where neither is known, the world's x."""
    lane_dir = batch["lanes"][:, 0, 0, 3:5].flip(-1)  # the vector stores sin, cos
    heading = batch["position"][:, 2:4]
    has_lane = batch["lane_mask"][:, :1]
    direction = torch.where(has_lane, lane_dir, heading)
    norm = torch.linalg.vector_norm(direction, dim=-1, keepdim=True)
    identity = direction.new_tensor([1.0, 0.0])  # a constant: no batch-sized graph nodes
    return torch.where(norm > 0.5, direction / norm.clamp(min=1e-6), identity)


def rotate(xy: torch.Tensor, rotation: torch.Tensor, inverse: bool = False) -> torch.Tensor:
    """Vectors ``xy`` (B, ..., 2) in world axes expressed in the frames ``rotation`` (B, 2:
    cos, sin of each frame's x axis); ``inverse``: from those frames back to world axes."""
    shape = (-1,) + (1,) * (xy.dim() - 2)  # not len(rotation): the exported batch size varies
    c, s = rotation[:, 0].view(shape), rotation[:, 1].view(shape)
    if inverse:
        s = -s
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x + s * y, c * y - s * x], dim=-1)


def _rotate_pairs(x: torch.Tensor, rotation: torch.Tensor, pairs: int,
                  inner: tuple[int, ...] = ()) -> torch.Tensor:
    """The first ``pairs`` (x, y) pairs of the last dimension of ``x`` (B, *inner, F) rotated
    into the frames, all pairs in one :func:`rotate`: the same arithmetic as pair by pair in
    fewer graph nodes (the closed loop's exported graph pays a fixed cost per node), and the
    fixed sizes ``inner`` keep the export from computing shapes."""
    turned = rotate(x[..., :2 * pairs].reshape(-1, *inner, pairs, 2), rotation)
    turned = turned.reshape(-1, *inner, 2 * pairs)
    return turned if x.shape[-1] == 2 * pairs else torch.cat([turned, x[..., 2 * pairs:]], -1)


def to_route_frame(batch: Batch, rotation: torch.Tensor) -> Batch:
    """The relative inputs of ``batch`` in each actor's frame (``future`` and the partners'
    futures and headings of :func:`.open_loop.logged_contact` too, if present)."""
    out = dict(batch)
    out["history"] = _rotate_pairs(batch["history"], rotation, 3, (HISTORY_STEPS,))
    out["neighbours"] = _rotate_pairs(batch["neighbours"], rotation, 3,
                                      (N_NEIGHBOURS, HISTORY_STEPS))
    out["foes"] = _rotate_pairs(batch["foes"], rotation, 3, (N_FOES, HISTORY_STEPS))
    lanes = batch["lanes"]
    # A lane vector's direction is stored as (sin, cos): turned by the frame's angle it is
    # (sin*c - cos*s, cos*c + sin*s), which is that pair turned the other way.
    out["lanes"] = torch.cat([rotate(lanes[..., :2], rotation), lanes[..., 2:3],
                              rotate(lanes[..., 3:5], rotation, inverse=True)], -1)
    out["signal"] = _rotate_pairs(batch["signal"], rotation, 2)
    for key in ("future", "partner_future", "partner_heading"):  # never in the loop's graph
        if key in batch:
            out[key] = rotate(batch[key], rotation)
    return out


# --------------------------------------------------------------------------- input scaling


def _scale_steps(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """History steps (..., 20, 6) scaled, with the step mask appended as a 7th channel.

    The mask channel lets the LSTM tell a missing early step from a vehicle at rest.
    """
    scale = x.new_tensor([POSITION_SCALE] * 2 + [VELOCITY_SCALE] * 2 + [ACCELERATION_SCALE] * 2)
    return torch.cat([x / scale, mask.unsqueeze(-1).to(x.dtype)], dim=-1)


def _scale_lanes(x: torch.Tensor) -> torch.Tensor:
    scale = x.new_tensor([POSITION_SCALE, POSITION_SCALE, VECTOR_LENGTH, 1.0, 1.0])
    return x / scale


def _scale_signal(x: torch.Tensor) -> torch.Tensor:
    scale = x.new_tensor([POSITION_SCALE] * 4 + [1.0] * len(SIGNAL_CLASSES))
    return x / scale


def _scale_approach(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The approach slots (B, 2, 2) scaled, each with its mask, flattened (B, 6)."""
    scaled = torch.cat([x / x.new_tensor(APPROACH_SCALE), mask.unsqueeze(-1).to(x.dtype)], -1)
    return scaled.flatten(1)


def _scale_position(x: torch.Tensor) -> torch.Tensor:
    return x / x.new_tensor([INTERSECTION_SCALE, INTERSECTION_SCALE, 1.0, 1.0])


# --------------------------------------------------------------------------- building blocks


class SequenceEncoder(nn.Module):
    """An LSTM over a sequence; the embedding is its last hidden state."""

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(in_dim, hidden, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, (h, _) = self.lstm(x)
        return h[-1]


class NeighbourEncoder(nn.Module):
    """One LSTM for every slot of other vehicles (``slots`` of them: neighbours or foes);
    absent vehicles are not run and embed as zeros.

    Besides the present neighbours one all-zero row is always encoded (and never used), so
    that the LSTM's batch is never empty without a branch on the data: the closed loop runs
    this code as an exported ONNX graph, which cannot branch, and ONNX Runtime aborts on an
    LSTM of batch 0. Shapes use the fixed feature sizes, keeping the exported graph small.
    """

    def __init__(self, hidden: int, slots: int = N_NEIGHBOURS) -> None:
        super().__init__()
        self.hidden, self.slots = hidden, slots
        self.encoder = SequenceEncoder(STEP_FEATURES + 1, hidden)

    def forward(self, neighbours: torch.Tensor, step_mask: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        steps = (HISTORY_STEPS, STEP_FEATURES + 1)
        flat = _scale_steps(neighbours, step_mask).reshape(-1, *steps)
        slots = mask.reshape(-1)
        rows = torch.cat([slots, slots.new_ones(1)]).nonzero()[:, 0]  # present + the zero row
        encoded = self.encoder(torch.cat([flat, flat.new_zeros(1, *steps)])[rows])
        position = (torch.cumsum(slots.long(), 0) - 1).clamp(min=0)  # each slot's row, if any
        out = encoded[position] * slots.unsqueeze(1).to(encoded.dtype)
        return out.reshape(-1, self.slots, self.hidden)


class MaskedMultiHeadAttention(nn.Module):
    """Multi-head attention of one query over a set of ``keys`` keys, with a key mask.

    Masked keys get exactly zero weight; a query with no valid key attends to nothing (all
    weights zero, output the projection's bias).
    """

    def __init__(self, dim: int, heads: int, keys: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"embedding width {dim} is not divisible by {heads} heads")
        self.heads, self.head_dim, self.keys = heads, dim // heads, keys
        self.query, self.key = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, query: torch.Tensor, keys: torch.Tensor, mask: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """``query`` (B, D), ``keys`` (B, N, D), ``mask`` (B, N).

        Returns the output (B, D) and the weights (B, heads, N).
        """
        heads = (-1, self.keys, self.heads, self.head_dim)  # fixed sizes: a small exported graph
        q = self.query(query).view(-1, self.heads, 1, self.head_dim)
        k = self.key(keys).view(heads).transpose(1, 2)
        v = self.value(keys).view(heads).transpose(1, 2)
        scores = (q @ k.transpose(-1, -2))[:, :, 0] / math.sqrt(self.head_dim)  # (B, H, N)
        keep = mask.unsqueeze(1)
        scores = scores.masked_fill(~keep, torch.finfo(scores.dtype).min)
        weights = torch.softmax(scores, dim=-1) * keep
        out = (weights.unsqueeze(-1) * v).sum(dim=2).flatten(1)
        return self.out(out), weights


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


def gaussian_log_prob(y: torch.Tensor, mean: torch.Tensor, log_sigma: torch.Tensor,
                      rho: torch.Tensor) -> torch.Tensor:
    """Log density of bivariate Gaussians: ``y``, ``mean``, ``log_sigma`` (..., 2); ``rho``."""
    d = (y - mean) * torch.exp(-log_sigma)
    one_minus = 1.0 - rho**2
    quad = (d[..., 0]**2 + d[..., 1]**2 - 2.0 * rho * d[..., 0] * d[..., 1]) / one_minus
    return -math.log(2 * math.pi) - log_sigma.sum(-1) - 0.5 * torch.log(one_minus) - 0.5 * quad


@dataclass
class Mixture:
    """The predicted distribution of B futures: a GMM over modes of per-step Gaussians.

    ``log_pi`` (B, K) = log p(z|x); ``mean``, ``log_sigma`` (B, K, T, 2); ``rho`` (B, K, T).
    Positions are relative to each actor's current position, in metres, in the model's frame:
    ``rotation`` (B, 2) is that frame per actor (None: world axes); :attr:`world_mean` and
    :meth:`log_prob` take and give world axes.
    """

    log_pi: torch.Tensor
    mean: torch.Tensor
    log_sigma: torch.Tensor
    rho: torch.Tensor
    rotation: torch.Tensor | None = None

    @property
    def world_mean(self) -> torch.Tensor:
        """Every mode's mean (B, K, T, 2) in world axes."""
        return self.mean if self.rotation is None else rotate(self.mean, self.rotation, True)

    def log_prob(self, y: torch.Tensor) -> torch.Tensor:
        """log p(y|x) (B,) of whole futures ``y`` (B, T, 2, world axes), summed over the steps."""
        if self.rotation is not None:
            y = rotate(y, self.rotation)
        per_mode = gaussian_log_prob(y.unsqueeze(1), self.mean, self.log_sigma, self.rho).sum(-1)
        return torch.logsumexp(self.log_pi + per_mode, dim=-1)

    def most_likely(self) -> torch.Tensor:
        """The mean (B, T, 2, world axes) of the mode with the largest p(z|x)."""
        k = self.log_pi.argmax(dim=-1)
        return self.world_mean[torch.arange(len(k), device=k.device), k]


class LatentDecoder(nn.Module):
    """The shared CVAE part: future encoder, prior, posterior, GRU decoder and Gaussian head."""

    def __init__(self, enc_dim: int, config: ModelConfig) -> None:
        super().__init__()
        h, k = config.hidden, config.modes
        self.modes, self.hidden, self.horizon = k, h, config.horizon
        self.precision = config.encoder_precision
        self.log_sigma_min = math.log(SIGMA_FLOOR_M)
        self.future_encoder = nn.LSTM(2, config.future_hidden, batch_first=True,
                                      bidirectional=True)
        self.prior = _mlp(enc_dim, h, k)
        self.posterior = _mlp(enc_dim + 2 * config.future_hidden, h, k)
        # GRU with input [y_{t-1}, z, h_enc], written out so that the part of the input
        # projection that does not change over the 20 steps ([z, h_enc]) is computed once.
        self.init_state = nn.Linear(k + enc_dim, h)
        self.input_const = nn.Linear(k + enc_dim, 3 * h)
        self.input_y = nn.Linear(2, 3 * h, bias=False)
        self.recurrent = nn.Linear(h, 3 * h)
        self.head = nn.Linear(h, 5)  # displacement x, y; log sigma x, y; correlation

    def encode_future(self, future: torch.Tensor) -> torch.Tensor:
        with _encoder_autocast(self.precision, future.device, self.training):
            _, (h, _) = self.future_encoder(future / POSITION_SCALE)
        return torch.cat([h[0], h[1]], dim=-1).float()

    def decode(self, h_enc: torch.Tensor, z: torch.Tensor, steps: int | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Gaussians of the first ``steps`` (default: the horizon T) steps for each row:
        ``h_enc`` (M, E), one-hot ``z`` (M, K). The closed loop needs only the first step.

        Returns mean, log_sigma (M, T, 2) and rho (M, T).
        """
        c = torch.cat([z, h_enc], dim=-1)
        gx_const = self.input_const(c)
        state = torch.tanh(self.init_state(c))
        means, log_sigmas, rhos = [], [], []
        hd = self.hidden
        for t in range(self.horizon if steps is None else steps):
            # y_0 = 0: the first step's input is the constant part alone; the reset and update
            # gates in one sigmoid. The same numbers in fewer nodes of the loop's exported
            # graph, where each node costs a fixed time.
            gx = gx_const if t == 0 else gx_const + self.input_y(y / POSITION_SCALE)
            gh = self.recurrent(state)
            r, u = torch.sigmoid(gx[:, :2 * hd] + gh[:, :2 * hd]).split(hd, dim=-1)
            n = torch.tanh(gx[:, 2 * hd:] + r * gh[:, 2 * hd:])
            state = (1.0 - u) * n + u * state
            out = self.head(state)
            y = out[:, :2] if t == 0 else y + out[:, :2]
            means.append(y)
            log_sigmas.append(out[:, 2:4].clamp(self.log_sigma_min, LOG_SIGMA_MAX))
            rhos.append(RHO_LIMIT * torch.tanh(out[:, 4]))
        return torch.stack(means, 1), torch.stack(log_sigmas, 1), torch.stack(rhos, 1)

    def prior_log_probs(self, h_enc: torch.Tensor) -> torch.Tensor:
        return F.log_softmax(self.prior(h_enc), dim=-1)

    def mixture(self, h_enc: torch.Tensor) -> Mixture:
        b, k = len(h_enc), self.modes
        z = torch.eye(k, device=h_enc.device, dtype=h_enc.dtype).repeat(b, 1)
        mean, log_sigma, rho = self.decode(h_enc.repeat_interleave(k, dim=0), z)
        t = self.horizon
        return Mixture(self.prior_log_probs(h_enc), mean.view(b, k, t, 2),
                       log_sigma.view(b, k, t, 2), rho.view(b, k, t))

    def loss(self, h_enc: torch.Tensor, future: torch.Tensor, beta: float,
             generator: torch.Generator | None = None
             ) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
        """-(log p(y|x,z) - beta KL) with z ~ q, its parts, and the trained mode's decoded
        mean (B, T, 2), on which a training run may add a penalty (:mod:`.penalties`)."""
        log_p = self.prior_log_probs(h_enc)
        log_q = F.log_softmax(self.posterior(torch.cat([h_enc, self.encode_future(future)], -1)),
                              dim=-1)
        u = torch.rand(log_q.shape, generator=generator, device=log_q.device, dtype=log_q.dtype)
        gumbel = -torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))
        soft = torch.softmax((log_q + gumbel) / GUMBEL_TEMPERATURE, dim=-1)
        hard = F.one_hot(soft.argmax(-1), self.modes).to(soft.dtype)
        z = hard + soft - soft.detach()
        mean, log_sigma, rho = self.decode(h_enc, z)
        log_lik = gaussian_log_prob(future, mean, log_sigma, rho).sum(-1)
        kl = (log_q.exp() * (log_q - log_p)).sum(-1)
        loss = (-log_lik + beta * kl).mean()
        stats = {"nll_q": float(-log_lik.detach().mean()), "kl": float(kl.detach().mean())}
        return loss, stats, mean

    def sample_mode(self, h_enc: torch.Tensor, uniform: torch.Tensor, steps: int | None = None,
                    temperature: float = 1.0, top_k: int | None = None) -> torch.Tensor:
        """The mean (B, T, 2) of one mode per row drawn from p(z|x): ``uniform`` (B,) in [0, 1)
        picks it by the inverse of the cumulative distribution of p(z|x)^(1/temperature) over
        the ``top_k`` most likely modes (None: all), renormalised. The mode's mean, not a draw
        of every step's Gaussian: independent draws per step jitter the velocity by sigma / 0.1
        s, and the next plan reads that jitter as history (docs/loop.md, "Sampled rollouts")."""
        logits = self.prior_log_probs(h_enc) / temperature
        if top_k is not None and top_k < self.modes:
            kth = torch.topk(logits, top_k, dim=-1).values[:, -1:]
            logits = torch.where(logits >= kth, logits, torch.full_like(logits, -torch.inf))
        cdf = torch.softmax(logits, dim=-1).cumsum(-1)
        k = (cdf < uniform[:, None] * cdf[:, -1:]).sum(-1).clamp(max=self.modes - 1)
        return self.decode(h_enc, F.one_hot(k, self.modes).to(h_enc.dtype), steps)[0]

    def most_likely(self, h_enc: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        """Mean (B, T, 2) of the most likely mode, decoding that mode only."""
        k = self.prior_log_probs(h_enc).argmax(-1)
        return self.decode(h_enc, F.one_hot(k, self.modes).to(h_enc.dtype), steps)[0]


# --------------------------------------------------------------------------- the two models


class TrajectoryModel(nn.Module):
    """A scene encoder in front of the shared :class:`LatentDecoder`."""

    name = ""

    def __init__(self, config: ModelConfig, enc_dim: int) -> None:
        super().__init__()
        if config.model != self.name:
            raise ValueError(f"config is for model {config.model!r}, not {self.name!r}")
        self.config = config
        self.latent = LatentDecoder(enc_dim, config)
        if config.foes:
            self.foe_encoder = NeighbourEncoder(config.hidden, N_FOES)
            self.foe_projection = nn.Linear(config.hidden, enc_dim)
            nn.init.zeros_(self.foe_projection.weight)  # see the module docstring
            nn.init.zeros_(self.foe_projection.bias)
        if config.approach:
            self.approach_encoder = _mlp(N_APPROACH * (APPROACH_FEATURES + 1), config.hidden,
                                         config.hidden)
            self.approach_projection = nn.Linear(config.hidden, enc_dim)
            nn.init.zeros_(self.approach_projection.weight)  # see the module docstring
            nn.init.zeros_(self.approach_projection.bias)

    def encode(self, batch: Batch) -> torch.Tensor:
        """The scene encoding h_enc (B, enc_dim) of each model, in the autocast of ``h_enc``."""
        raise NotImplementedError

    def in_frame(self, batch: Batch) -> tuple[Batch, torch.Tensor | None]:
        """``batch`` in the model's frame and that frame per actor (None: world axes)."""
        if self.config.frame == "world":
            return batch, None
        rotation = route_rotation(batch)
        return to_route_frame(batch, rotation), rotation

    def h_enc(self, batch: Batch) -> torch.Tensor:
        """h_enc of a batch already in the model's frame (:meth:`in_frame`), in float32; in
        training the encoders run in :attr:`ModelConfig.encoder_precision`."""
        with _encoder_autocast(self.config.encoder_precision, batch["history"].device,
                               self.training):
            h = self.encode(batch)
            if self.config.foes:
                h_foes = self.foe_encoder(batch["foes"], batch["foe_step_mask"],
                                          batch["foe_mask"]).sum(dim=1)
                h = h + self.foe_projection(h_foes)
            if self.config.approach:
                h = h + self.approach_projection(self.approach_encoder(_scale_approach(
                    batch["approach"], batch["approach_mask"])))
            return h.float()

    def loss(self, batch: Batch, beta: float, generator: torch.Generator | None = None,
             penalty: Callable[[Batch, torch.Tensor], tuple[torch.Tensor, float]] | None = None
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss -(E_q[log p(y|x,z)] - beta KL(q||p)), mean over the batch, plus
        ``penalty`` (a :class:`.penalties.RulePenalty`: route frame only) of the framed batch
        and the trained mode's mean."""
        if penalty is not None and self.config.frame != "route":
            raise ValueError("the kinematic penalty needs the route frame (forward = x)")
        framed, _ = self.in_frame(batch)
        loss, stats, mean = self.latent.loss(self.h_enc(framed), framed["future"], beta,
                                             generator)
        if penalty is not None:
            weighted, stats["feasibility"] = penalty(framed, mean)
            loss = loss + weighted
        return loss, stats

    def mixture(self, batch: Batch) -> Mixture:
        """All modes: the full 25-component predicted distribution."""
        framed, rotation = self.in_frame(batch)
        mixture = self.latent.mixture(self.h_enc(framed))
        mixture.rotation = rotation
        return mixture

    @staticmethod
    def _to_world(xy: torch.Tensor, rotation: torch.Tensor | None) -> torch.Tensor:
        return xy if rotation is None else rotate(xy, rotation, inverse=True)

    def most_likely(self, batch: Batch, steps: int | None = None) -> torch.Tensor:
        """The most likely mode's mean (B, steps or 20, 2), relative to each actor's current
        position."""
        framed, rotation = self.in_frame(batch)
        return self._to_world(self.latent.most_likely(self.h_enc(framed), steps), rotation)

    def sample_mode(self, batch: Batch, uniform: torch.Tensor, steps: int | None = None,
                    temperature: float = 1.0, top_k: int | None = None) -> torch.Tensor:
        """:meth:`LatentDecoder.sample_mode` of each actor, relative to its current position in
        world axes."""
        framed, rotation = self.in_frame(batch)
        return self._to_world(self.latent.sample_mode(self.h_enc(framed), uniform, steps,
                                                      temperature, top_k), rotation)


class IntTrajSim(TrajectoryModel):
    """The paper's model: encoders of history, neighbours, polylines and signal, attention."""

    name = "inttrajsim"

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config, config.hidden)
        h = config.hidden
        self.history_encoder = SequenceEncoder(STEP_FEATURES + 1, h)
        self.neighbour_encoder = NeighbourEncoder(h)
        self.lane_encoder = SequenceEncoder(VECTOR_FEATURES, h)
        self.signal_encoder = _mlp(4 + len(SIGNAL_CLASSES), h, h)
        self.attention = MaskedMultiHeadAttention(h, config.heads,
                                                  keys=N_NEIGHBOURS + N_POLYLINES + 1)

    def encode_with_attention(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """h_enc (B, 128) and the attention weights (B, heads, 5) over the keys
        [neighbour 1, neighbour 2, polyline 1, polyline 2, signal]."""
        h_hist = self.history_encoder(_scale_steps(batch["history"], batch["history_mask"]))
        h_nbr = self.neighbour_encoder(batch["neighbours"], batch["neighbour_step_mask"],
                                       batch["neighbour_mask"])
        lanes = _scale_lanes(batch["lanes"]).reshape(-1, VECTORS_PER_POLYLINE, VECTOR_FEATURES)
        h_lane = self.lane_encoder(lanes).view(-1, N_POLYLINES, self.config.hidden)
        h_sig = self.signal_encoder(_scale_signal(batch["signal"]))
        keys = torch.cat([h_nbr, h_lane, h_sig.unsqueeze(1)], dim=1)
        mask = torch.cat([batch["neighbour_mask"], batch["lane_mask"],
                          batch["signal_mask"].unsqueeze(1)], dim=1)
        attended, weights = self.attention(h_hist, keys, mask)
        return h_hist + attended, weights

    def encode(self, batch: Batch) -> torch.Tensor:
        return self.encode_with_attention(batch)[0]


class EarlierModel(TrajectoryModel):
    """Our reconstruction of the earlier model (Trajectron++-style, no attention, no lanes)."""

    name = "earlier"

    def __init__(self, config: ModelConfig) -> None:
        h = config.hidden
        super().__init__(config, 3 * h + len(SIGNAL_CLASSES))
        self.history_encoder = SequenceEncoder(STEP_FEATURES + 1, h)
        self.neighbour_encoder = NeighbourEncoder(h)
        self.position_encoder = _mlp(POSITION_FEATURES, h, h)

    def encode(self, batch: Batch) -> torch.Tensor:
        h_hist = self.history_encoder(_scale_steps(batch["history"], batch["history_mask"]))
        h_nbr = self.neighbour_encoder(batch["neighbours"], batch["neighbour_step_mask"],
                                       batch["neighbour_mask"]).sum(dim=1)
        h_pos = self.position_encoder(_scale_position(batch["position"]))
        onehot = batch["signal"][:, 4:]
        return torch.cat([h_hist, h_nbr, h_pos, onehot], dim=-1)


#: The learned models by name (the ``--model`` choices).
MODELS: dict[str, type[TrajectoryModel]] = {m.name: m for m in (IntTrajSim, EarlierModel)}


def build_model(config: ModelConfig) -> TrajectoryModel:
    """A freshly initialised model of ``config`` (seed torch first for reproducible weights)."""
    try:
        return MODELS[config.model](config)
    except KeyError:
        raise ValueError(f"unknown model {config.model!r}: one of {', '.join(MODELS)}") from None
