"""Benchmark of feature building and training: exemplars per second on this machine.

    python benchmarks/train.py [--data data/paper/train] [--device auto|cpu|cuda] [--steps 40]

1. Features: the one builder over the whole training recording (every step, in memory; the
   cached path adds writing ~2.7 GB of .npy files). Goal: under 2 minutes for the 6 h
   recording on 2 cores.
2. Training: optimizer steps of each model at the paper scale's batch size on exemplars of
   that recording, after a warm-up. Goal: above 3,000 exemplars/s on 2 cores.
3. Inference: all 25 modes (validation and open-loop evaluation) and the closed loop's call,
   the first step of the most likely mode of 10 actors at once, in PyTorch and as the loop runs
   it, the exported graph in ONNX Runtime.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

from inttrajsim.dataset import recording_exemplars
from inttrajsim.open_loop import exemplar_tensors, gather
from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.model_driver import OnnxPlan
from inttrajsim.models import MODELS, build_model
from inttrajsim.recording import read_recording
from inttrajsim.checkpoint import default_config, resolve_device

#: Actors per call in the closed-loop timing: about the vehicles a model drives at once
#: (9 on average in the paper-scale IntTrajSim rollout).
LOOP_ACTORS = 10
#: Repetitions of the closed-loop call.
LOOP_CALLS = 200


def bench_features(data: str) -> dict[str, np.ndarray]:
    recording = read_recording(data)
    frame = recording.frame
    imap = IntersectionMap()
    start = time.perf_counter()
    ex = recording_exemplars(recording, imap)
    wall = time.perf_counter() - start
    print(f"features: {len(frame):,} rows -> {len(ex):,} exemplars in {wall:.1f} s | "
          f"{len(ex) / wall:,.0f} exemplars/s")
    return ex.arrays


def bench_model(name: str, tensors: dict, device: torch.device, steps: int) -> None:
    config = default_config(name, "paper")
    torch.manual_seed(0)
    model = build_model(config.model).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    rng = np.random.default_rng(0)
    n = len(tensors["history"])
    warmup = 5

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    for i in range(warmup + steps):
        if i == warmup:
            sync()
            start = time.perf_counter()
        batch = gather(tensors, rng.integers(0, n, config.batch_size), device)
        loss, _ = model.loss(batch, beta=1.0)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
    sync()
    train_rate = steps * config.batch_size / (time.perf_counter() - start)

    model.eval()
    with torch.no_grad():
        batch = gather(tensors, rng.integers(0, n, 1024), device)
        model.mixture(batch)
        sync()
        start = time.perf_counter()
        model.mixture(batch)
        sync()
        modes_rate = 1024 / (time.perf_counter() - start)
        loop = gather(tensors, rng.integers(0, n, LOOP_ACTORS), device)
        torch_ms = _per_call_ms(lambda: model.most_likely(loop, steps=1), sync)
    graph = OnnxPlan(model.cpu(), None, threads=torch.get_num_threads())
    arrays = {k: v.cpu().numpy() for k, v in loop.items()}
    onnx_ms = _per_call_ms(lambda: graph(arrays), sync)
    print(f"{name}: training {train_rate:,.0f} exemplars/s (batch {config.batch_size}, "
          f"{steps} steps) | all 25 modes {modes_rate:,.0f} exemplars/s | closed-loop call "
          f"({LOOP_ACTORS} actors, first step of the most likely mode) PyTorch {torch_ms:.2f} ms, "
          f"ONNX Runtime {onnx_ms:.2f} ms")


def _per_call_ms(call: Callable[[], object], sync: Callable[[], None]) -> float:
    """Milliseconds per call, after one warm-up call."""
    call()
    start = time.perf_counter()
    for _ in range(LOOP_CALLS):
        call()
    sync()
    return (time.perf_counter() - start) / LOOP_CALLS * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/paper/train", help="training recording")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--steps", type=int, default=40, help="timed optimizer steps per model")
    args = parser.parse_args()
    device = resolve_device(args.device)
    print(f"device {device}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    tensors = exemplar_tensors(bench_features(args.data))
    for name in MODELS:
        bench_model(name, tensors, device, args.steps)


if __name__ == "__main__":
    main()
