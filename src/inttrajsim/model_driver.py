"""The learned driver of the closed loop: a trained model behind the Driver interface.

The closed loop (:mod:`.closed_loop`) calls :meth:`ModelDriver.predict` every step with the
live scene: every vehicle inside the study area with its last :attr:`history_steps` positions
there (NaN before it entered, i.e. exactly the Recording's view that training saw), its heading,
movement code, the signal state string, and which vehicles the driver moves. The driver
map-matches the current positions (as the Recording's annotation does), tracks each vehicle's
signal link from step to step (:func:`.links.carry_links`: the loop shows it every step of
every scene, from each vehicle's entry), builds the features of the controlled vehicles with the
same builder as training, and returns the first step of the predicted future: the most likely
mode's mean, or with ``sample`` the mean of a mode drawn from the prior (:class:`Sampling`). With ``replan_steps`` N > 1 a vehicle
drives the steps of each plan up to the next replanning step before the model plans for it
again (docs/DESIGN.md section 7, "Executing a plan"): replanning every step, the paper's loop,
drives the first step of each plan only, and the first step of a plan never brakes or
accelerates by much (a change of speed that SUMO's drivers make at an unpredictable step is,
from any one step, most likely a step or more away), so the deceleration that every plan holds
is never driven. The replanning steps are the multiples of N, shared by every vehicle: there
all driven vehicles plan in one batch, and a vehicle taken over in between plans at once and
drives the first steps of that plan up to the next replanning step (its first plan is 1 to N
steps long, every later one N). Features are built only for the vehicles that plan, at the
steps where one does; the links of every scene vehicle are tracked for every step, the steps
between two replanning steps in one pass at the second (the same links as step by step).

The whole inference step (scene encoder, prior, mode choice, N GRU steps) runs in ONNX Runtime
(:class:`OnnxPlan`): the checkpoint's own PyTorch methods, exported once, at the driver's
first prediction, in float32 like all inference, on ONNX Runtime's CPU execution provider with
one intra-op thread (:data:`INFERENCE_THREADS`). A replanning step predicts a few to a few tens
of vehicles; at such batch sizes PyTorch's per-call costs (oneDNN LSTM set-up, module dispatch)
outweigh the arithmetic, and ONNX Runtime runs the same graph about twice as fast. Its fixed
cost per call (about 0.55 ms at batch 1, most of it the LSTMs' per-step cost) is why the
vehicles plan together; a call in which no row shows a foe, most calls on the shipped demands,
runs the graph without the foe encoder (:func:`_without_foes`, the same numbers). No
GPU provider is wired in: a CUDA path is untested on hardware. Sampling takes its random
numbers as inputs (one uniform per planning vehicle, :meth:`.models.LatentDecoder.sample_mode`),
drawn from the driver's seeded generator in the order of the scene's vehicles.
"""

from __future__ import annotations

import hashlib
import io
import math
import threading
import time
import warnings
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch

from .driver_base import LiveScene
from .errors import InputError
from .features import WINDOW, FeatureMap, Features, Scene, build_features, feature_shapes
from .intersection_map import IntersectionMap
from .links import NO_LINK_CODE, LinkRule, track_links_over
from .constants import STEP_LENGTH, SUMO_DECEL
from .models import TrajectoryModel
from .checkpoint import load_checkpoint
from .safety import GiveWay, KeepClear, approach_codes


_EXPORT_LOCK = threading.Lock()
#: ONNX Runtime's intra-op threads for the loop's model calls: one. The loop's batches (a few
#: to a few tens of vehicles) are too small to split; on the 2-core machine two threads took
#: about twice the CPU time for the same call at every batch size from 1 to 50, and the sweep's
#: workers each have one core (docs/benchmarks.md).
INFERENCE_THREADS = 1
#: Most scenes whose link tracking waits for the next step that needs the links (a replanning
#: step): they are then tracked in one pass (:meth:`ModelDriver._track_links`).
_PENDING_SCENES = 20


