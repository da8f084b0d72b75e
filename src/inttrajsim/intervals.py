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
