"""Confidence intervals over evaluation seeds, from a sweep's tidy table (:mod:`.sweep`).

Each evaluation seed is an independent demand, so a driver's value of a metric over seeds is a
sample of independent draws; a table cell is their mean with a 95 % Student t interval over
seeds (:func:`seed_intervals`). The repetitions of a sampled driver on one demand are averaged
first: they are not independent of each other's demand. A claim that compares two drivers is a
difference on the SAME demands, so it is judged by the paired t interval of the per-seed
differences (:func:`paired_difference`), which is narrower than the two intervals side by side
would suggest: :func:`verdict` says "holds", "does not hold" or "cannot tell at N seeds".
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

#: Two-sided confidence level of every interval.
CONFIDENCE = 0.95
#: Columns that name one value of a rollout (besides the rollout's keys).
VALUE_KEYS = ("source", "cluster", "metric")


def per_seed(table: pd.DataFrame) -> pd.DataFrame:
    """One value per label, plan, seed and (source, cluster, metric): repetitions averaged."""
    keys = ["label", "plan", "seed", *VALUE_KEYS]
    return table.groupby(keys, sort=True, as_index=False)["value"].mean()


def t_interval(values: np.ndarray) -> tuple[float, float, float]:
    """Mean and the lower and upper ends of its t interval (NaN ends for fewer than 2 values)."""
    values = np.asarray(values, dtype=float)
    n = len(values)
    mean = float(values.mean()) if n else float("nan")
    if n < 2:
        return mean, float("nan"), float("nan")
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * values.std(ddof=1) / np.sqrt(n)
    return mean, mean - float(half), mean + float(half)


def seed_intervals(table: pd.DataFrame) -> pd.DataFrame:
    """Per label, plan, source, cluster and metric: seeds, mean, low, high (t interval)."""
    records = []
    for key, group in per_seed(table).groupby(["label", "plan", *VALUE_KEYS], sort=True):
        mean, low, high = t_interval(group["value"].to_numpy())
        records.append({**dict(zip(["label", "plan", *VALUE_KEYS], key)),
                        "seeds": len(group), "mean": mean, "low": low, "high": high})
    return pd.DataFrame.from_records(records)


def paired_difference(table: pd.DataFrame, a: str, b: str, plan: str, source: str,
                      cluster: str, metric: str) -> dict:
    """Mean and t interval of (a - b) over the seeds both labels ran on ``plan``."""
    rows = per_seed(table)
    rows = rows[(rows["plan"] == plan) & (rows["source"] == source)
                & (rows["cluster"] == cluster) & (rows["metric"] == metric)]
    wide = rows.pivot(index="seed", columns="label", values="value")
    if a not in wide or b not in wide:
        raise KeyError(f"no {metric} of {a!r} and {b!r} on plan {plan!r} in the table")
    diff = (wide[a] - wide[b]).dropna().to_numpy()
    mean, low, high = t_interval(diff)
    return {"seeds": len(diff), "difference": mean, "low": low, "high": high}


def verdict(low: float, high: float, seeds: int, better: str) -> str:
    """``better`` "lower": the claim is that the difference is below 0 ("higher": above 0);
    "within:X": that it lies within +-X."""
    if not np.isfinite(low) or not np.isfinite(high):
        return f"cannot tell at {seeds} seeds"
    if better.startswith("within:"):
        bound = float(better.split(":", 1)[1])
        if -bound <= low and high <= bound:
            return "holds"
        if high < -bound or low > bound:
            return "does not hold"
        return f"cannot tell at {seeds} seeds"
    sign = -1.0 if better == "lower" else 1.0
    lo, hi = sorted((sign * low, sign * high))
    if lo > 0:
        return "holds"
    if hi < 0:
        return "does not hold"
    return f"cannot tell at {seeds} seeds"


def format_interval(mean: float, low: float, high: float, digits: int = 1) -> str:
    """``mean [low, high]`` (the mean alone where the interval is unknown)."""
    if not np.isfinite(low):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _seed_values(table: pd.DataFrame, label: str, plan: str, source: str, cluster: str,
                 metric: str) -> pd.Series:
    rows = per_seed(table)
    rows = rows[(rows["label"] == label) & (rows["plan"] == plan) & (rows["source"] == source)
                & (rows["cluster"] == cluster) & (rows["metric"] == metric)]
    return rows.set_index("seed")["value"]


def interval_table(table: pd.DataFrame, label: str, plan: str = "paper",
                   digits: int = 1) -> pd.DataFrame:
    """A paper-style cluster table of ``label`` on ``plan``: each cell the mean over seeds and
    its t interval. Clusters that some seed lacks (a few vehicles in odd clusters) are left
    out; the Total row is always there."""
    rows = per_seed(table)
    rows = rows[(rows["label"] == label) & (rows["plan"] == plan) & (rows["source"] == "table")]
    seeds = rows["seed"].nunique()
    present = rows.groupby("cluster")["seed"].nunique()
    clusters = [c for c in dict.fromkeys(rows["cluster"]) if present[c] == seeds]
    clusters = [c for c in clusters if c != "Total"] + ["Total"]
    cells = {}
    for (cluster, metric), group in rows.groupby(["cluster", "metric"], sort=False):
        if cluster in clusters:
            cells[(cluster, metric)] = format_interval(*t_interval(group["value"].to_numpy()),
                                                       digits)
    metrics = list(dict.fromkeys(rows["metric"]))
    return pd.DataFrame([{"Trajectory Cluster": c, **{m: cells.get((c, m), "") for m in metrics}}
                         for c in clusters])


def claims_with_intervals(table: pd.DataFrame, plan: str = "paper", new: str = "inttrajsim",
                          earlier: str = "earlier", truth: str = "sumo") -> pd.DataFrame:
    """The paper's claims (:data:`.tables.CLAIMED_IMPROVEMENTS`, ``CLAIMED_COMPARABLE``) as
    paired differences over seeds of the Total row's shares (%; TTC: event counts)."""
    from .tables import CLAIMED_COMPARABLE, CLAIMED_IMPROVEMENTS, COMPARABLE_POINTS

    def metric_of(column: str) -> str:
        return column if column == "TTC Events" else f"{column} %"

    cases = [(f"{new} has fewer {c} than {earlier}", c, earlier, "lower")
             for c in CLAIMED_IMPROVEMENTS]
    cases += [(f"{new} is comparable to {truth} on {c} (within {COMPARABLE_POINTS:g} points)",
               c, truth, f"within:{COMPARABLE_POINTS}") for c in CLAIMED_COMPARABLE]
    records = []
    for claim, column, other, better in cases:
        metric = metric_of(column)
        a = _seed_values(table, new, plan, "table", "Total", metric)
        b = _seed_values(table, other, plan, "table", "Total", metric)
        diff = paired_difference(table, new, other, plan, "table", "Total", metric)
        records.append({"claim": claim, "metric": metric,
                        new: format_interval(*t_interval(a.to_numpy())),
                        "other": f"{other}: {format_interval(*t_interval(b.to_numpy()))}",
                        "difference": format_interval(diff["difference"], diff["low"],
                                                      diff["high"]),
                        "seeds": diff["seeds"],
                        "verdict": verdict(diff["low"], diff["high"], diff["seeds"], better)})
    return pd.DataFrame.from_records(records)


