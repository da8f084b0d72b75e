"""What-if signal plans: each driver against SUMO on every plan, and whether the learned
simulator ranks the plans the way SUMO does (notebook 06_what_if).

From a sweep's tidy table (:mod:`.sweep`), per driver (label), plan and seed:

* per movement: throughput (veh/h), mean control delay (s) and 95th-percentile travel time (s);
  per approach: the longest queue (vehicles) -- :func:`movement_measures`;
* per plan, the measures a traffic engineer ranks plans by (:data:`MEASURES`): total
  throughput, the vehicle-weighted mean control delay and 95th-percentile travel time, the
  longest queue of any approach, and the safety shares -- :func:`plan_measures`.

:func:`rank_agreement` then compares, measure by measure, the driver's order of the plans (by
the mean over seeds) with SUMO's: Kendall's tau, the same best plan or not, and whether SUMO's
own order is resolved at this many seeds (every pair of plans' paired difference interval
excludes 0), since agreeing on an order that SUMO cannot tell apart means little.
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
from scipy import stats

from .intervals import per_seed, t_interval

#: Plan-level measures: name -> (better direction, how it is made from the tidy table).
MEASURES = {
    "throughput (veh/h)": "higher",
    "control delay (s/veh)": "lower",
    "95th-percentile travel time (s)": "lower",
    "longest queue (veh)": "lower",
    "Red Light Violation %": "lower",
    "Unsafe Deceleration %": "lower",
    "TTC Events": "lower",
    "footprint contact %": "lower",
}


def movement_measures(table: pd.DataFrame) -> pd.DataFrame:
    """Per label, plan, seed and movement (or approach, for the queue): the what-if measures
    (long format: ``where``, ``measure``, ``value``)."""
    rows = per_seed(table)
    macro = rows[rows["source"] == "macro"]
    wanted = {"throughput_veh_h": "throughput (veh/h)",
              "control_delay_mean_s": "control delay (s/veh)",
              "travel_time_p95_s": "95th-percentile travel time (s)",
              "queue_max_veh": "longest queue (veh)"}
    picked = macro[macro["metric"].isin(wanted)]
    return picked.assign(where=picked["cluster"].str.split(" ", n=1).str[1],
                         measure=picked["metric"].map(wanted)
                         )[["label", "plan", "seed", "where", "measure", "value"]]


def plan_measures(table: pd.DataFrame) -> pd.DataFrame:
    """Per label, plan and seed, each of :data:`MEASURES` (long format)."""
    rows = per_seed(table)
    keys = ["label", "plan", "seed"]
    macro = rows[rows["source"] == "macro"]
    wide = macro.pivot_table(index=[*keys, "cluster"], columns="metric", values="value")
    movements = wide[wide.index.get_level_values("cluster").str.startswith("movement ")]
    approaches = wide[wide.index.get_level_values("cluster").str.startswith("approach ")]
    weights = movements["vehicles"]

    def weighted(column: str) -> pd.Series:
        return ((movements[column] * weights).groupby(keys).sum()
                / weights.groupby(keys).sum())

    parts = {"throughput (veh/h)": movements["throughput_veh_h"].groupby(keys).sum(),
             "control delay (s/veh)": weighted("control_delay_mean_s"),
             "95th-percentile travel time (s)": weighted("travel_time_p95_s"),
             "longest queue (veh)": approaches["queue_max_veh"].groupby(keys).max()}
    total = rows[(rows["source"] == "table") & (rows["cluster"] == "Total")]
    for measure in ("Red Light Violation %", "Unsafe Deceleration %", "TTC Events"):
        parts[measure] = total[total["metric"] == measure].set_index(keys)["value"]
    contact = rows[(rows["source"] == "outcomes") & (rows["metric"] == "footprint contact %")]
    if len(contact):  # sweeps from before footprints were measured have none
        parts["footprint contact %"] = contact.set_index(keys)["value"]
    return pd.concat([s.rename("value").reset_index().assign(measure=m)
                      for m, s in parts.items()], ignore_index=True)


def measure_intervals(measures: pd.DataFrame, by: tuple[str, ...] = ("measure",)
                      ) -> pd.DataFrame:
    """Mean and t interval over seeds of each label, plan and ``by``."""
    records = []
    keys = ["label", "plan", *by]
    for key, group in measures.groupby(keys, sort=True):
        mean, low, high = t_interval(group["value"].to_numpy())
        records.append({**dict(zip(keys, key)), "seeds": len(group), "mean": mean, "low": low,
                        "high": high})
    return pd.DataFrame.from_records(records)


def _resolved(measures: pd.DataFrame, label: str, measure: str, plans: list[str]) -> bool:
    """Whether every pair of plans differs for ``label`` (paired t interval over seeds)."""
    values = measures[(measures["label"] == label) & (measures["measure"] == measure)]
    wide = values.pivot(index="seed", columns="plan", values="value")
    for a, b in itertools.combinations(plans, 2):
        _, low, high = t_interval((wide[a] - wide[b]).dropna().to_numpy())
        if not (np.isfinite(low) and (low > 0 or high < 0)):
            return False
    return True


def rank_agreement(measures: pd.DataFrame, reference: str = "sumo") -> pd.DataFrame:
    """Per driver (other than ``reference``) and measure: the plans in the driver's order and
    in SUMO's, Kendall's tau, the same best plan, and whether SUMO's order is resolved."""
    means = measures.groupby(["label", "measure", "plan"])["value"].mean()
    records = []
    labels = [x for x in dict.fromkeys(measures["label"]) if x != reference]
    for label, (measure, better) in itertools.product(labels, MEASURES.items()):
        try:
            ours, theirs = means.loc[label, measure], means.loc[reference, measure]
        except KeyError:
            continue
        plans = sorted(set(ours.index) & set(theirs.index))
        if len(plans) < 2:
            continue
        sign = -1.0 if better == "higher" else 1.0  # best first
        order = lambda s: sorted(plans, key=lambda p: sign * s[p])  # noqa: E731
        tau = stats.kendalltau([ours[p] for p in plans], [theirs[p] for p in plans]).statistic
        records.append({"driver": label, "measure": measure, "better": better,
                        "driver's order": " > ".join(order(ours)),
                        "SUMO's order": " > ".join(order(theirs)),
                        "kendall_tau": float(tau), "same best plan": order(ours)[0] == order(theirs)[0],
                        "SUMO's order resolved": _resolved(measures, reference, measure, plans)})
    return pd.DataFrame.from_records(records)
