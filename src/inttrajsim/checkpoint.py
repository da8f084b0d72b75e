"""Checkpoints of the two models: the training configuration they record, writing, reading
and checking them, and loading a model from one (for training, evaluation and the drivers).

A checkpoint (``best.pt``: the epoch of lowest validation NLL; ``last.pt``: the same plus the
optimizer state, for ``--resume``) holds the weights, the full :class:`TrainConfig`, the
feature version, the training data's hash, the metrics so far, the code and torch versions and
the thread count. Reading one checks all of it and names the problem and the fix
(:class:`.errors.InputError`) for a missing, truncated or corrupted file, another model, NaN
weights or another feature version.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import zipfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from . import options
from .constants import SUMO_DECEL
from .errors import InputError
from .features import FEATURE_VERSION, READABLE_VERSIONS
from .fileio import atomic_write
from .models import MODELS, ModelConfig, TrajectoryModel, build_model
from .provenance import code_version
from .scales import get_scale

#: Bumped when the checkpoint layout changes.
CHECKPOINT_FORMAT = 1
BEST_NAME, LAST_NAME = "best.pt", "last.pt"
METRICS_NAME, CONFIG_NAME = "metrics.csv", "config.json"


#: Options removed after their ablations were rejected, at the value that made them do nothing
#: (how older checkpoints record them; docs/recipes.md keeps their rows).
REMOVED_OPTIONS = {"creep_min_speed": None, "braking_limit": SUMO_DECEL, "leader_weight": 0.0,
                   "braking_leader_repeats": 1}
REMOVED_MODEL_OPTIONS = {"sigma_floor_m": 0.01}


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run besides the data and the device."""

    model: ModelConfig
    scale: str
    epochs: int
    batch_size: int
    exemplars_per_epoch: int | None  # None: every training exemplar, every epoch
    learning_rate: float
    lr_decay: float  # learning rate multiplied by this after every epoch
    grad_clip: float  # maximal gradient norm
    beta_max: float
    anneal_epochs: float
    val_fraction: float
    val_exemplars: int
    seed: int
    # The recipe options (:mod:`.options` documents each); their defaults are the paper's.
    perturb_share: float = 0.0
    drop_forced_stops: bool = False
    feasibility_weight: float = 0.0
    braking_weight: float | None = None  # None: ``feasibility_weight``
    stop_line_weight: float = 0.0
    yield_weight: float = 0.0
    yield_everywhere: bool = False
    permissive_foe_repeats: int = 1
    # sha256 of the checkpoint whose weights a fine-tuning run started from; None for a run
    # from freshly initialised weights.
    init_sha256: str | None = None

    def __post_init__(self) -> None:
        """The whole configuration checked (:func:`.options.problems`): ValueError."""
        found = options.problems(self)
        if found:
            raise ValueError("; ".join(found))

    @property
    def penalty_weights(self) -> tuple[float, float, float, float]:
        """The kinematic penalty's weights (:data:`.penalties.PENALTY_TERMS`)."""
        braking = self.feasibility_weight if self.braking_weight is None else self.braking_weight
        return (self.feasibility_weight, braking, self.stop_line_weight, self.yield_weight)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """The config of a checkpoint or config.json. Options removed since (their ablations
        were rejected) are accepted at the value that made them do nothing; another value is a
        ValueError, as is any unknown key."""
        d, model = dict(d), dict(d["model"])
        for removed, neutral in (*REMOVED_OPTIONS.items(),
                                 *((f"model.{k}", v) for k, v in REMOVED_MODEL_OPTIONS.items())):
            holder, key = (model, removed[6:]) if removed.startswith("model.") else (d, removed)
            if key in holder and holder.pop(key) != neutral:
                raise ValueError(f"trained with the removed option {key} (docs/recipes.md); "
                                 f"this code cannot reproduce it")
        return cls(**{**d, "model": ModelConfig(**model)})


def default_config(model: str, scale: str, seed: int = 0, epochs: int | None = None,
                   **overrides) -> TrainConfig:
    """The scale's training configuration for ``model`` (``overrides``: any other field)."""
    if model not in MODELS:
        raise InputError(f"unknown model {model!r}: use one of {', '.join(MODELS)}")
    fields = {**get_scale(scale).training, **overrides}
    if epochs is not None:
        fields["epochs"] = epochs
    model_config = fields.pop("model_config", ModelConfig(model=model))
    return TrainConfig(model=model_config, scale=scale, seed=seed, **fields)


def resume_config(checkpoint: str | Path, model: str, epochs: int | None = None
                  ) -> TrainConfig:
    """The configuration of the run in ``checkpoint``, with ``epochs`` raised if given."""
    config = TrainConfig.from_dict(read_checkpoint(checkpoint, model)["config"])
    return config if epochs is None else replace(config, epochs=epochs)