def markdown(table: pd.DataFrame, caption: str = "") -> str:
    """A table of formatted cells (strings or numbers) as a Markdown table."""
    lines = [f"{caption}\n"] if caption else []
    lines += ["| " + " | ".join(map(str, table.columns)) + " |",
              "|" + "|".join(["---"] * len(table.columns)) + "|"]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines) + "\n"


#: The realism goals of a recipe in the loop (docs/loop.md, "Goals"): the Total row's share
#: (%) of a metric at most a bound, or at most a multiple of the reference driver's share.
SHARE_BOUNDS = {"Reversing": 2.5, "Unsafe Deceleration": 1.1, "Red Light Violation": 5.0}
SHARE_MULTIPLES = {"Mid-Intersection Stoppage": 2.0, "Pre-Stopbar Stoppage": 2.0}
MIN_EXIT_LANE_PCT = 97.0
#: Footprint contact (:mod:`.footprints`): at most the reference's share plus these points.
FOOTPRINT_CONTACT_MARGIN = 0.2
#: The median bumper-to-bumper gap of standing followers (:func:`.macro.standstill_gaps`):
#: within this many metres of the reference's.
MAX_STANDSTILL_GAP_OFF_M = 0.5
#: The median interval of the oncoming stream that permissive lefts accept
#: (:func:`.macro.gap_summary`): within this many seconds of the reference's.
MAX_ACCEPTED_GAP_OFF_S = 0.5
MAX_TRAVEL_TIME_OFF = 0.10


