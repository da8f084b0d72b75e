"""Benchmark of simulation-in-the-loop against the plain SUMO recording of the same demand.

    python benchmarks/closed_loop.py [--driver NAME] [--checkpoint CKPT] [--duration S]
        [--replan-steps N]

Runs, in one process, the ground-truth recorder and the closed loop on the paper-scale
evaluation demand (4000 s, seed 1042 unless --duration/--seed say otherwise) and prints both
wall times, the loop's multiple of real time, its ratio to plain SUMO, and where the loop's
time goes (SUMO stepping, the driver: features and model where the driver reports them, and
the loop's own bookkeeping). Goal: at least 50x real time on 2 cores with the IntTrajSim
driver.
"""

from __future__ import annotations

import argparse
import time

from inttrajsim.closed_loop import simulate
from inttrajsim.drivers import make_driver
from inttrajsim.groundtruth import record_ground_truth
from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.scales import DEFAULT_SEED, SCALES, eval_seed
from inttrajsim.scenario import Scenario, generate_demand, load_plan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--driver", default="constant-velocity")
    parser.add_argument("--checkpoint")
    parser.add_argument("--duration", type=float, default=SCALES["paper"].eval_duration)
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--replan-steps", type=int, default=1,
                        help="a learned driver drives N steps of each plan (simulate's option)")
    args = parser.parse_args()
    imap = IntersectionMap()
    scenario = Scenario(load_plan("paper", n_links=imap.n_links), eval_seed(args.seed),
                        args.duration)
    generate_demand(scenario.seed, scenario.duration)
    driver = make_driver(args.driver, args.checkpoint, replan_steps=args.replan_steps)

    start = time.perf_counter()
    truth = record_ground_truth(scenario, imap, progress=False).frame
    plain = time.perf_counter() - start
    start = time.perf_counter()
    rollout = simulate(scenario, driver, imap, progress=False)
    frame, meta = rollout.frame, rollout.meta
    loop = time.perf_counter() - start

    simulated = meta["end_time_s"]
    timing = dict(meta["loop"]["timing_s"])
    timing["recording (post-processing)"] = loop - sum(timing.values())
    parts = getattr(driver, "timing_s", None)
    print(f"plain SUMO recording: {simulated:g} s simulated in {plain:.1f} s "
          f"({simulated / plain:.0f}x real time, {len(truth):,} rows)")
    print(f"closed loop, driver {driver.name} (replan steps {args.replan_steps}): {loop:.1f} s ({simulated / loop:.0f}x real time, "
          f"{loop / plain:.1f}x plain SUMO, {meta['vehicles']['driven_by_driver']} vehicles "
          f"driven, {len(frame):,} rows)")
    for name, seconds in timing.items():
        print(f"  {name:28s} {seconds:7.1f} s  {100 * seconds / loop:5.1f}%")
    if parts:
        for name, seconds in parts.items():
            print(f"    driver: {name:20s} {seconds:7.1f} s")


if __name__ == "__main__":
    main()