def resolve_device(device: str | torch.device) -> torch.device:
    """``auto`` is CUDA when available, else CPU; asking for an absent CUDA is an error."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda but no CUDA GPU is available: use --device cpu or auto")
    if device not in ("cpu", "cuda"):
        raise InputError(f"unknown device {device!r}: use auto, cpu or cuda")
    return torch.device(device)


def content_checksum(payload: dict) -> str:
    """sha256 of what a checkpoint means: its model, config, recipe record and weights (each
    tensor's name, dtype, shape and bytes), so that a bit flipped in a weight is caught on load
    even where the weights stay finite."""
    digest = hashlib.sha256(json.dumps([payload.get("model"), payload.get("config"),
                                        payload.get("recipe")], sort_keys=True).encode())
    for name in sorted(payload["state_dict"]):
        w = payload["state_dict"][name].detach().cpu().contiguous()
        digest.update(f"{name}|{w.dtype}|{tuple(w.shape)}|".encode())
        digest.update(w.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_checkpoint(path: Path, model: TrajectoryModel, config: TrainConfig, data_sha256: str,
                    epoch: int, metrics: list[dict], optimizer: torch.optim.Optimizer | None,
                    recipe: dict | None = None) -> None:
    """Write a checkpoint atomically; ``optimizer`` only into the one that resumes;
    ``recipe``: :func:`.recipe.Recipe.record` of the stage this run is (how it was made and how
    it is driven)."""
    payload = {
        "format": CHECKPOINT_FORMAT, "model": config.model.model,
        "config": config.to_dict(), "feature_version": FEATURE_VERSION,
        "data_sha256": data_sha256, "epoch": epoch, "metrics": metrics,
        "code_version": code_version(), "torch_version": str(torch.__version__),
        "threads": torch.get_num_threads(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "recipe": recipe,
    }
    payload["checksum"] = content_checksum(payload)
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    atomic_write(path, lambda tmp: torch.save(payload, tmp))


def stamp_recipe(path: str | Path, recipe: dict) -> None:
    """Record ``recipe`` (as :func:`save_checkpoint` takes it) in an existing checkpoint and
    checksum it: for checkpoints trained before recipes were recorded; weights unchanged."""
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    payload["recipe"] = recipe
    payload["checksum"] = content_checksum(payload)
    atomic_write(Path(path), lambda tmp: torch.save(payload, tmp))


def read_checkpoint(path: str | Path, expected_model: str | None = None) -> dict:
    """The checkpoint's contents, checked; :class:`InputError` naming the problem otherwise."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no checkpoint at {path}: train one with `inttrajsim train --out DIR`")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError,
            zipfile.BadZipFile) as exc:
        raise InputError(f"checkpoint {path} is truncated, corrupted or no checkpoint "
                         f"({type(exc).__name__}): use another checkpoint or train again"
                         ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path} is not an inttrajsim checkpoint of format "
                         f"{CHECKPOINT_FORMAT}: train again")
    if ckpt.get("model") not in MODELS:
        raise InputError(f"checkpoint {path} is of unknown model {ckpt.get('model')!r}")
    if expected_model is not None and ckpt["model"] != expected_model:
        raise InputError(f"checkpoint {path} is of model {ckpt['model']!r}, not "
                         f"{expected_model!r}: pass a checkpoint of {expected_model!r}")
    missing = [key for key in ("config", "state_dict", "data_sha256", "epoch", "metrics",
                               "checksum") if key not in ckpt]
    if missing:
        raise InputError(f"checkpoint {path} is corrupted (no {', '.join(missing)}): use "
                         f"another checkpoint or train again")
    try:
        TrainConfig.from_dict(ckpt["config"])
    except (TypeError, KeyError, AttributeError, ValueError) as exc:
        raise InputError(f"checkpoint {path} has a corrupted config ({type(exc).__name__}: "
                         f"{exc}): use another checkpoint or train again") from None
    weights = ckpt["state_dict"]
    if not isinstance(weights, dict) or not all(isinstance(w, torch.Tensor)
                                                for w in weights.values()):
        raise InputError(f"checkpoint {path} has corrupted weights: use another checkpoint "
                         f"or train again")
    if content_checksum(ckpt) != ckpt["checksum"]:
        raise InputError(f"checkpoint {path} fails its checksum (its weights, config or recipe "
                         f"were changed after training): use another checkpoint or train again")
    bad = [name for name, w in weights.items()
           if w.is_floating_point() and not bool(torch.isfinite(w).all())]
    if bad:
        raise InputError(f"checkpoint {path} has NaN or infinite weights ({', '.join(bad[:3])}"
                         f"{' ...' if len(bad) > 3 else ''}): it cannot drive; use another "
                         f"checkpoint or train again")
    version = ckpt.get("feature_version")
    # An older version's model must read none of the arrays added since
    # (features.FEATURE_VERSION): the foes came with version 2, the approach with 3.
    reads = [since for name, since in (("foes", 2), ("approach", 3))
             if ckpt["config"]["model"].get(name, False)]
    if version not in READABLE_VERSIONS or any(version < since for since in reads):
        raise InputError(f"checkpoint {path} was trained on feature version {version}, this "
                         f"code builds version {FEATURE_VERSION} and drives versions "
                         f"{', '.join(map(str, READABLE_VERSIONS))}: retrain the model")
    return ckpt


def load_checkpoint(path: str | Path, expected_model: str | None = None,
                    device: str | torch.device = "cpu") -> tuple[TrajectoryModel, dict]:
    """The model of a checkpoint, in eval mode on ``device``, and the checkpoint's contents.

    Raises :class:`InputError` for a missing, truncated or corrupted file, a checkpoint of
    another model than ``expected_model``, or of another feature version.
    """
    ckpt = read_checkpoint(path, expected_model)
    config = TrainConfig.from_dict(ckpt["config"])
    model = build_model(config.model)
    try:
        model.load_state_dict(ckpt["state_dict"])
    except (RuntimeError, KeyError) as exc:
        raise InputError(f"checkpoint {path} does not fit its model's architecture ({exc}): "
                         f"train again") from None
    return model.to(resolve_device(device)).eval(), ckpt
