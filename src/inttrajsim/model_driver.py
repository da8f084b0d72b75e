"""The learned driver of the closed loop: a trained model behind the Driver interface.

The closed loop (:mod:`.closed_loop`) calls :meth:`ModelDriver.predict` every step with the
live scene: every vehicle inside the study area with its last :attr:`history_steps` positions
there (NaN before it entered, i.e. exactly the Recording's view that training saw), its heading,
movement code, the signal state string, and which vehicles the driver moves. The driver
map-matches the current positions (as the Recording's annotation does), tracks each vehicle's
signal link from step to step (:func:`.features.carry_links`: the loop shows it every step of
every scene, from each vehicle's entry), builds the features of the controlled vehicles with the
same builder as training, and returns the first step of the predicted future: the most likely
mode's mean, or with ``sample`` a draw from the mixture.

The whole inference step (scene encoder, prior, mode choice, one GRU step) runs in ONNX Runtime
(:class:`OnnxFirstStep`): the checkpoint's own PyTorch methods, exported once, at the driver's
first prediction, in float32 like all inference. A loop step predicts about ten vehicles; at such batch
sizes PyTorch's per-call costs (oneDNN LSTM set-up, module dispatch) outweigh the arithmetic,
and ONNX Runtime runs the same graph about twice as fast. Sampling takes its random numbers as
inputs (:meth:`.models.LatentDecoder.sample_from_noise`), drawn from the driver's seeded
generator.
"""

from __future__ import annotations

import hashlib
import io
import threading
import time
import warnings
from functools import cached_property
from pathlib import Path

import numpy as np
import onnxruntime
import torch

from .closed_loop import LiveScene
from .errors import InputError
from .features import (WINDOW, FeatureMap, Features, Scene, build_features, carry_links,
                       feature_shapes, observed_links)
from .intersection_map import IntersectionMap
from .scenario import STEP_LENGTH
from .models import TrajectoryModel
from .train import load_checkpoint


_EXPORT_LOCK = threading.Lock()


class _FirstStep(torch.nn.Module):
    """Features (and, to sample, the noise) -> the first predicted step (B, 2), for the export."""

    def __init__(self, model: TrajectoryModel, sample: bool) -> None:
        super().__init__()
        self.model, self.sample = model, sample

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        n = len(Features.names())
        batch = dict(zip(Features.names(), inputs[:n]))
        if self.sample:
            uniform, normal = inputs[n:]
            return self.model.sample_from_noise(batch, uniform, normal)[:, 0]
        return self.model.most_likely(batch, steps=1)[:, 0]