def goal_table(table: pd.DataFrame, label: str, reference: str = "sumo", plan: str = "paper",
               divergence: pd.DataFrame | None = None,
               divergence_bounds: dict[str, float] | None = None) -> pd.DataFrame:
    """``label``'s goals on ``plan``, each as mean [t interval] over seeds against its target
    and met or not (by the mean; "no backward exit" in every seed): no vehicle back across its
    entry, exit-lane share, the :data:`SHARE_BOUNDS` and :data:`SHARE_MULTIPLES` of the Total
    row's shares, footprint contact within :data:`FOOTPRINT_CONTACT_MARGIN` of the reference's
    the median standstill gap within :data:`MAX_STANDSTILL_GAP_OFF_M` of its and the median
    interval permissive lefts accept within :data:`MAX_ACCEPTED_GAP_OFF_S` of its (where the
    table has them), the mean travel time of every movement within
    :data:`MAX_TRAVEL_TIME_OFF` of the reference's on the same demands (the worst movement's
    mean relative difference over seeds) and, given the ``divergence`` table of the sweep
    (:func:`.sweep.divergence_table`, first repetitions), its divergence of each quantity of
    ``divergence_bounds`` (bits) to the reference's distribution at most that bound."""
    def values(who: str, source: str, cluster: str, metric: str) -> pd.Series:
        return _seed_values(table, who, plan, source, cluster, metric)

    vehicles = values(label, "outcomes", "all", "vehicles")
    rows = []

    def add(goal: str, target: str, series: pd.Series, met: bool, digits: int = 1,
            where: str = "") -> None:
        rows.append({"goal": goal, "target": target, "seeds": len(series),
                     "measured": where + format_interval(*t_interval(series.to_numpy()), digits),
                     "met": "yes" if met else "no"})

    back = values(label, "outcomes", "all", "back_across_entry")
    add("no vehicle leaves backwards", "0 in every seed", back, bool((back == 0).all()), 0)
    exit_share = 100 * values(label, "outcomes", "all", "exit_lane") / vehicles
    add("leave through an exit lane (%)", f">= {MIN_EXIT_LANE_PCT:g}", exit_share,
        exit_share.mean() >= MIN_EXIT_LANE_PCT)
    ref_vehicles = values(reference, "outcomes", "all", "vehicles")
    for metric, bound in SHARE_BOUNDS.items():
        share = 100 * values(label, "table", "Total", metric) / vehicles
        add(f"{metric} (%)", f"<= {bound:g}", share, share.mean() <= bound)
    for metric, factor in SHARE_MULTIPLES.items():
        share = 100 * values(label, "table", "Total", metric) / vehicles
        ref = 100 * values(reference, "table", "Total", metric) / ref_vehicles
        add(f"{metric} (%)", f"<= {factor:g} x {reference} ({ref.mean():.1f})", share,
            share.mean() <= factor * ref.mean())
    contact = values(label, "outcomes", "all", "footprint contact %")
    ref_contact = values(reference, "outcomes", "all", "footprint contact %")
    if len(contact) and len(ref_contact):
        bound = ref_contact.mean() + FOOTPRINT_CONTACT_MARGIN
        add("vehicles with a footprint contact (%)",
            f"<= {reference} + {FOOTPRINT_CONTACT_MARGIN:g} ({bound:.1f})", contact,
            contact.mean() <= bound)
    gap = values(label, "macro", "spacing all", "standstill_gap_median_m").dropna()
    ref_gap = values(reference, "macro", "spacing all", "standstill_gap_median_m").dropna()
    if len(gap) and len(ref_gap):
        add("median standstill gap (m)",
            f"within +-{MAX_STANDSTILL_GAP_OFF_M:g} of {reference} ({ref_gap.mean():.2f})", gap,
            abs(gap.mean() - ref_gap.mean()) <= MAX_STANDSTILL_GAP_OFF_M, 2)
    accepted = values(label, "macro", "gaps all", "accepted_median_s").dropna()
    ref_accepted = values(reference, "macro", "gaps all", "accepted_median_s").dropna()
    if len(accepted) and len(ref_accepted):
        add("median accepted interval of permissive lefts (s)",
            f"within +-{MAX_ACCEPTED_GAP_OFF_S:g} of {reference} ({ref_accepted.mean():.1f})",
            accepted, abs(accepted.mean() - ref_accepted.mean()) <= MAX_ACCEPTED_GAP_OFF_S)
    movements = sorted(c for c in table.loc[table["source"] == "macro", "cluster"].unique()
                       if c.startswith("movement ") and c != "movement all")
    off = {m: (values(label, "macro", m, "travel_time_mean_s")
               / values(reference, "macro", m, "travel_time_mean_s") - 1).dropna()
           for m in movements}
    worst = max(off, key=lambda m: abs(off[m].mean()))
    add(f"mean travel time of every movement vs {reference} (the worst one, %)",
        f"within +-{100 * MAX_TRAVEL_TIME_OFF:g}", 100 * off[worst],
        all(abs(s.mean()) <= MAX_TRAVEL_TIME_OFF for s in off.values()), where=f"{worst[9:]}: ")
    if divergence is not None:
        mine = divergence[(divergence["label"] == label) & (divergence["plan"] == plan)
                          & (divergence["repetition"] == 0)]
        if len(mine):
            for quantity, bound in (divergence_bounds or {}).items():
                js = mine[quantity]
                add(f"JS divergence of {quantity} to {reference} (bits)", f"<= {bound:.3f}",
                    js, js.mean() <= bound, 3)
    return pd.DataFrame.from_records(rows)


