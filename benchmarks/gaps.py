"""Gap acceptance of permissive lefts and the nearest-vehicle distance, SUMO against a driver.

    python benchmarks/gaps.py [--rollouts results/paper/sweep/rollouts]
        [--labels sumo inttrajsim-rest inttrajsim-rest-keep-clear] [--plans paper permissive_lefts]
        [--seeds 42 43 44 45 46] [--out results/paper/gaps.csv]

Reads the sweep's rollouts ``ROLLOUTS/LABEL/PLAN/seedN-rep0`` (issue 26, item 1; definitions in
:func:`inttrajsim.macro.permissive_gaps` and :func:`inttrajsim.macro.nearest_vehicle`, docs in
docs/recipes.md, "Gap acceptance and spacing"). Per rollout: the gap summary of all permissive
lefts and of each approach's, and the nearest-vehicle quantiles; written as a tidy table
(``label, plan, seed, source, cluster, metric, value``) to ``--out``. Printed per label and plan:
the mean over seeds with its 95 % t interval, and per plan the paired difference of each other
label's median accepted gap from SUMO's against the goal of issue 26 (within 0.5 s). Reads
recordings only; one process, a few seconds per rollout.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.intervals import format_interval, paired_difference, t_interval, verdict
from inttrajsim.macro import gap_summary, nearest_summary, nearest_vehicle, permissive_gaps
from inttrajsim.metrics import rows_of
from inttrajsim.recording import read_recording

#: The gap statistics printed (from :func:`inttrajsim.macro.gap_summary`).
GAP_SHOWN = ("turners", "rejected", "accepted_median_s", "rejected_median_s",
             "accepted_gap_median_s", "raff_critical_gap_s", "accepted_censored")
#: The nearest-vehicle statistics printed (from :func:`inttrajsim.macro.nearest_summary`).
NEAREST_SHOWN = ("contact_share", "footprint_p01_m", "footprint_p05_m", "footprint_p10_m",
                 "footprint_p50_m", "centre_p05_m", "centre_p50_m")


def measure(folder: Path, imap: IntersectionMap) -> list[dict]:
    """The tidy rows of one rollout (without its label, plan and seed)."""
    rec = read_recording(folder, imap=imap)
    gaps = permissive_gaps(rows_of(rec, imap), imap)
    out = []
    scopes = [("all", gaps)] + [(a, g) for a, g in gaps.groupby("approach", sort=True)]
    for scope, g in scopes:
        out += [{"source": "gaps", "cluster": scope, "metric": k, "value": float(v)}
                for k, v in gap_summary(g).items()]
    near = nearest_summary(nearest_vehicle(rec.frame, imap))
    out += [{"source": "nearest", "cluster": "all", "metric": k, "value": float(v)}
            for k, v in near.items()]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=Path, default=Path("results/paper/sweep/rollouts"))
    parser.add_argument("--labels", nargs="+",
                        default=["sumo", "inttrajsim-rest", "inttrajsim-rest-keep-clear"])
    parser.add_argument("--plans", nargs="+", default=["paper", "permissive_lefts"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[42, 43, 44, 45, 46])
    parser.add_argument("--out", type=Path, default=Path("results/paper/gaps.csv"))
    args = parser.parse_args()
    imap = IntersectionMap()
    records = []
    for label in args.labels:
        for plan in args.plans:
            for seed in args.seeds:
                folder = args.rollouts / label / plan / f"seed{seed}-rep0"
                records += [{"label": label, "plan": plan, "seed": seed, **r}
                            for r in measure(folder, imap)]
                print(f"read {folder}", flush=True)
    table = pd.DataFrame.from_records(records)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out, index=False, float_format="%.6g")
    print(f"wrote {args.out} ({len(table)} rows)\n")

    shown = [("gaps", s) for s in GAP_SHOWN] + [("nearest", s) for s in NEAREST_SHOWN]
    for plan in args.plans:
        for scope in ["all", "WB", "EB"]:
            sub = table[(table["plan"] == plan) & (table["cluster"] == scope)]
            if sub.empty:
                continue
            print(f"## plan {plan}, {scope}: mean over seeds [95 % t interval]")
            for source, metric in shown:
                if scope != "all" and source == "nearest":
                    continue
                cells = []
                for label in args.labels:
                    v = sub[(sub["label"] == label) & (sub["source"] == source)
                            & (sub["metric"] == metric)]["value"].dropna().to_numpy()
                    digits = 4 if metric == "contact_share" else (0 if metric in (
                        "turners", "rejected", "accepted_censored") else 2)
                    cells.append(f"{label} {format_interval(*t_interval(v), digits=digits)}"
                                 if len(v) else f"{label} -")
                print(f"  {metric:24s} " + " | ".join(cells))
            for label in args.labels[1:]:
                try:
                    d = paired_difference(table, label, args.labels[0], plan, "gaps", scope,
                                          "accepted_median_s")
                except KeyError:
                    continue
                print(f"  median accepted, {label} - {args.labels[0]}: "
                      f"{format_interval(d['difference'], d['low'], d['high'], 2)} s over "
                      f"{d['seeds']} seeds; within 0.5 s: "
                      f"{verdict(d['low'], d['high'], d['seeds'], 'within:0.5')}")
            print()


if __name__ == "__main__":
    main()
