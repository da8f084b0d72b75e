"""The sweep's speed-up: the same rollouts on the local Dask cluster and one after another.

    python benchmarks/sweep.py [--driver inttrajsim] [--seeds 101 ... 108] [--duration 600]
        [--workers 2]

The default driver is the recommended one (``inttrajsim``: the recommended recipe's checkpoint,
driven as it records, 0.5 s plans). Runs the rollouts (one plan, one seed each, paper-scale
demand cut to ``--duration`` seconds) first one after another in this process
(``workers=0``), then into a fresh folder on a local cluster of ``--workers`` single-threaded
worker processes, and prints both wall times, the speed-up (goal: at least 1.8x on 2 cores),
rollouts per hour, and the sweep's overhead per rollout beyond the rollout itself (goal: under
2 s): the workers' total busy time (sweep wall time x workers) minus the rollouts' own wall
times (rollout and evaluation, measured inside each task), per rollout.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from inttrajsim.sweep import default_workers, plan_sweep, run_sweep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--driver", default="inttrajsim", help="a sweep's --driver spec")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(101, 109)))
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--workers", type=int, default=default_workers())
    args = parser.parse_args()
    specs = plan_sweep([args.driver], ["paper"], args.seeds)
    results = {}
    with tempfile.TemporaryDirectory() as root:
        for name, workers in (("one by one", 0), (f"Dask, {args.workers} workers", args.workers)):
            start = time.perf_counter()
            _, lines = run_sweep(specs, f"{root}/{workers}", scale="paper",
                                 duration=args.duration, workers=workers, progress=False)
            wall = time.perf_counter() - start
            assert (lines["status"] == "finished").all(), lines
            results[name] = (wall, float(lines["wall_s"].sum()), max(workers, 1))
    n = len(specs)
    print(f"{n} rollouts of {args.duration:g} s of paper-scale demand, driver {args.driver}")
    for name, (wall, busy, workers) in results.items():
        print(f"  {name:>18}: {wall:7.1f} s wall, {3600 * n / wall:6.1f} rollouts/h, overhead "
              f"per rollout beyond the rollout itself {(wall * workers - busy) / n:5.2f} s")
    (serial, _, _), (parallel, _, _) = results.values()
    print(f"  speed-up: {serial / parallel:.2f}x (goal: at least 1.8x on 2 cores)")


if __name__ == "__main__":
    main()