@dataclass(frozen=True)
class Sampling:
    """How a sampling driver draws: each vehicle's mode, at each of its plans, from
    p(z|x)^(1/temperature) over the ``top_k`` most likely modes (None: all 25), and it drives
    that mode's mean (:meth:`.models.LatentDecoder.sample_mode`)."""

    temperature: float = 1.0
    top_k: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise InputError(f"sampling temperature {self.temperature!r} is not a positive "
                             f"number: pass one > 0 (1: the model's own prior)")
        if self.top_k is not None and (isinstance(self.top_k, bool) or self.top_k < 1):
            raise InputError(f"sampling top_k {self.top_k!r} is not a positive whole number "
                             f"(or None: every mode)")

    def to_json(self) -> dict:
        return {"draw": "mode per vehicle per plan", "temperature": self.temperature,
                "top_k": self.top_k}


#: The sampling of ``--sample``: the model's prior over its 3 most likely modes at temperature
#: 0.5. Chosen on the validation demands only (seeds 7, 8, 12 repetitions each;
#: benchmarks/sampling.py, docs/loop.md "Sampled rollouts"): at temperature 1 the draws of
#: less likely modes left queue start-ups standing short of the stop bar on green (11 of
#: 24,960 vehicles; SUMO and temperature 0.5: 0), with the rest alike.
SAMPLING = Sampling(temperature=0.5, top_k=3)


class _Plan(torch.nn.Module):
    """Features (and, to sample, the uniform draw of each mode) -> the first ``steps``
    predicted positions (B, steps, 2), for the export."""

    def __init__(self, model: TrajectoryModel, sampling: Sampling | None, steps: int) -> None:
        super().__init__()
        self.model, self.sampling, self.steps = model, sampling, steps

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        n = len(Features.names())
        batch = dict(zip(Features.names(), inputs[:n]))
        if self.sampling is not None:
            return self.model.sample_mode(batch, inputs[n], self.steps,
                                          self.sampling.temperature, self.sampling.top_k)
        return self.model.most_likely(batch, steps=self.steps)


def _pruned(proto: onnx.ModelProto) -> bytes:
    """``proto`` without the nodes, initializers and inputs that its outputs do not need (ONNX
    Runtime would run such nodes all the same), serialised."""
    graph = proto.graph
    while True:
        read = {name for node in graph.node for name in node.input}
        read.update(out.name for out in graph.output)
        dead = [node for node in graph.node if not read.intersection(node.output)]
        if not dead:
            break
        for node in dead:
            graph.node.remove(node)
    for field in (graph.initializer, graph.input):
        for unused in [item for item in field if item.name not in read]:
            field.remove(unused)
    return proto.SerializeToString()


def _without_zero_states(proto: onnx.ModelProto) -> None:
    """Leave each LSTM's all-zero initial state out (in place): ONNX's LSTM then starts from
    zeros itself (the same numbers), and the nodes that built the zeros from the batch size
    (five per LSTM) fall away in :func:`_pruned`, each a fixed cost in every loop call."""
    made_by = {out: node for node in proto.graph.node for out in node.output}
    for node in proto.graph.node:
        if node.op_type != "LSTM":
            continue
        for i in (5, 6):  # initial_h, initial_c
            source = made_by.get(node.input[i]) if i < len(node.input) else None
            if source is not None and source.op_type == "ConstantOfShape" and all(
                    not onnx.numpy_helper.to_array(a.t).any() for a in source.attribute):
                node.input[i] = ""


def _without_foes(proto: onnx.ModelProto) -> None:
    """The graph for a batch in which no row shows a foe (in place): the foe projection's
    output is then its bias (the foe encoder embeds empty slots as zeros, and W 0 + b is b
    exactly), so the node that adds it reads the bias instead, and the foe encoder with its
    20-step LSTM falls away in :func:`_pruned`."""
    graph = proto.graph
    projection = [node for node in graph.node if node.name.startswith("/foe_projection/")]
    if [node.op_type for node in projection] != ["Gemm"] or len(projection[0].input) != 3:
        raise RuntimeError("the exported graph's foe projection is not one Gemm with a bias: "
                           "the foe-free graph cannot be cut from it")
    output, bias = projection[0].output[0], projection[0].input[2]
    for node in graph.node:
        node.input[:] = [bias if name == output else name for name in node.input]


