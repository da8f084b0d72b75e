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
