"""The ``give_way`` rule (issue 26), chosen on the validation demands only.

    python benchmarks/give_way.py [--seeds 7 8] [--plan paper] [--workers 1]
        [--drivers sumo keep_clear give_way+keep_clear give_way] [--duration S]
        [--out results/paper/give_way/validation.csv] [--recordings DIR] [--checkpoint CKPT]
        [--replan-steps N]

For every validation demand (paper scale, seed + 1000; the evaluation seeds 42-46 and the
what-if plans are not used here) and driver: SUMO's recording, or the recommended checkpoint's
(or ``--checkpoint``'s) most likely mode without rules (``model``) or with the named rules
(:data:`inttrajsim.model_driver.RULES`), each rollout in a process of its own (libsumo holds
one simulation per process). One row per rollout: how the vehicles left, the paper's shares,
footprint contact and its events by kind (:func:`inttrajsim.footprints.contact_events`), the
median standstill gap and accepted interval of permissive lefts (:mod:`inttrajsim.macro`),
control delay, the worst movement's mean travel time against SUMO's on the same demand, how
often the rules acted (the sidecar) and the loop's CPU seconds.
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pandas as pd  # noqa: E402
from sampling import with_worst_travel  # noqa: E402  (benchmarks/sampling.py, beside this one)

SHARES = ("Red Light Violation", "Mid-Intersection Stoppage", "Pre-Stopbar Stoppage",
          "Unsafe Deceleration", "Reversing")
DRIVERS = ("sumo", "keep_clear", "give_way+keep_clear", "give_way")


def run(job: tuple[str, int, str, float | None, str | None, str | None, int | None]) -> dict:
    """One rollout of ``job`` = (driver: ``sumo``, ``model`` (no rule) or rules joined by
    ``+``, demand seed, plan, duration, folder to keep the recording in or None, checkpoint
    (None: the recommended one), replan steps (None: as the checkpoint records)) and its
    row."""
    import torch

    from inttrajsim.closed_loop import simulate
    from inttrajsim.drivers import make_driver
    from inttrajsim.evaluation import evaluate
    from inttrajsim.footprints import KINDS, contact_events
    from inttrajsim.groundtruth import record_ground_truth
    from inttrajsim.intersection_map import IntersectionMap
    from inttrajsim.scales import SCALES, eval_seed
    from inttrajsim.scenario import Scenario, load_plan

    torch.set_num_threads(1)
    name, seed, plan, duration, keep, checkpoint, replan_steps = job
    imap = IntersectionMap()
    scenario = Scenario(load_plan(plan, n_links=imap.n_links), eval_seed(seed),
                        duration or SCALES["paper"].eval_duration)
    cpu = time.process_time()
    if name == "sumo":
        recording = record_ground_truth(scenario, imap, progress=False)
    else:
        driver = make_driver("inttrajsim", checkpoint, imap=imap, replan_steps=replan_steps,
                             rules=() if name == "model" else tuple(name.split("+")))
        recording = simulate(scenario, driver, imap, progress=False)
    cpu = time.process_time() - cpu
    if keep:
        from inttrajsim.recording import write_recording

        write_recording(recording, Path(keep) / f"{name}-{plan}-seed{seed}")
    result = evaluate(recording, imap)
    total = result.table.set_index("Trajectory Cluster").loc["Total"]
    outcome = result.outcomes.iloc[0]
    n = int(outcome["vehicles"])
    macro = result.macro.set_index(["scope", "key", "statistic"])["value"]
    events = contact_events(recording.frame, imap)
    kinds = events["kind"].value_counts()
    travel = result.vehicles.groupby(["approach", "maneuver"])["travel_time_s"].mean()
    loop = recording.meta.get("loop", {})
    return {"driver": name, "seed": seed, "plan": plan, "vehicles": n,
            "exit lane %": 100 * outcome["exit_lane"] / n,
            "lifetime cap": int(outcome["lifetime_cap"]),
            "footprint contact %": float(outcome["footprint contact %"]),
            "contact events": len(events),
            **{f"{kind} contacts": int(kinds.get(kind, 0)) for kind in KINDS},
            **{f"{c} %": 100 * total[c] / n for c in SHARES},
            "TTC events": int(total["TTC Events"]),
            "standstill gap m": float(macro.get(("spacing", "all", "standstill_gap_median_m"),
                                                float("nan"))),
            "accepted interval s": float(macro.get(("gaps", "all", "accepted_median_s"),
                                                   float("nan"))),
            "control delay s": float(macro.get(("movement", "all", "control_delay_mean_s"),
                                               float("nan"))),
            "give_way held": loop.get("give_way_held", 0),
            "keep_clear shortened": sum(loop.get("keep_clear_shortened", {}).values()),
            "loop cpu s": round(cpu, 1),
            **{f"travel {a} {m}": float(v) for (a, m), v in travel.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[7, 8])
    parser.add_argument("--plan", default="paper")
    parser.add_argument("--drivers", nargs="+", default=list(DRIVERS))
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--duration", type=float, help="seconds of demand (default: the "
                        "paper scale's 4000)")
    parser.add_argument("--out", default="results/paper/give_way/validation.csv")
    parser.add_argument("--recordings", help="a folder to keep each rollout's recording in")
    parser.add_argument("--checkpoint", help="IntTrajSim checkpoint of the learned drivers "
                        "(default: the recommended one)")
    parser.add_argument("--replan-steps", type=int, help="steps the learned drivers drive of "
                        "each plan (default: as the checkpoint records; a checkpoint trained "
                        "outside a recipe records none and plans every step)")
    args = parser.parse_args()
    if "sumo" not in args.drivers:
        parser.error("--drivers needs sumo: travel times are compared with its")
    jobs = [(name, seed, args.plan, args.duration, args.recordings, args.checkpoint,
             args.replan_steps) for seed in args.seeds for name in args.drivers]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = pd.DataFrame.from_records(list(pool.map(run, jobs)))
    rows = with_worst_travel(rows, rows["driver"] == "sumo")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows.round(3).to_csv(out, index=False)
    pd.set_option("display.width", 250)
    pd.set_option("display.max_columns", 40)
    print(rows.round(2).to_string(index=False))


if __name__ == "__main__":
    main()