def _graphs(model: TrajectoryModel, sampling: Sampling | None, steps: int
            ) -> dict[bool, bytes]:
    """The plan's ONNX graph (key False) and, for a model that reads foes, the graph without
    the foe encoder (key True, :func:`_without_foes`), from one export."""
    names = [*Features.names(), *(("uniform",) if sampling else ())]
    shapes = [*feature_shapes().values(), *((((), np.float32),) if sampling else ())]
    example = tuple(torch.from_numpy(np.zeros((2, *shape), dtype)) for shape, dtype in shapes)
    buffer = io.BytesIO()
    was_training = model.training
    model.eval()
    # torch's exporter keeps global state: one export at a time in a process (threaded
    # callers such as the benchmark scripts make drivers side by side).
    with _EXPORT_LOCK, torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(_Plan(model, sampling, steps), example, buffer, dynamo=False,
                          input_names=names, output_names=["plan"],
                          dynamic_axes={name: {0: "batch"} for name in names})
    model.train(was_training)
    exported = onnx.load_from_string(buffer.getvalue())
    _without_zero_states(exported)
    graphs = {False: _pruned(exported)}  # pruning leaves the foe encoder: the outputs read it
    if model.config.foes:
        _without_foes(exported)
        graphs[True] = _pruned(exported)
    return graphs


