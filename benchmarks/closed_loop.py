"""Benchmark of simulation-in-the-loop against the plain SUMO recording of the same demand.

    python benchmarks/closed_loop.py [--driver NAME] [--checkpoint CKPT] [--replan-steps N]
        [--sample] [--rule R ...] [--duration S] [--seed N] [--repeat N] [--also-sample]

Runs, in one process, the ground-truth recorder and the closed loop on the paper-scale
evaluation demand (4000 s, seed 1042 unless --duration/--seed say otherwise) and prints both
wall and CPU times, the loop's multiple of real time, its ratio to plain SUMO of the same run,
and where the loop's wall time goes (SUMO stepping, the driver's features and model where it
reports them, the loop's own bookkeeping, the Recording's post-processing). The
default driver is the recommended one: ``make_driver("inttrajsim")``, the recommended recipe's
checkpoint driven as its recipe records (0.5 s plans). Goal (issue 29, idle 2-core machine): at
least 120x real time and at most 6x plain SUMO. Both kernels' compilation (map matching,
features) and a first export of the model are done before either clock starts (each loop's
driver still exports its own graph, about 0.6 s, inside the clock). ``--repeat N``
interleaves N plain SUMO runs with N loops (``--also-sample``: and N sampled loops, in
alternating order) and prints the medians: the speed of this machine's idle cores drifts by a
third between runs.
"""

from __future__ import annotations

import argparse
import statistics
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
    parser.add_argument("--repeat", type=int, default=1, help="run plain SUMO and the loop N "
                        "times, interleaved, and print the medians (this machine's speed drifts "
                        "between runs)")
    parser.add_argument("--also-sample", action="store_true", help="a learned driver: each "
                        "repetition also runs it sampling, in alternating order")
    args = parser.parse_args()
    learned = args.driver not in ("sumo", "constant-velocity")
    if args.repeat < 1 or (args.also_sample and (args.sample or not learned)):
        parser.error("--repeat must be at least 1; --also-sample needs a learned driver "
                     "without --sample")
    imap = IntersectionMap()
    plan = load_plan("paper", n_links=imap.n_links)
    scenario = Scenario(plan, eval_seed(args.seed), args.duration)
    generate_demand(scenario.seed, scenario.duration)
    options = dict(replan_steps=args.replan_steps,
                   rules=tuple(args.rule) if args.rule else None) if learned else {}
    kinds = [args.sample] + ([True] if args.also_sample else [])

    def new_driver(sample: bool):
        return make_driver(args.driver, args.checkpoint, imap=imap,
                           **({**options, "sample": sample} if learned else {}))

    # Compile the kernels and export the model outside the clocks: a short rollout first.
    for sample in kinds:
        simulate(Scenario(plan, eval_seed(args.seed), 60.0), new_driver(sample), imap,
                 progress=False)
    loops: dict[bool, list[tuple[float, float, float]]] = {k: [] for k in kinds}
    for repetition in range(args.repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        truth = record_ground_truth(scenario, imap, progress=False).frame
        plain, plain_cpu = time.perf_counter() - start, time.process_time() - start_cpu
        for sample in kinds if repetition % 2 == 0 else kinds[::-1]:
            driver = new_driver(sample)
            loops[sample].append((*_one_loop(scenario, driver, imap, truth, plain, plain_cpu),
                                  plain))
    if args.repeat > 1 or args.also_sample:
        print(f"\nmedians over {args.repeat} repetitions (each loop against the plain SUMO run "
              f"of its own repetition):")
        for sample, runs in loops.items():
            print(f"  sample {sample}: loop {statistics.median([w for w, _, _ in runs]):.1f} s "
                  f"wall, {statistics.median([t / w for w, t, _ in runs]):.0f}x real time, "
                  f"{statistics.median([w / p for w, _, p in runs]):.2f}x plain SUMO")
        if args.also_sample:
            ratio = [s[0] / m[0] for s, m in zip(loops[True], loops[False])]
            print(f"  sampled / most likely, per repetition: "
                  f"{', '.join(f'{r:.3f}' for r in ratio)}; median {statistics.median(ratio):.3f}")


def _one_loop(scenario, driver, imap, truth, plain: float, plain_cpu: float
              ) -> tuple[float, float]:
    """One closed loop of ``driver``, its breakdown printed beside the plain SUMO run; its
    wall seconds and the seconds it simulated."""
    start, start_cpu = time.perf_counter(), time.process_time()
    rollout = simulate(scenario, driver, imap, progress=False)
    loop, loop_cpu = time.perf_counter() - start, time.process_time() - start_cpu
    frame, meta = rollout.frame, rollout.meta

    simulated = meta["end_time_s"]
    wall = dict(meta["loop"]["timing_s"])
    wall["post-processing"] = loop - sum(wall.values())
    print(f"plain SUMO recording: {simulated:g} s simulated in {plain:.1f} s wall, "
          f"{plain_cpu:.1f} s CPU ({simulated / plain:.0f}x real time, {len(truth):,} rows)")
    settings = getattr(driver, "settings", {})
    print(f"closed loop, driver {driver.name} (replan steps "
          f"{getattr(driver, 'replan_steps', '-')}, sample {settings.get('sample', False)}): "
          f"{loop:.1f} s wall, {loop_cpu:.1f} s CPU ({simulated / loop:.0f}x real time, "
          f"{loop / plain:.1f}x plain SUMO by wall time, {loop_cpu / plain_cpu:.1f}x by CPU "
          f"time; {meta['vehicles']['driven_by_driver']} vehicles driven, {len(frame):,} rows)")
    print(f"  {'part':28s} {'wall s':>7s} {'share':>6s}")
    for name in wall:
        print(f"  {name:28s} {wall[name]:7.1f} {100 * wall[name] / loop:5.1f}%")
    for name, seconds in getattr(driver, "timing_s", {}).items():
        print(f"    driver: {name:20s} {seconds:7.1f}")
    return loop, simulated


if __name__ == "__main__":
    main()