class OnnxFirstStep:
    """A model's first predicted step, most likely mode or sampled, exported to ONNX and run by
    ONNX Runtime with ``threads`` intra-op threads (float32, the batch dimension dynamic)."""

    def __init__(self, model: TrajectoryModel, sample: bool, threads: int) -> None:
        names = [*Features.names(), *(("uniform", "normal") if sample else ())]
        shapes = [*feature_shapes().values(), *((((), np.float32), ((1, 2), np.float32))
                                                 if sample else ())]
        example = tuple(torch.from_numpy(np.zeros((2, *shape), dtype)) for shape, dtype in shapes)
        graph = io.BytesIO()
        was_training = model.training
        model.eval()
        # torch's exporter keeps global state: one export at a time in a process (threaded
        # callers such as the benchmark scripts make drivers side by side).
        with _EXPORT_LOCK, torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(_FirstStep(model, sample), example, graph, dynamo=False,
                              input_names=names, output_names=["step"],
                              dynamic_axes={name: {0: "batch"} for name in names})
        model.train(was_training)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(graph.getvalue(), options,
                                                    providers=["CPUExecutionProvider"])
        # The exporter drops the inputs a model does not use (the earlier model: the lanes).
        self.inputs = tuple(i.name for i in self.session.get_inputs())

    def __call__(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """The first step (B, 2) float32 relative to each actor's position, from the feature
        arrays (and ``uniform`` (B,), ``normal`` (B, 1, 2) to sample)."""
        feed = {name: np.ascontiguousarray(arrays[name]) for name in self.inputs}
        return self.session.run(None, feed)[0]


#: Rules a learned driver may apply to the model's output, each a named option that the
#: rollout's sidecar reports (``driver_settings.rules``); the model without any is always
#: reported too. ``hold_at_red``: the rule of the authors' follow-up code (the Enactor
#: repository): at a red or yellow link, a predicted speed below :data:`HOLD_SPEED` holds the
#: car still. ``no_reverse``: the backward component of a step, along the route's direction
#: at the vehicle, is dropped (the vehicle stands instead of reversing).
RULES = ("hold_at_red", "no_reverse")
#: Speed (m/s) below which ``hold_at_red`` holds a car still.
HOLD_SPEED = 1.0


class ModelDriver:
    """Drives the controlled vehicles with the model of a checkpoint (``best.pt``)."""

    history_steps = WINDOW
    moves_vehicles = True

    def __init__(self, checkpoint: str | Path, imap: IntersectionMap, name: str,
                 sample: bool = False, seed: int = 0, rules: tuple[str, ...] = ()) -> None:
        unknown = sorted(set(rules) - set(RULES))
        if unknown:
            raise InputError(f"unknown driver rule {', '.join(unknown)}: use "
                             f"{', '.join(RULES)} (or none)")
        self.rules = tuple(sorted(set(rules)))
        self.model, ckpt = load_checkpoint(checkpoint, expected_model=name)
        self._threads = torch.get_num_threads()
        self.name = name
        self.checkpoint_sha256 = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
        self.imap, self.fmap = imap, FeatureMap.from_map(imap)
        self.sample = sample
        self.rng = np.random.default_rng(seed)
        #: What, besides the checkpoint, decides this driver's predictions (in the sidecar: a
        #: rollout made otherwise is not kept for this one).
        self.settings = {"sample": sample, "seed": seed,
                         "inference": f"onnxruntime {onnxruntime.__version__} float32",
                         **({"rules": list(self.rules)} if self.rules else {})}
        self._links: dict[str, tuple[int, bool]] = {}
        #: Seconds spent building features and running the model (the closed-loop benchmark).
        self.timing_s = {"features": 0.0, "model": 0.0}

    @cached_property
    def first_step(self) -> OnnxFirstStep:
        """The exported inference graph, made at the first prediction: a driver made only to
        check its checkpoint and settings (the parent of a watched rollout) exports nothing."""
        return OnnxFirstStep(self.model, self.sample, threads=self._threads)

    def features(self, scene: LiveScene) -> tuple[Features, np.ndarray]:
        """Track the links of every scene vehicle one step on; the controlled ones' features.

        Returns the features and the current positions (n_controlled, 2) of the controlled
        vehicles, in the scene's order.
        """
        history = np.asarray(scene.history, dtype=np.float64)
        valid = np.isfinite(history).all(axis=-1)
        positions = np.where(valid[..., None], history, 0.0)
        movement = scene.movement
        current = positions[:, -1]
        match = self.imap.match(current, scene.heading, movement)
        observed, on_exit = observed_links(self.fmap, match.lane_index, match.in_junction,
                                           movement)
        previous = [self._links.get(v, (-1, False)) for v in scene.vehicle_ids]
        link, reached = carry_links(observed, on_exit,
                                    np.array([p[0] for p in previous], dtype=np.int64),
                                    np.array([p[1] for p in previous], dtype=bool))
        # Vehicles that left the scene are forgotten: a vehicle is in every scene until it leaves.
        self._links = {v: (int(k), bool(r)) for v, k, r in zip(scene.vehicle_ids, link, reached)}
        actors = np.flatnonzero(scene.controlled)
        live = Scene.single(positions, valid, movement, link, reached, scene.signal_state)
        self._actor_signal = np.array([scene.signal_state[k] if k >= 0 and not r else ""
                                       for k, r in zip(link[actors], reached[actors])])
        return build_features(self.fmap, live, actors), current[actors]

    def predict(self, scene: LiveScene) -> np.ndarray:
        """Next positions (n_controlled, 2) of the controlled vehicles."""
        start = time.perf_counter()
        feats, current = self.features(scene)
        built = time.perf_counter()
        self.timing_s["features"] += built - start
        if len(current) == 0:
            return np.empty((0, 2))
        arrays = feats.arrays()
        if self.sample:
            arrays["uniform"] = self.rng.random(len(current), dtype=np.float32)
            arrays["normal"] = self.rng.standard_normal((len(current), 1, 2), dtype=np.float32)
        step = self.first_step(arrays).astype(np.float64)
        if self.rules:
            step = self._apply_rules(step, current, scene.movement[scene.controlled])
        self.timing_s["model"] += time.perf_counter() - built
        return current + step

    def _apply_rules(self, step: np.ndarray, current: np.ndarray, movement: np.ndarray
                     ) -> np.ndarray:
        """The named rules (:data:`RULES`) on the model's predicted steps."""
        step = step.copy()
        if "no_reverse" in self.rules:
            _, forward = self.imap.route_projection(current, movement)
            along = np.einsum("ij,ij->i", step, forward)
            step -= np.minimum(along, 0.0)[:, None] * forward
        if "hold_at_red" in self.rules:
            slow = np.hypot(step[:, 0], step[:, 1]) < HOLD_SPEED * STEP_LENGTH
            step[slow & np.isin(self._actor_signal, ("r", "y"))] = 0.0
        return step