class OnnxPlan:
    """A model's first ``steps`` predicted positions, most likely mode or a sampled mode's
    (``sampling``), exported to ONNX and run by ONNX Runtime with ``threads`` intra-op threads
    (float32, the batch dimension dynamic). A call in which no row shows a foe runs the graph
    without the foe encoder (:func:`_graphs`): the same numbers, its LSTM's 20 steps saved."""

    def __init__(self, model: TrajectoryModel, sampling: Sampling | None, threads: int,
                 steps: int = 1) -> None:
        options = onnxruntime.SessionOptions()
        # Every graph optimisation (constant folding, node fusions; ONNX Runtime's default,
        # named on purpose: at the loop's batch sizes the levels measured within noise of each
        # other, ORT_ENABLE_BASIC once 1.5x slower, and their plans differ by at most 1e-6 m),
        # one graph node at a time.
        options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.sessions = {skip: onnxruntime.InferenceSession(graph, options,
                                                            providers=["CPUExecutionProvider"])
                         for skip, graph in _graphs(model, sampling, steps).items()}
        # The exporter drops the inputs a model does not use (the earlier model: the lanes).
        self.inputs = {skip: tuple(i.name for i in session.get_inputs())
                       for skip, session in self.sessions.items()}

    def __call__(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """The planned positions (B, steps, 2) float32 relative to each actor's position, from
        the feature arrays (and ``uniform`` (B,) in [0, 1) to sample)."""
        skip = True in self.sessions and not arrays["foe_mask"].any()
        feed = {name: np.ascontiguousarray(arrays[name]) for name in self.inputs[skip]}
        return self.sessions[skip].run(None, feed)[0]


def _actor_signal(link: np.ndarray, reached_exit: np.ndarray, state: str) -> np.ndarray:
    """The signal state character each vehicle's link shows, "" where it has none (no link
    known yet, or on its exit lane)."""
    return np.array([state[k] if k >= 0 and not r else "" for k, r in zip(link, reached_exit)])


#: Rules a learned driver may apply to the model's output, each a named option that the
#: rollout's sidecar reports (``driver_settings.rules``); the model without any is always
#: reported too. ``hold_at_red``: the rule of the authors' follow-up code (the Enactor
#: repository): at a red or yellow link, a predicted speed below :data:`HOLD_SPEED` holds the
#: car still. ``no_reverse``: the backward component of a step, along the route's direction
#: at the vehicle, is dropped (the vehicle stands instead of reversing). ``decel_limit``: a
#: step may not be slower than the vehicle's last one by more than
#: :data:`.constants.SUMO_DECEL` per second (a shorter step is lengthened to that speed along
#: its own direction, along the route where it has none): the braking capability SUMO gives
#: the same cars. ``keep_clear``: the safety layer of :mod:`.safety`, applied after the others:
#: a step that would put the vehicle's footprint into another's is shortened. ``give_way``:
#: :class:`.safety.GiveWay`, applied before ``keep_clear``: a car is held short of a conflict in
#: the junction where a car with the right of way would arrive before it has cleared it.
RULES = ("decel_limit", "give_way", "hold_at_red", "keep_clear", "no_reverse")
#: The rules' behaviour, in the sidecar's driver settings and a sweep's key, so that a rollout
#: driven under older rules is not kept: 2 when ``give_way`` came and ``keep_clear`` began to
#: keep a car clear of a turning car of its approach.
RULES_VERSION = 2
#: Speed (m/s) below which ``hold_at_red`` holds a car still.
HOLD_SPEED = 1.0
#: Most steps of a plan a learned driver may drive before it plans again: the horizon.
MAX_REPLAN_STEPS = 20
#: How plans of more than one step are scheduled (docs/loop.md, "Planning in batches"): in a
#: rollout's settings and a sweep's key, so that a rollout planned otherwise is not kept.
PLANNING = "shared steps"


def check_replan_steps(replan_steps: int) -> None:
    """:class:`InputError` unless 1 <= ``replan_steps`` <= :data:`MAX_REPLAN_STEPS`."""
    if isinstance(replan_steps, bool) or not isinstance(replan_steps, int) or not (
            1 <= replan_steps <= MAX_REPLAN_STEPS):
        raise InputError(f"replan steps {replan_steps!r} is not a whole number from 1 (plan "
                         f"every step, the paper's loop) to {MAX_REPLAN_STEPS} (the 2 s horizon)")


class ModelDriver:
    """Drives the controlled vehicles with the model of a checkpoint (``best.pt``)."""

    history_steps = WINDOW
    moves_vehicles = True

    def __init__(self, checkpoint: str | Path, imap: IntersectionMap, name: str,
                 sample: bool = False, seed: int = 0, rules: tuple[str, ...] | None = None,
                 replan_steps: int | None = None, sampling: Sampling = SAMPLING) -> None:
        """``rules`` and ``replan_steps``: None drives the checkpoint as its recipe records
        (:meth:`.recipe.Recipe.record`; a checkpoint without a record plans every step).
        ``sample``: draw each plan's mode as ``sampling`` says, with the generator of
        ``seed``."""
        self.model, ckpt = load_checkpoint(checkpoint, expected_model=name)
        #: How the checkpoint's recipe drives it, as recorded at training.
        self.recipe = ckpt.get("recipe") or {}
        if replan_steps is None:
            replan_steps = self.recipe.get("replan_steps", 1)
        if rules is None:
            rules = tuple(self.recipe.get("rules", ()))
        unknown = sorted(set(rules) - set(RULES))
        if unknown:
            raise InputError(f"unknown driver rule {', '.join(unknown)}: use "
                             f"{', '.join(RULES)} (or none)")
        if len(set(rules)) != len(rules):
            raise InputError(f"rules {' '.join(rules)} repeat one: name each once")
        check_replan_steps(replan_steps)
        self.replan_steps = replan_steps
        self.rules = tuple(sorted(set(rules)))
        self.keep_clear = (KeepClear(approach_codes(imap)) if "keep_clear" in self.rules
                           else None)
        self.give_way = GiveWay(imap) if "give_way" in self.rules else None
        self.checkpoint = str(checkpoint)
        self.name = name
        self.checkpoint_sha256 = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
        self.imap, self.fmap = imap, FeatureMap.from_map(imap)
        #: The loop shows this driver the vehicles approaching the study area (LiveScene).
        self.reads_approaching = self.model.config.approach
        self.link_rule = LinkRule.from_map(imap)
        #: How the driver samples (None: it drives the most likely mode).
        self.sampling = sampling if sample else None
        self.rng = np.random.default_rng(seed)
        #: What, besides the checkpoint, decides this driver's predictions (in the sidecar: a
        #: rollout made otherwise is not kept for this one).
        self.settings = {"sample": sample, "seed": seed,
                         **({"sampling": sampling.to_json()} if sample else {}),
                         "inference": f"onnxruntime {onnxruntime.__version__} float32",
                         **({"rules": list(self.rules), "rules_version": RULES_VERSION}
                            if self.rules else {}),
                         **({"replan_steps": replan_steps, "planning": PLANNING}
                            if replan_steps != 1 else {})}
        #: Each scene vehicle's link state, ``2 * link + reached_exit``
        #: (:func:`.links.track_links`), as of the last scene tracked; the scenes since then,
        #: not yet tracked: ids, current positions, headings, movements.
        self._links: dict[str, int] = {}
        self._pending: list[tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]] = []
        #: Each controlled vehicle's last plan: the step it was made at and its steps (N, 2).
        self._plans: dict[str, tuple[int, list[list[float]]]] = {}
        #: Wall seconds spent building features and running the model (the closed-loop
        #: benchmark).
        self.timing_s = {"features": 0.0, "model": 0.0}

    @property
    def sample(self) -> bool:
        """Whether the driver samples its modes."""
        return self.sampling is not None

    @cached_property
    def plan(self) -> OnnxPlan:
        """The exported inference graph, made at the first prediction: a driver made only to
        check its checkpoint and settings (the parent of a watched rollout) exports nothing."""
        return OnnxPlan(self.model, self.sampling, threads=INFERENCE_THREADS,
                        steps=self.replan_steps)

    @staticmethod
    def _positions(scene: LiveScene) -> tuple[np.ndarray, np.ndarray]:
        """The scene's positions (NaN as 0) and their validity, as the feature builder takes
        them (:class:`.features.Scene`)."""
        history = np.asarray(scene.history, dtype=np.float64)
        valid = np.isfinite(history).all(axis=-1)
        return np.where(valid[..., None], history, 0.0), valid

    def _remember(self, scene: LiveScene) -> np.ndarray:
        """Queue the scene for link tracking (copies: a caller may change its arrays in place
        after the step, the exam does); its current positions (NaN as 0, as
        :meth:`_positions` has them)."""
        last = np.asarray(scene.history, dtype=np.float64)[:, -1]
        current = (last.copy() if np.isfinite(last).all()
                   else np.where(np.isfinite(last).all(axis=-1)[:, None], last, 0.0))
        self._pending.append((tuple(scene.vehicle_ids), current,
                              np.array(scene.heading, dtype=np.float64),
                              np.array(scene.movement, dtype=np.int64)))
        return current

    def _track_links(self, scene: LiveScene | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Track the links of the vehicles of every queued scene (and of ``scene``), scene
        after scene, as if each had been tracked at its own step: each vehicle's link and
        whether it has reached its exit lane, of the last scene's vehicles. The links are
        needed only where a vehicle plans (and by ``hold_at_red``), so the scenes in between
        wait and are matched in one pass (:func:`.links.track_links_over`)."""
        if scene is not None:
            self._remember(scene)
        pending, self._pending = self._pending, []
        index: dict[str, int] = {}
        add = index.setdefault
        vehicle = np.fromiter((add(v, len(index)) for ids, *_ in pending for v in ids), np.int64)
        bounds = np.cumsum([0, *(len(ids) for ids, *_ in pending)])
        get = self._links.get
        state = np.fromiter((get(v, NO_LINK_CODE) for v in index), np.int64, len(index))
        # (a vehicle not in the last scene tracked starts from NO_LINK_CODE: it is new there)
        link, reached, code = track_links_over(
            self.link_rule, self.imap, np.concatenate([p[1] for p in pending]),
            np.concatenate([p[2] for p in pending]), np.concatenate([p[3] for p in pending]),
            vehicle, bounds, state, np.ones(len(index), dtype=bool))
        # Vehicles that left the scene are forgotten: a vehicle is in every scene until it leaves.
        last = bounds[-2]
        self._links = dict(zip(pending[-1][0], code[last:].tolist()))
        return link[last:], reached[last:]

    def features(self, scene: LiveScene, replanned: np.ndarray | None = None
                 ) -> tuple[Features, np.ndarray]:
        """Track the links of every scene vehicle one step on; the features of the controlled
        ones (of those of them where ``replanned``, a mask over the controlled vehicles, is
        true: the ones the model predicts for this step).

        Returns the features and the current positions (n_controlled, 2) of the controlled
        vehicles, in the scene's order.
        """
        link, reached = self._track_links(scene)
        positions, valid = self._positions(scene)
        live = Scene.single(positions, valid, scene.movement, link, reached, scene.signal_state,
                            scene.approaching)
        actors = np.flatnonzero(scene.controlled)
        chosen = actors if replanned is None else actors[replanned]
        return build_features(self.fmap, live, chosen), live.positions[actors, -1]

    def predict(self, scene: LiveScene) -> np.ndarray:
        """Next positions (n_controlled, 2) of the controlled vehicles.

        The model plans the next :attr:`replan_steps` steps of every controlled vehicle that
        has no step of its last plan left, all of them in one batch; each vehicle drives the
        next step of its plan (one step: the paper's loop, replanning every step). The scene's
        links are tracked for every step (the steps since the last tracking in one pass, where
        they are needed); features are built only for the vehicles that plan, and only at the
        steps where one does.
        """
        start = time.perf_counter()
        ids = [v for v, c in zip(scene.vehicle_ids, scene.controlled) if c]
        t, n = scene.step, self.replan_steps
        get = self._plans.get
        held = [get(v) for v in ids]  # each vehicle's plan: (step made, its steps), or None
        # Every plan ends at the next replanning step (a multiple of N): there every driven
        # vehicle plans, in one batch; a vehicle taken over in between plans at once and drives
        # its plan's first steps up to that replanning step.
        interval = t // n
        replanned = np.fromiter((p is None or p[0] // n != interval for p in held), bool,
                                len(ids))
        actors = np.asarray(scene.controlled).nonzero()[0]
        current = self._remember(scene)[actors]
        planners = replanned.nonzero()[0]
        if (len(planners) or "hold_at_red" in self.rules or self.give_way is not None
                or len(self._pending) >= _PENDING_SCENES):
            link, reached = self._track_links()
        if len(planners):
            positions, valid = self._positions(scene)
            live = Scene.single(positions, valid, scene.movement, link, reached,
                                scene.signal_state, scene.approaching)
            feats = build_features(self.fmap, live, actors[planners])
        built = time.perf_counter()
        self.timing_s["features"] += built - start
        if len(ids) == 0:
            self._plans = {}
            return np.empty((0, 2))
        if len(planners):
            arrays = feats.arrays()
            if self.sample:
                arrays["uniform"] = self.rng.random(len(planners), dtype=np.float32)
            # Planned positions relative to now -> the step each vehicle drives, one by one
            # (np.diff with a leading 0, in place), held as lists of (x, y).
            planned = self.plan(arrays).astype(np.float64)
            steps = planned.copy()
            steps[:, 1:] -= planned[:, :-1]
            for k, v in zip(planners.tolist(), steps.tolist()):
                held[k] = (t, v)
        # Vehicles no longer driven are forgotten: a driven vehicle is in every scene until it
        # leaves.
        self._plans = dict(zip(ids, held))
        step = np.array([p[1][t - p[0]] for p in held], dtype=np.float64)
        if self.rules:
            if "hold_at_red" in self.rules:
                self._actor_signal = _actor_signal(link[actors], reached[actors],
                                                   scene.signal_state)
            step = self._apply_rules(step, current, np.asarray(scene.history)[
                scene.controlled, -2], scene.movement[scene.controlled])
            if self.give_way is not None:
                step = self.give_way(scene, step, link, reached)
            if self.keep_clear is not None:
                step = self.keep_clear(scene, step)
        self.timing_s["model"] += time.perf_counter() - built
        return current + step

    def _apply_rules(self, step: np.ndarray, current: np.ndarray, previous: np.ndarray,
                     movement: np.ndarray) -> np.ndarray:
        """The named rules (:data:`RULES`) on the model's predicted steps; ``previous``: each
        vehicle's position one step before ``current`` (NaN where it has none)."""
        step = step.copy()
        _, forward = self.imap.route_projection(current, movement)
        if "no_reverse" in self.rules:
            along = np.einsum("ij,ij->i", step, forward)
            step -= np.minimum(along, 0.0)[:, None] * forward
        if "decel_limit" in self.rules:
            shortest = np.hypot(*(current - previous).T) - SUMO_DECEL * STEP_LENGTH**2
            length = np.hypot(step[:, 0], step[:, 1])
            short = np.flatnonzero(np.nan_to_num(shortest) > length)
            direction = np.where((length[short] > 1e-9)[:, None],
                                 step[short] / np.maximum(length[short], 1e-9)[:, None],
                                 forward[short])
            step[short] = direction * shortest[short, None]
        if "hold_at_red" in self.rules:
            slow = np.hypot(step[:, 0], step[:, 1]) < HOLD_SPEED * STEP_LENGTH
            step[slow & np.isin(self._actor_signal, ("r", "y"))] = 0.0
        return step
