"""How a sampling driver should draw, chosen on the validation demands (issue 27).

    python benchmarks/sampling.py [--seeds 7 8] [--repetitions 2] [--first-repetition 0]
        [--workers 2] [--candidates T1 T1-top3 T0.5 T1-top2 T0.5-top3 "most likely"]
        [--duration S]
        [--out results/paper/sampling/validation.csv]

For every validation demand (paper scale, ``paper`` plan, seed + 1000) and repetition r (SUMO's
own seed :func:`inttrajsim.scenario.repetition_seed`, the driver's seed r): SUMO's recording,
the recommended checkpoint's most likely mode and each candidate :class:`Sampling` of it, each
rollout in a process of its own (libsumo holds one simulation per process). One row per
rollout: how the vehicles left, the paper's metrics as shares, footprint contact, the worst
movement's mean travel time against SUMO's repetition 0, and control delay; then, per driver,
the spread over repetitions of the mean control delay against SUMO's. The evaluation seeds
(42-46) and the what-if plans are not used here.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pandas as pd  # noqa: E402

#: Candidate draws: name -> (temperature, top_k); ``most likely`` is the mode itself, run at
#: every repetition too (its rollouts then differ by SUMO's seed alone).
CANDIDATES = {"T1": (1.0, None), "T1-top3": (1.0, 3), "T0.5": (0.5, None),
              "T1-top2": (1.0, 2), "T0.5-top3": (0.5, 3), "most likely": None}
SHARES = ("Red Light Violation", "Unsafe Deceleration", "Mid-Intersection Stoppage",
          "Pre-Stopbar Stoppage", "Reversing")


def run(job: tuple[str, int, int, float]) -> dict:
    """One rollout of ``job`` = (driver name, demand seed, repetition, duration) and its row."""
    import torch

    from inttrajsim.closed_loop import simulate
    from inttrajsim.drivers import make_driver
    from inttrajsim.evaluation import evaluate
    from inttrajsim.groundtruth import record_ground_truth
    from inttrajsim.intersection_map import IntersectionMap
    from inttrajsim.model_driver import ModelDriver, Sampling
    from inttrajsim.scales import SCALES, eval_seed
    from inttrajsim.scenario import Scenario, load_plan, repetition_seed

    torch.set_num_threads(1)
    name, seed, rep, duration = job
    imap = IntersectionMap()
    scenario = Scenario(load_plan("paper", n_links=imap.n_links), eval_seed(seed),
                        duration or SCALES["paper"].eval_duration,
                        sumo_seed=repetition_seed(eval_seed(seed), rep))
    if name == "sumo":
        recording = record_ground_truth(scenario, imap, progress=False)
    else:
        recommended = make_driver("inttrajsim", imap=imap)
        driver = recommended if name == "most likely" else ModelDriver(
            recommended.checkpoint, imap, "inttrajsim", sample=True, seed=rep,
            sampling=Sampling(*CANDIDATES[name]))
        recording = simulate(scenario, driver, imap, progress=False)
    result = evaluate(recording, imap)
    total = result.table.set_index("Trajectory Cluster").loc["Total"]
    outcome = result.outcomes.iloc[0]
    n = int(outcome["vehicles"])
    macro = result.macro.set_index(["scope", "key", "statistic"])["value"]
    travel = result.vehicles.groupby(["approach", "maneuver"])["travel_time_s"].mean()
    return {"driver": name, "seed": seed, "repetition": rep, "vehicles": n,
            "exit lane %": 100 * outcome["exit_lane"] / n, "off map": int(outcome["off_map"]),
            "backward > 5 m": int(outcome["backward > 5 m"]),
            "footprint contact %": float(outcome["footprint contact %"]),
            **{f"{c} %": 100 * total[c] / n for c in SHARES},
            "TTC events": int(total["TTC Events"]),
            "control delay s": float(macro.get(("movement", "all", "control_delay_mean_s"),
                                               float("nan"))),
            **{f"travel {a} {m}": float(v) for (a, m), v in travel.items()}}


def with_worst_travel(rows: pd.DataFrame, reference: pd.Series) -> pd.DataFrame:
    """``rows`` with their ``travel A M`` columns (a movement's mean travel time) replaced by
    the worst movement's relative difference (%) to the ``reference`` row of the same seed."""
    travel = [c for c in rows if c.startswith("travel ")]
    ref = rows[reference].set_index("seed")[travel]
    off = rows[travel].to_numpy() / ref.loc[rows["seed"]].to_numpy() - 1
    return rows.drop(columns=travel).assign(
        **{"worst travel time vs SUMO %": 100 * pd.DataFrame(off).abs().max(axis=1).to_numpy()})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[7, 8])
    parser.add_argument("--repetitions", type=int, default=2)
    parser.add_argument("--first-repetition", type=int, default=0, help="number the "
                        "repetitions from here (more draws than an earlier run; SUMO's "
                        "repetition 0 still runs, as the travel times' reference)")
    parser.add_argument("--candidates", nargs="+",
                        default=[c for c in CANDIDATES if c != "most likely"])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--duration", type=float, help="seconds of demand (default: the "
                        "paper scale's 4000)")
    parser.add_argument("--out", default="results/paper/sampling/validation.csv")
    args = parser.parse_args()
    unknown = sorted(set(args.candidates) - set(CANDIDATES))
    if unknown:
        parser.error(f"unknown candidates {unknown}: use {list(CANDIDATES)}")
    if args.repetitions < 1 or args.first_repetition < 0:
        parser.error("--repetitions must be at least 1 and --first-repetition at least 0")
    reps = range(args.first_repetition, args.first_repetition + args.repetitions)
    jobs = [(name, seed, rep, args.duration) for seed in args.seeds
            for rep in reps for name in ("sumo", *args.candidates)]
    jobs += [("sumo", seed, 0, args.duration) for seed in args.seeds if 0 not in reps]
    jobs += [("most likely", seed, 0, args.duration) for seed in args.seeds
             if not ("most likely" in args.candidates and 0 in reps)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = pd.DataFrame.from_records(list(pool.map(run, jobs)))
    rows = with_worst_travel(rows, (rows["driver"] == "sumo") & (rows["repetition"] == 0))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows.round(3).to_csv(out, index=False)
    pd.set_option("display.width", 250)
    print(rows.round(2).to_string(index=False))
    spread = rows.groupby(["driver", "seed"])["control delay s"].std().unstack()
    print("\nstd of mean control delay over repetitions (s):")
    print(spread.round(2).to_string())


if __name__ == "__main__":
    main()
