"""Training of the two models (`inttrajsim train`) and their checkpoints.

One run trains one model on the exemplars of a training Recording (:mod:`.dataset`, split by
time: the last 10 % validates). Adam with a per-epoch exponential learning-rate decay, beta
annealed linearly from 0 to ``beta_max`` over the first ``anneal_epochs`` epochs (so that the
posterior first learns to use z, then the prior learns to match it), gradient-norm clipping,
validation (:func:`.open_loop.open_loop_metrics` on a fixed, evenly spaced subset of the
validation period) after every epoch.

Output folder: ``best.pt`` and ``last.pt`` (:mod:`.checkpoint`), ``metrics.csv`` (one row per
epoch) and ``config.json``; every file is written
to a temporary name and renamed into place, so an interruption never leaves half a file.

Reproducibility: the weights are initialised after ``torch.manual_seed(seed)``; epoch e draws
its exemplars and its Gumbel noise from generators seeded with ``seed`` and e alone, so a run
resumed from ``last.pt`` after epoch e continues exactly as the uninterrupted run would, and
the same seed gives the same result on the same device (and thread count).

Scales (:attr:`.scales.Scale.training`): ``ci`` is plumbing (2 epochs over the ci
recording); ``paper`` is sized for about 90 minutes per model on 2 CPU cores (see its entry).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .checkpoint import (BEST_NAME, CONFIG_NAME, LAST_NAME, METRICS_NAME, TrainConfig,
                         read_checkpoint, resolve_device, save_checkpoint)
from .errors import InputError
from .open_loop import exemplar_tensors, gather, open_loop_metrics
from .features import FEATURE_VERSION, PERMISSIVE_CLASS
from .fileio import atomic_write
from .models import APPROACH_BRANCH, FOE_BRANCH, build_model, encoder_precision_used
from .penalties import RulePenalty
from .perturbation import perturb
from .provenance import code_version

#: Epoch e's generators are seeded with ``seed * EPOCH_SEED_STRIDE + e`` (+1 for the Gumbel
#: noise): distinct for every (seed, epoch) pair of any realistic run.
EPOCH_SEED_STRIDE = 100_003
#: Offset of the history perturbation's generator within an epoch's seeds.
PERTURBATION_SEED_OFFSET = 50_001


def _write_metrics(path: Path, metrics: list[dict]) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(metrics[0]))
            writer.writeheader()
            writer.writerows(metrics)

    atomic_write(path, write)


# --------------------------------------------------------------------------- training


def beta_at(config: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """KL weight at optimizer step ``step``: linear from 0 to beta_max over anneal_epochs."""
    if config.anneal_epochs <= 0:
        return config.beta_max
    return config.beta_max * min(1.0, step / (config.anneal_epochs * steps_per_epoch))


def _epoch_generator(seed: int, epoch: int, offset: int, device: torch.device) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed * EPOCH_SEED_STRIDE + epoch + offset)


def train(config: TrainConfig, data_dir: str | Path | list, out_dir: str | Path,
          device: str | torch.device = "auto", resume: str | Path | None = None,
          progress: bool = True, threads: int | None = None,
          init: str | Path | None = None, recipe: dict | None = None) -> dict:
    """Train (or, with ``resume``, go on training) one model; returns the last epoch's metrics.

    ``init``: the checkpoint a fine-tuning run starts from (its weights; ``config`` from
    :func:`.recipe.fine_tune_config`, whose ``init_sha256`` it must match). ``recipe``: what
    the checkpoints record of the recipe stage this run is (:meth:`.recipe.Recipe.record`).

    With ``resume`` (a ``last.pt``), ``config`` must be the checkpoint's own configuration
    except perhaps ``epochs``, which may be raised to train longer (:func:`resume_config`);
    the data must be the checkpoint's. ``threads`` sets torch's CPU thread count (the result
    depends on it: it is recorded, and a resumed run takes the checkpoint's unless told
    otherwise, which is refused). The output folder is locked for the run.
    """
    from .fileio import locked_folder

    if threads is not None and threads < 1:
        raise InputError(f"--threads {threads} is not positive: pass at least 1")
    with locked_folder(out_dir):
        return _train(config, data_dir, Path(out_dir), device, resume, progress, threads, init,
                      recipe)


def _checked_resume(config: TrainConfig, out: Path, resume: str | Path | None,
                    threads: int | None) -> tuple[dict | None, int | None]:
    """The checkpoint to resume from (None for a fresh run) and the torch thread count, after
    checking that the run may start: a fresh run into an empty folder, a resumed one with its
    own configuration (only the epochs may change) and thread count."""
    if resume is None and (out / LAST_NAME).exists():
        raise InputError(f"{out} already holds a training run: pass --resume "
                         f"{out / LAST_NAME} to continue it, or choose another --out")
    if resume is None:
        return None, threads
    ckpt = read_checkpoint(resume, config.model.model)
    if "optimizer" not in ckpt:
        raise InputError(f"{resume} holds no optimizer state (a best checkpoint?): resume "
                         f"from {Path(resume).with_name(LAST_NAME)}")
    if replace(TrainConfig.from_dict(ckpt["config"]), epochs=config.epochs) != config:
        raise InputError(f"{resume} was trained with another configuration: resume it "
                         f"with its own (only --epochs may change)")
    recorded = ckpt.get("threads")
    if recorded is not None and threads is not None and threads != recorded:
        raise InputError(f"{resume} was trained with {recorded} torch threads, not "
                         f"{threads}: the result depends on the thread count; resume with "
                         f"--threads {recorded} (or leave --threads out)")
    return ckpt, threads or recorded


def _checked_init(config: TrainConfig, init: str | Path | None) -> dict | None:
    """The checkpoint a fine-tuning run starts from, checked against ``config.init_sha256``."""
    if (init is None) != (config.init_sha256 is None):
        raise InputError("a fine-tuning run needs both its start checkpoint and the "
                         "configuration made from it: use `inttrajsim train --fine-tune`")
    if init is None:
        return None
    ckpt = read_checkpoint(init, config.model.model)
    if hashlib.sha256(Path(init).read_bytes()).hexdigest() != config.init_sha256:
        raise InputError(f"{init} is not the checkpoint this fine-tuning configuration was "
                         f"made from: pass that one")
    start = TrainConfig.from_dict(ckpt["config"]).model  # the foe and approach branches
    if replace(start, foes=config.model.foes, approach=config.model.approach) != config.model:
        raise InputError(f"{init} is of another architecture than the configuration")
    return ckpt


#: A fine-tuning run's recordings whose bytes differ from its parent's (regenerated on another
#: CPU, whose floating point SUMO's positions follow in the last bits) are the parent's when the
#: parent, before any step, gives its recorded validation numbers on them within these.
REGENERATED_NLL_TOLERANCE = 0.05
REGENERATED_ADE_TOLERANCE_M = 1e-3


def _same_validation_as_parent(model: torch.nn.Module, parent: dict,
                               tensors: dict[str, torch.Tensor], val_idx: np.ndarray,
                               dev: torch.device) -> dict | None:
    """The parent's recorded validation at its saved epoch and the same numbers on this run's
    validation split with the parent's weights (``model`` just loaded from them: an added
    branch adds exactly nothing yet), if they agree within the tolerances; else None."""
    recorded = parent["metrics"][parent["epoch"] - 1]
    here = open_loop_metrics(model, tensors, val_idx, dev)
    check = {"parent_val_nll": recorded["val_nll"], "val_nll": here["nll"],
             "parent_val_ade": recorded["val_ade"], "val_ade": here["ade"]}
    same = (abs(here["nll"] - recorded["val_nll"]) <= REGENERATED_NLL_TOLERANCE
            and abs(here["ade"] - recorded["val_ade"]) <= REGENERATED_ADE_TOLERANCE_M)
    return check if same else None


def _split(config: TrainConfig, dirs: list[Path], sets: list) -> tuple[np.ndarray, np.ndarray]:
    """Training and validation exemplars, indexing the recordings' exemplars end to end.

    Every recording trains on its earlier 90 %; validation (and so the best checkpoint) is the
    first recording's last 10 % alone, comparable with a run on that recording only.
    """
    from .dataset import forced_stop_exemplars, time_split
    from .recording import read_metadata

    offsets = np.cumsum([0, *(len(ex) for ex in sets)])
    splits = [time_split(ex.arrays["step"], config.val_fraction) for ex in sets]
    if config.drop_forced_stops:
        splits = [(train[~forced_stop_exemplars(ex, read_metadata(d), d)[train]], val)
                  for (train, val), ex, d in zip(splits, sets, dirs)]
    train_idx = np.concatenate([train + off for (train, _), off in zip(splits, offsets)])
    val_idx = splits[0][1]
    if len(train_idx) == 0 or len(val_idx) == 0:
        raise InputError(f"recording {dirs[0]} is too short to train on ({len(sets[0])} "
                         f"exemplars): generate a longer one")
    return train_idx, val_idx[np.unique(np.linspace(
        0, len(val_idx) - 1, min(config.val_exemplars, len(val_idx))).astype(int))]


def permissive_with_foes(arrays: dict[str, np.ndarray], approach: bool = False) -> np.ndarray:
    """Mask of the exemplars whose actor's link shows a permissive green and that show at
    least one foe (with ``approach``, for a model that reads the approaching stream: or a
    vehicle of it): the left turns that may have to yield (:attr:`.checkpoint.TrainConfig.
    permissive_foe_repeats`)."""
    shown = arrays["foe_mask"].any(axis=1)
    if approach:
        shown = shown | arrays["approach_mask"].any(axis=1)
    return (arrays["signal"][:, 4 + PERMISSIVE_CLASS] > 0) & shown


def _train_epoch(model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                 tensors: dict[str, torch.Tensor], order: np.ndarray, config: TrainConfig,
                 epoch: int, steps_per_epoch: int, dev: torch.device,
                 generators: tuple[torch.Generator, torch.Generator], progress: bool
                 ) -> tuple[dict[str, float], float]:
    """One epoch over the exemplars ``order``: the summed loss terms and the last beta.
    ``generators``: the epoch's latent noise and history perturbation."""
    noise, perturbation = generators
    model.train()
    penalty = RulePenalty(config.penalty_weights, config.yield_everywhere)
    penalty = penalty if penalty.active else None
    totals = dict.fromkeys(("loss", "nll_q", "kl", *(("feasibility",) if penalty else ())), 0.0)
    bar = tqdm(range(steps_per_epoch), desc=f"{config.model.model} epoch {epoch + 1}/"
               f"{config.epochs}", unit="batch", disable=not progress, mininterval=1.0)
    for i in bar:
        beta = beta_at(config, epoch * steps_per_epoch + i, steps_per_epoch)
        batch = gather(tensors, order[i * config.batch_size:(i + 1) * config.batch_size], dev)
        batch = perturb(batch, config.perturb_share, perturbation)
        loss, stats = model.loss(batch, beta, noise, penalty)
        if not torch.isfinite(loss):
            raise RuntimeError(f"non-finite training loss at epoch {epoch + 1}, batch {i}: "
                               f"lower the learning rate or the gradient clip")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        totals["loss"] += float(loss.detach())
        for key, value in stats.items():
            totals[key] += value
        bar.set_postfix(loss=f"{totals['loss'] / (i + 1):.2f}", beta=f"{beta:.2f}",
                        refresh=False)
    bar.close()
    return totals, beta


