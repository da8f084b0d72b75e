"""Robustness of the closed loop at paper scale: the learned drivers over new demands and plans.

    python benchmarks/robustness.py [--seeds 101-110] [--plans paper,long_cycle]
        [--drivers inttrajsim,earlier] [--workers 2] [--out /tmp/robustness]

Every (driver, seed, plan) runs as `inttrajsim simulate --scale paper` would: through
:func:`inttrajsim.pipeline.run_rollout`, whose child process reports a crash of SUMO as one
error instead of taking this script down. The seeds default to ten the project never
evaluated on (the README's tables use 42). Prints one line per rollout (outcome, vehicles,
wall time), then crashes (goal: 0), other failures and rollouts per minute. ``--workers``
rollouts run at once, each in its own process (one per core: libsumo holds one simulation per
process); ONNX Runtime and torch use one thread each.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from inttrajsim.errors import SimulationCrashed  # noqa: E402
from inttrajsim.pipeline import run_rollout  # noqa: E402

CHECKPOINTS = {name: f"results/paper/checkpoints/{name}/best.pt"
               for name in ("inttrajsim", "earlier")}


def seed_range(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def one(job: tuple[str, int, str], out: Path) -> dict:
    driver, seed, plan = job
    folder = out / f"{driver}-seed{seed}-{plan}"
    start = time.perf_counter()
    try:
        run_rollout(folder, driver, CHECKPOINTS[driver], "paper", seed, plan=plan,
                    progress=False)
        vehicles = json.loads((folder / "recording.json").read_text())["vehicles"]
        outcome = (f"ok: {vehicles['inserted']} inserted, {len(vehicles['completed'])} "
                   f"completed, " + ", ".join(f"{k} {len(v)}"
                                              for k, v in vehicles["removed"].items()))
        status = "ok"
    except SimulationCrashed as exc:
        status, outcome = "crash", str(exc)
    except Exception as exc:  # reported and counted; the other rollouts go on
        status, outcome = "failed", f"{type(exc).__name__}: {exc}"
    seconds = time.perf_counter() - start
    print(f"{driver:10s} seed {seed:4d} plan {plan:16s} {seconds:6.1f} s  {outcome}", flush=True)
    return {"driver": driver, "seed": seed, "plan": plan, "status": status, "seconds": seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="101-110", help="a seed or a range LO-HI")
    parser.add_argument("--plans", default="paper,long_cycle")
    parser.add_argument("--drivers", default="inttrajsim,earlier")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="/tmp/inttrajsim-robustness")
    args = parser.parse_args()
    jobs = [(d, s, p) for s in seed_range(args.seeds) for p in args.plans.split(",")
            for d in args.drivers.split(",")]
    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        results = list(pool.map(lambda job: one(job, Path(args.out)), jobs))
    minutes = (time.perf_counter() - start) / 60
    count = {k: sum(r["status"] == k for r in results) for k in ("ok", "crash", "failed")}
    print(f"{len(results)} rollouts ({args.drivers} x seeds {args.seeds} x plans {args.plans}, "
          f"{args.workers} at a time): {count['ok']} ok, {count['crash']} crashes, "
          f"{count['failed']} other failures; {len(results) / minutes:.2f} rollouts per minute "
          f"({minutes:.1f} min)")


if __name__ == "__main__":
    main()