#: The headline table's shares of the Total row (:func:`headline_table`).
HEADLINE_SHARES = ("Red Light Violation", "Mid-Intersection Stoppage", "Unsafe Deceleration",
                   "Reversing")


def headline_table(table: pd.DataFrame, drivers: dict[str, str],
                   paper: dict[str, pd.DataFrame] | None = None, plan: str = "paper"
                   ) -> pd.DataFrame:
    """One row per driver: the sweep ``table``'s ``drivers`` (label: name shown) as mean [95 %
    t interval] over seeds of the share through an exit lane, the Total row's
    :data:`HEADLINE_SHARES`, the TTC events and the share of vehicles with a footprint contact
    (:mod:`.footprints`); then ``paper``'s published Total rows (name shown: its table), which
    report neither exits nor footprints."""
    rows = []
    for label, shown in drivers.items():
        vehicles = _seed_values(table, label, plan, "outcomes", "all", "vehicles")
        row = {"driver": shown, "seeds": len(vehicles),
               "vehicles": f"{vehicles.mean():.0f}"}
        exits = _seed_values(table, label, plan, "outcomes", "all", "exit_lane")
        exit_share = 100 * exits / vehicles
        row["through an exit lane %"] = format_interval(*t_interval(exit_share.to_numpy()))
        for metric in HEADLINE_SHARES:
            share = 100 * _seed_values(table, label, plan, "table", "Total", metric) / vehicles
            row[f"{metric} %"] = format_interval(*t_interval(share.to_numpy()))
        ttc = _seed_values(table, label, plan, "table", "Total", "TTC Events")
        row["TTC events"] = format_interval(*t_interval(ttc.to_numpy()), 0)
        contact = _seed_values(table, label, plan, "outcomes", "all", "footprint contact %")
        row["footprint contact %"] = (format_interval(*t_interval(contact.to_numpy()))
                                      if len(contact) else "")
        rows.append(row)
    for shown, published in (paper or {}).items():
        total = published.set_index("Trajectory Cluster").loc["Total"]
        n = float(total["Total Count"])
        rows.append({"driver": shown, "seeds": 1, "vehicles": f"{n:.0f}",
                     "through an exit lane %": "",
                     **{f"{m} %": f"{100 * total[m] / n:.1f}" for m in HEADLINE_SHARES},
                     "TTC events": f"{total['TTC Events']:.0f}", "footprint contact %": ""})
    return pd.DataFrame.from_records(rows)
