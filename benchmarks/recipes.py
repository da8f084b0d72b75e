"""Training recipes and driver rules compared in the loop: the ablation table of the realism work.

    python benchmarks/recipes.py --seeds 7 [--plan paper] [--workers 2] [--variants ...]
        [--out results/paper/recipes/validation.csv]

Each variant (a checkpoint of a recipe, with or without named driver rules) takes the driving
exam and drives the paper-scale evaluation demand of every seed (seed + 1000) in the loop, each
rollout through :func:`inttrajsim.pipeline.run_rollout`; SUMO's ground truth of the same demand
is the reference. Choose a recipe on validation seeds (the default 7), then report the
evaluation seeds (42 43 44: the README's tables use 42). Prints and writes one row per variant
and seed: exam passes, how the vehicles left (``inttrajsim.outcomes``), the paper's metrics as
shares of vehicles, mean travel time per movement against SUMO's, and the Jensen-Shannon
divergence of the speed and acceleration distributions to SUMO's.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pandas as pd  # noqa: E402

from inttrajsim.drivers import make_driver  # noqa: E402
from inttrajsim.evaluation import evaluate  # noqa: E402
from inttrajsim.exam import run_exam  # noqa: E402
from inttrajsim.fileio import atomic_write_text  # noqa: E402
from inttrajsim.intersection_map import IntersectionMap  # noqa: E402
from inttrajsim.macro import compare_distributions  # noqa: E402
from inttrajsim.metrics import METRIC_COLUMNS  # noqa: E402
from inttrajsim.pipeline import run_rollout  # noqa: E402
from inttrajsim.recording import read_recording  # noqa: E402

#: label: (driver, checkpoint, rules, replan steps): the committed checkpoints, i.e. the paper's
#: recipe as specified (the loop it specifies plans every step; with 0.5 s plans for
#: comparison) and the recommended recipe's pair and replicate runs. The other recipes' rows
#: stay in results/paper/recipes/ and docs/recipes.md, which names the commit that holds their
#: checkpoints.
_ROOT = "results/paper/checkpoints"
VARIANTS = {
    **{f"{m} as specified": (m, f"{_ROOT}/as_specified/{m}/best.pt", (), 1)
       for m in ("inttrajsim", "earlier")},
    **{f"{m} as specified + 0.5 s plans": (m, f"{_ROOT}/as_specified/{m}/best.pt", (), 5)
       for m in ("inttrajsim", "earlier")},
    "inttrajsim as specified + no_reverse": (
        "inttrajsim", f"{_ROOT}/as_specified/inttrajsim/best.pt", ("no_reverse",), 1),
    **{f"{m} rest": (m, f"{_ROOT}/rest/{m}/best.pt", (), 5) for m in ("inttrajsim", "earlier")},
    **{f"inttrajsim rest, seed {s}": ("inttrajsim", f"{_ROOT}/rest_seed{s}/inttrajsim/best.pt",
                                      (), 5) for s in (1, 2)},
    "inttrajsim rest + hold_at_red": (
        "inttrajsim", f"{_ROOT}/rest/inttrajsim/best.pt", ("hold_at_red",), 5),
}
SHARES = METRIC_COLUMNS


def rollout_dir(root: Path, label: str, seed: int, plan: str) -> Path:
    """One folder per variant and demand (a "/" of a label, as in "m/s", becomes "-")."""
    name = label.replace(' ', '_').replace('+', 'with').replace('/', '-')
    return root / f"{name}-seed{seed}-{plan}"


def summarise(recording, truth, imap) -> dict:
    result = evaluate(recording, imap)
    total = result.table.set_index("Trajectory Cluster").loc["Total"]
    outcome = result.outcomes.iloc[0]
    n = int(outcome["vehicles"])
    row = {"vehicles": n, "exit lane %": round(100 * outcome["exit_lane"] / n, 1),
           "back across entry": int(outcome["back_across_entry"]),
           "other boundary": int(outcome["other_boundary"]), "off map": int(outcome["off_map"]),
           "backward > 5 m": int(outcome["backward > 5 m"]),
           **{f"{c} %": round(100 * total[c] / n, 1) for c in SHARES},
           "TTC events": int(total["TTC Events"])}
    mean_tt = result.vehicles.groupby(["approach", "maneuver"])["travel_time_s"].mean()
    ratio = (mean_tt / truth["travel"]).dropna()
    row["worst travel time vs SUMO %"] = round(100 * float((ratio - 1).abs().max()), 1)
    js = compare_distributions(truth["distributions"], result.distributions)
    js = js[js["group"] == "all"].set_index("quantity")["js_bits"]
    row["JS speed (bits)"] = round(float(js.get("speed_mps", float("nan"))), 3)
    row["JS accel (bits)"] = round(float(js.get("accel_mps2", float("nan"))), 3)
    # Rows measured before the bins were centred on 0 (macro.ACCEL_BINS) leave this empty.
    row["JS accel bins"] = "centred on 0"
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[7])
    parser.add_argument("--plan", default="paper")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rollouts", default="data/paper/recipes")
    parser.add_argument("--out", default="results/paper/recipes/validation.csv")
    args = parser.parse_args()
    unknown = sorted(set(args.variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown}: use {list(VARIANTS)}")
    missing = sorted({VARIANTS[label][1] for label in args.variants
                      if not Path(VARIANTS[label][1]).exists()})
    if missing:
        parser.error(f"checkpoints not found: {missing}: train them (docs/recipes.md) or pass "
                     f"--variants without them")
    root, imap = Path(args.rollouts), IntersectionMap()
    jobs = [("sumo", None, (), 1, "SUMO", seed) for seed in args.seeds]
    jobs += [(*VARIANTS[label], label, seed) for label in args.variants for seed in args.seeds]

    def roll(job):
        driver, checkpoint, rules, replan, label, seed = job
        folder = rollout_dir(root, label, seed, args.plan)
        run_rollout(folder, driver, checkpoint, "paper", seed, plan=args.plan, progress=False,
                    rules=rules, replan_steps=replan)
        return folder

    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        folders = list(pool.map(roll, jobs))
    truths, rows = {}, []
    for (driver, checkpoint, rules, replan, label, seed), folder in zip(jobs, folders):
        recording = read_recording(folder)
        if driver == "sumo":
            result = evaluate(recording, imap)
            truths[seed] = {"distributions": result.distributions,
                            "travel": result.vehicles.groupby(["approach", "maneuver"])
                            ["travel_time_s"].mean()}
            continue
        exam = run_exam(make_driver(driver, checkpoint, imap=imap, rules=rules,
                                    replan_steps=replan), imap)
        rows.append({"variant": label, "seed": seed, "plan": args.plan,
                     "exam passed": f"{int(exam['passed'].sum())}/{len(exam)}",
                     **summarise(recording, truths[seed], imap)})
    table = pd.DataFrame.from_records(rows)
    out = Path(args.out)
    if out.exists():  # the other variants' and seeds' rows stay; these are replaced
        earlier = pd.read_csv(out)
        again = earlier.set_index(["variant", "seed", "plan"]).index.isin(
            table.set_index(["variant", "seed", "plan"]).index)
        order = {label: k for k, label in enumerate(VARIANTS)}
        table = pd.concat([earlier[~again], table], ignore_index=True).sort_values(
            ["seed", "variant"], key=lambda c: c.map(order) if c.name == "variant" else c,
            kind="stable")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, table.to_csv(index=False))
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.to_string(index=False))


if __name__ == "__main__":
    main()