def _train(config: TrainConfig, data_dir: str | Path | list, out: Path,
           device: str | torch.device,
           resume: str | Path | None, progress: bool, threads: int | None,
           init: str | Path | None, recipe: dict | None) -> dict:
    from .dataset import load_exemplars

    dev = resolve_device(device)
    ckpt, threads = _checked_resume(config, out, resume, threads)
    if ckpt is not None and recipe is None:
        recipe = ckpt.get("recipe")  # a resumed stage keeps its record
    start_weights = _checked_init(config, init) if ckpt is None else None
    if start_weights is not None and recipe is None and start_weights.get("recipe"):
        # A fine-tuning outside a recipe drives as its parent does (plan steps, rules).
        recipe = {**start_weights["recipe"], "stage": "fine-tune",
                  "parent_sha256": config.init_sha256}
    if threads is not None:
        torch.set_num_threads(threads)
    if config.epochs < 1 or config.batch_size < 1:
        raise InputError(f"epochs {config.epochs} and batch size {config.batch_size} must be "
                         f"positive")

    dirs = [Path(d) for d in (data_dir if isinstance(data_dir, (list, tuple)) else [data_dir])]
    sets = [load_exemplars(d, progress=progress) for d in dirs]
    lacking = [str(d) for d, ex in zip(dirs, sets) if not ex.meta.get("approaching")]
    if config.model.approach and lacking:
        raise InputError(f"--approach reads the vehicles approaching the study area, and "
                         f"{', '.join(lacking)} did not keep them: regenerate with `inttrajsim "
                         f"generate ... --force`")
    sha = "+".join(ex.meta["parquet_sha256"] for ex in sets)
    if ckpt is not None and ckpt["data_sha256"] != sha:
        raise InputError(f"{resume} was trained on other recordings than "
                         f"{', '.join(map(str, dirs))}: pass the --data it was trained on")
    # A fine-tuning run may add recordings after its parent's, never replace them (its
    # validation, the first recording's, stays the parent's).
    parent_data = start_weights["data_sha256"] if start_weights is not None else None
    other_data = (f"{init} was trained on other recordings than the first of "
                  f"{', '.join(map(str, dirs))}: pass the --data it was trained on first, in "
                  f"its order, then any recordings to add")
    regenerated = (parent_data is not None and sha != parent_data
                   and not sha.startswith(parent_data + "+"))
    if regenerated and len(sets) < len(parent_data.split("+")):
        raise InputError(other_data)
    train_idx, val_idx = _split(config, dirs, sets)
    # Each recording's copy of an array is let go as soon as it is joined: the peak memory of
    # several recordings stays near their joined size.
    arrays = sets[0].arrays if len(sets) == 1 else {
        k: np.concatenate([ex.arrays.pop(k) for ex in sets]) for k in list(sets[0].arrays)}
    if config.permissive_foe_repeats > 1:
        chosen = train_idx[permissive_with_foes(arrays, config.model.approach)[train_idx]]
        train_idx = np.concatenate([train_idx,
                                    np.repeat(chosen, config.permissive_foe_repeats - 1)])
    tensors = exemplar_tensors(arrays)

    torch.manual_seed(config.seed)
    model = build_model(config.model).to(dev)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    metrics: list[dict] = []
    if ckpt is not None:
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        metrics = list(ckpt["metrics"])
    elif start_weights is not None:
        # A fine-tuning run that adds the foe or approach branch keeps its fresh weights.
        missing, unexpected = model.load_state_dict(start_weights["state_dict"], strict=False)
        if unexpected or any(not k.startswith(FOE_BRANCH + APPROACH_BRANCH) for k in missing):
            raise InputError(f"{init} does not fit the configuration's architecture "
                             f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    parent_check = None
    if regenerated:  # the same recordings, regenerated, or others?
        parent_check = _same_validation_as_parent(model, start_weights, tensors, val_idx, dev)
        if parent_check is None:
            raise InputError(other_data)
    start = len(metrics)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / CONFIG_NAME, lambda tmp: tmp.write_text(json.dumps({
        "train_config": config.to_dict(), "feature_version": FEATURE_VERSION,
        "data": [str(d) for d in dirs], "data_sha256": sha, "train_exemplars": len(train_idx),
        "val_exemplars": len(val_idx), "device": str(dev), "threads": torch.get_num_threads(),
        "encoder_precision_used": encoder_precision_used(config.model.encoder_precision, dev),
        "torch_version": str(torch.__version__), "code_version": code_version(),
        **({"parent_data_regenerated": parent_check} if parent_check else {})}, indent=1)))

    per_epoch = min(config.exemplars_per_epoch or len(train_idx), len(train_idx))
    steps_per_epoch = math.ceil(per_epoch / config.batch_size)
    for epoch in range(start, config.epochs):
        t0 = time.perf_counter()
        order_gen = _epoch_generator(config.seed, epoch, 0, torch.device("cpu"))
        order = train_idx[torch.randperm(len(train_idx), generator=order_gen)[:per_epoch].numpy()]
        noise = _epoch_generator(config.seed, epoch, 1, dev)
        # Far from the other two offsets, so that no epoch's perturbation shares a seed with
        # another epoch's order or noise.
        perturbation = _epoch_generator(config.seed, epoch, PERTURBATION_SEED_OFFSET, dev)
        for group in optimizer.param_groups:
            group["lr"] = config.learning_rate * config.lr_decay**epoch
        totals, beta = _train_epoch(model, optimizer, tensors, order, config, epoch,
                                    steps_per_epoch, dev, (noise, perturbation), progress)
        train_seconds = time.perf_counter() - t0
        val = open_loop_metrics(model, tensors, val_idx, dev)
        record = {"epoch": epoch + 1, "beta": beta,
                  "lr": config.learning_rate * config.lr_decay**epoch,
                  **{f"train_{k}": v / steps_per_epoch for k, v in totals.items()},
                  **{f"val_{k}": v for k, v in val.items()},
                  "train_exemplars_per_s": per_epoch / train_seconds,
                  "seconds": time.perf_counter() - t0}
        metrics.append(record)
        save_checkpoint(out / LAST_NAME, model, config, sha, epoch + 1, metrics, optimizer,
                        recipe)
        finite = [m["val_nll"] for m in metrics if math.isfinite(m["val_nll"])]
        if not (out / BEST_NAME).exists() or (finite and record["val_nll"] <= min(finite)):
            save_checkpoint(out / BEST_NAME, model, config, sha, epoch + 1, metrics, None, recipe)
        _write_metrics(out / METRICS_NAME, metrics)
        if progress:
            print(f"epoch {epoch + 1}: train loss {record['train_loss']:.2f}, val NLL "
                  f"{val['nll']:.2f}, ADE {val['ade']:.3f} m, FDE {val['fde']:.3f} m, "
                  f"minADE_25 {val['min_ade_25']:.3f} m ({record['seconds']:.0f} s)")
    return metrics[-1] if metrics else {}
