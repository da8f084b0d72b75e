"""The sweep's speed-up: the same rollouts on the local Dask cluster and one after another.

    python benchmarks/sweep.py [--driver inttrajsim] [--seeds 101 ... 108] [--duration 600]
        [--workers 2] [--repeat 1] [--only-ceiling]

The default driver is the recommended one (``inttrajsim``: the recommended recipe's checkpoint,
driven as it records, 0.5 s plans). Runs the rollouts (one plan, one seed each, paper-scale
demand cut to ``--duration`` seconds) first one after another in this process
(``workers=0``), then into a fresh folder on a local cluster of ``--workers`` single-threaded
worker processes, and prints both wall times, the speed-up (goal: at least 1.8x on 2 cores),
rollouts per hour, and the sweep's overhead per rollout beyond the rollout itself (goal: under
2 s): the workers' total busy time (sweep wall time x workers) minus the rollouts' own wall
times (rollout and evaluation, measured inside each task), per rollout. ``--repeat N`` runs
both N times, in alternating order, and prints the median speed-up: the speed of this
machine's idle cores drifts by a third between runs.

Then the machine's own ceiling for that speed-up, without Dask: the first ``--workers``
rollouts each alone in a fresh process, then all at once in as many processes, and the same for
a pure-Python loop (no memory traffic, no libraries): the ratio of the summed lone times to the
side-by-side wall time. On a virtual machine whose vCPUs share physical cores or a host with
others, this is below the worker count, and no sweep can beat it.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import tempfile
import time

from inttrajsim.sweep import default_workers, plan_sweep, run_sweep


def _rollout(job: tuple[str, int, float, str]) -> tuple[float, float]:
    """When one rollout ``job`` = (driver, seed, duration, root folder) began and ended (s),
    run into a new folder under the root (never one a finished rollout would be kept from)."""
    driver, seed, duration, root = job
    out = tempfile.mkdtemp(dir=root)
    start = time.time()
    _, lines = run_sweep(plan_sweep([driver], ["paper"], [seed]), out, scale="paper",
                         duration=duration, workers=0, progress=False)
    assert (lines["status"] == "finished").all(), lines
    return start, time.time()


def _python_loop(job: int) -> tuple[float, float]:
    """When a pure-Python loop of ``job`` iterations began and ended (s)."""
    start, total = time.time(), 0
    for i in range(job):
        total += i * i
    return start, time.time()


def ceiling(task, jobs: list) -> tuple[float, float]:
    """The summed wall times of ``jobs`` run each alone in a fresh process, and the span from
    the first start to the last end of all of them at once in as many processes (each timed
    inside its process, after the processes have started)."""
    context = multiprocessing.get_context("spawn")  # libsumo: one simulation per process
    alone = 0.0
    for job in jobs:
        with context.Pool(1) as pool:
            start, end = pool.apply(task, (job,))
        alone += end - start
    with context.Pool(len(jobs)) as pool:
        pool.map(time.sleep, [1.0] * len(jobs), chunksize=1)  # every process up
        spans = pool.map(task, jobs, chunksize=1)
    return alone, max(e for _, e in spans) - min(s for s, _ in spans)


def sweep_speed_up(args: argparse.Namespace) -> None:
    """The rollouts one by one and on Dask, ``args.repeat`` times in alternating order: wall
    times, rollouts per hour, overhead and speed-up of each repetition, and the median
    speed-up (this machine's speed drifts between runs)."""
    specs = plan_sweep([args.driver], ["paper"], args.seeds)
    n = len(specs)
    print(f"{n} rollouts of {args.duration:g} s of paper-scale demand, driver {args.driver}")
    ways = (("one by one", 0), (f"Dask, {args.workers} workers", args.workers))
    speed_ups = []
    with tempfile.TemporaryDirectory() as root:
        for repetition in range(args.repeat):
            results = {}
            for name, workers in ways if repetition % 2 == 0 else ways[::-1]:
                start = time.perf_counter()
                _, lines = run_sweep(specs, f"{root}/{repetition}-{workers}", scale="paper",
                                     duration=args.duration, workers=workers, progress=False)
                wall = time.perf_counter() - start
                assert (lines["status"] == "finished").all(), lines
                results[name] = (wall, float(lines["wall_s"].sum()), max(workers, 1))
            for name, _ in ways:
                wall, busy, workers = results[name]
                print(f"  {repetition + 1}: {name:>18}: {wall:7.1f} s wall, "
                      f"{3600 * n / wall:6.1f} rollouts/h, overhead per rollout beyond the "
                      f"rollout itself {(wall * workers - busy) / n:5.2f} s")
            speed_ups.append(results[ways[0][0]][0] / results[ways[1][0]][0])
            print(f"  {repetition + 1}: speed-up {speed_ups[-1]:.2f}x", flush=True)
    print(f"  speed-up: median {statistics.median(speed_ups):.2f}x of {args.repeat} "
          f"(goal: at least 1.8x on 2 cores)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--driver", default="inttrajsim", help="a sweep's --driver spec")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(101, 109)))
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--workers", type=int, default=default_workers())
    parser.add_argument("--repeat", type=int, default=1, help="run the sweep one by one and on "
                        "Dask N times, in alternating order, and print the median speed-up")
    parser.add_argument("--only-ceiling", action="store_true",
                        help="measure only the machine's ceiling, not the sweep")
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error("--repeat must be at least 1")
    if not args.only_ceiling:
        sweep_speed_up(args)
    with tempfile.TemporaryDirectory() as root:
        jobs = [(args.driver, seed, args.duration, root) for seed in args.seeds[:args.workers]]
        for name, (alone, together) in (("rollouts", ceiling(_rollout, jobs)),
                                        ("pure-Python loop", ceiling(
                                            _python_loop, [30_000_000] * args.workers))):
            print(f"  the machine's ceiling, {name}: {args.workers} alone {alone:6.1f} s in all,"
                  f" side by side {together:6.1f} s: {alone / together:.2f}x")


if __name__ == "__main__":
    main()
