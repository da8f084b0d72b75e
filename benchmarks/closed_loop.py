"""Benchmark of simulation-in-the-loop against the plain SUMO recording of the same demand.

    python benchmarks/closed_loop.py [--driver NAME] [--checkpoint CKPT] [--replan-steps N]
        [--sample] [--rule R ...] [--duration S] [--seed N]

Runs, in one process, the ground-truth recorder and the closed loop on the paper-scale
evaluation demand (4000 s, seed 1042 unless --duration/--seed say otherwise) and prints both
wall times, the loop's multiple of real time, its ratio to plain SUMO of the same run, and where
the loop's time goes, in wall and CPU seconds (SUMO stepping, the driver's features and model
where it reports them, the loop's own bookkeeping, the Recording's post-processing). The
default driver is the recommended one: ``make_driver("inttrajsim")``, the recommended recipe's
checkpoint driven as its recipe records (0.5 s plans). Goal (issue 29, idle 2-core machine): at
least 120x real time and at most 6x plain SUMO. Both kernels' compilation (map matching,
features) is done before either clock starts.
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
    parser.add_argument("--driver", default="inttrajsim")
    parser.add_argument("--checkpoint", help="default: the recommended recipe's")
    parser.add_argument("--replan-steps", type=int,
                        help="a learned driver drives N steps of each plan (default: as its "
                             "checkpoint records)")
    parser.add_argument("--sample", action="store_true", help="a learned driver samples")
    parser.add_argument("--rule", action="append", help="a named rule on a learned driver "
                        "(repeatable; default: as its checkpoint records)")
    parser.add_argument("--duration", type=float, default=SCALES["paper"].eval_duration)
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args()
    imap = IntersectionMap()
    plan = load_plan("paper", n_links=imap.n_links)
    scenario = Scenario(plan, eval_seed(args.seed), args.duration)
    generate_demand(scenario.seed, scenario.duration)
    learned = args.driver not in ("sumo", "constant-velocity")
    options = dict(sample=args.sample, replan_steps=args.replan_steps,
                   rules=tuple(args.rule) if args.rule else None) if learned else {}
    driver = make_driver(args.driver, args.checkpoint, imap=imap, **options)
    # Compile the kernels and export the model outside the clocks: a short rollout first.
    warm = make_driver(args.driver, args.checkpoint, imap=imap, **options)
    simulate(Scenario(plan, eval_seed(args.seed), 60.0), warm, imap, progress=False)

    start, start_cpu = time.perf_counter(), time.process_time()
    truth = record_ground_truth(scenario, imap, progress=False).frame
    plain, plain_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    start, start_cpu = time.perf_counter(), time.process_time()
    rollout = simulate(scenario, driver, imap, progress=False)
    loop, loop_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    frame, meta = rollout.frame, rollout.meta

    simulated = meta["end_time_s"]
    wall, cpu = dict(meta["loop"]["timing_s"]), dict(meta["loop"]["cpu_s"])
    wall["post-processing"] = loop - sum(wall.values())
    cpu["post-processing"] = loop_cpu - sum(cpu.values())
    print(f"plain SUMO recording: {simulated:g} s simulated in {plain:.1f} s wall, "
          f"{plain_cpu:.1f} s CPU ({simulated / plain:.0f}x real time, {len(truth):,} rows)")
    settings = getattr(driver, "settings", {})
    print(f"closed loop, driver {driver.name} (replan steps "
          f"{getattr(driver, 'replan_steps', '-')}, sample {settings.get('sample', False)}): "
          f"{loop:.1f} s wall, {loop_cpu:.1f} s CPU ({simulated / loop:.0f}x real time, "
          f"{loop / plain:.1f}x plain SUMO by wall time, {loop_cpu / plain_cpu:.1f}x by CPU "
          f"time; {meta['vehicles']['driven_by_driver']} vehicles driven, {len(frame):,} rows)")
    print(f"  {'part':28s} {'wall s':>7s} {'share':>6s} {'CPU s':>7s}")
    for name in wall:
        print(f"  {name:28s} {wall[name]:7.1f} {100 * wall[name] / loop:5.1f}% {cpu[name]:7.1f}")
    for name, seconds in getattr(driver, "timing_s", {}).items():
        print(f"    driver: {name:20s} {seconds:7.1f}        {driver.cpu_s[name]:7.1f}")


if __name__ == "__main__":
    main()
