"""Macro statistics and distribution summaries of a Recording ("macro- and micro-statistics").

Beyond the paper's tables: per movement throughput, travel time and control delay; per
approach the longest queue of each signal cycle; the bumper-to-bumper gaps of standing queues;
fixed-bin histograms of speed, longitudinal acceleration and travel time, and the KL and
Jensen-Shannon divergences that compare a rollout's histograms with the ground truth's.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .intersection_map import IntersectionMap
from .metrics import Rows
from .constants import STEP_LENGTH, VEHICLE_LENGTH

#: Fixed histogram bins (edges). Values outside are counted in the first or last bin, so every
#: row or vehicle is in some bin and histograms of different recordings are comparable.
SPEED_BINS = np.arange(0.0, 20.0 + 1e-9, 0.5)  # m/s, longitudinal
#: Acceleration bins are centred on 0 (m/s^2, smoothed longitudinal): SUMO's standing and
#: cruising vehicles have exactly 0 there, and an edge at 0 would split a model's sub-mm/s^2
#: noise by its sign into two bins, which the divergence would count as a difference of shape.
ACCEL_BINS = np.arange(-10.125, 10.125 + 1e-9, 0.25)
TRAVEL_TIME_BINS = np.arange(0.0, 300.0 + 1e-9, 5.0)  # s through the study area
#: Each histogram's quantity (the distributions' ``quantity``) and its bin edges.
BINS = {"speed_mps": SPEED_BINS, "accel_mps2": ACCEL_BINS, "travel_time_s": TRAVEL_TIME_BINS}
#: Smoothing mass added to every bin before a divergence, so empty bins stay finite.
DIVERGENCE_EPS = 1e-6


def movement_stats(vehicles: pd.DataFrame, rows: Rows, imap: IntersectionMap) -> pd.DataFrame:
    """Per movement (and ``all``): vehicles, throughput (veh/h), travel time mean and 95th
    percentile (s), mean control delay (s).

    Throughput counts vehicles that crossed their stop line per hour of demand horizon. Control
    delay is the travel time through the study area minus the time its driven distance takes at
    the approach's speed limit (so it includes the slow-down of turning).
    """
    hours = rows.recording.scenario["duration_s"] / 3600.0
    limit = {link.approach: imap.lanes[link.from_lane].speed for link in imap.links}
    v = vehicles.assign(movement=vehicles["approach"] + " " + vehicles["maneuver"])
    v["delay_s"] = v["travel_time_s"] - v["distance_m"] / v["approach"].map(limit)
    v["crossed"] = v["stop_line_step"] >= 0
    groups = [(name, g) for name, g in v.groupby("movement")] + [("all", v)]
    records = [{"movement": name, "vehicles": len(g),
                "throughput_veh_h": g["crossed"].sum() / hours,
                "travel_time_mean_s": g["travel_time_s"].mean(),
                "travel_time_p95_s": g["travel_time_s"].quantile(0.95),
                "control_delay_mean_s": g["delay_s"].mean()} for name, g in groups]
    return pd.DataFrame.from_records(records).round(3)


def queue_stats(rows: Rows) -> pd.DataFrame:
    """Per approach: the longest queue (stopped vehicles upstream of the stop line) of each
    signal cycle; mean and maximum over the cycles of the recording."""
    plan = rows.recording.scenario["plan"]
    f = rows.frame
    queued = rows.stopped & (rows.along < 0.0)
    per_step = (pd.DataFrame({"approach": f["approach"], "step": f["step"], "q": queued})
                .groupby(["approach", "step"])["q"].sum().reset_index())
    cycle_steps = plan["cycle_s"] / STEP_LENGTH
    per_step["cycle"] = np.floor((per_step["step"] - plan["offset"] / STEP_LENGTH)
                                 / cycle_steps).astype(np.int64)
    per_cycle = per_step.groupby(["approach", "cycle"])["q"].max().reset_index()
    return (per_cycle.groupby("approach")["q"]
            .agg(queue_mean_of_cycle_max_veh="mean", queue_max_veh="max", cycles="size")
            .reset_index().round(3))


def standstill_gaps(rows: Rows) -> np.ndarray:
    """The bumper-to-bumper gap (m) of every standing vehicle queued behind a standing leader:
    at each step, in each approach lane upstream of the stop line, consecutive standing
    vehicles by their distance past the line; the leader's rear (its front less
    :data:`.constants.VEHICLE_LENGTH`) less the follower's front. Negative: they overlap.
    SUMO's drivers stand their ``minGap`` (2.5 m) apart."""
    f = rows.frame
    held = rows.stopped & (rows.along < 0.0) & (f["lane_id"].to_numpy() != "")
    if not held.any():
        return np.zeros(0)
    queue = pd.DataFrame({"step": f["step"].to_numpy()[held],
                          "lane": f["lane_id"].to_numpy()[held],
                          "along": rows.along[held]}).sort_values(["step", "lane", "along"])
    same = ((queue["step"].to_numpy()[1:] == queue["step"].to_numpy()[:-1])
            & (queue["lane"].to_numpy()[1:] == queue["lane"].to_numpy()[:-1]))
    along = queue["along"].to_numpy()
    return (along[1:] - VEHICLE_LENGTH - along[:-1])[same]


def spacing_stats(rows: Rows) -> pd.DataFrame:
    """The standstill gaps (:func:`standstill_gaps`) of the recording: their median, 10th
    percentile and how many follower-steps they are."""
    gaps = standstill_gaps(rows)
    some = len(gaps) > 0
    return pd.DataFrame([{"scope_key": "all",
                          "standstill_gap_median_m": float(np.median(gaps)) if some else np.nan,
                          "standstill_gap_p10_m": float(np.quantile(gaps, 0.1)) if some else np.nan,
                          "standstill_follower_steps": float(len(gaps))}]).round(3)


def macro_table(vehicles: pd.DataFrame, rows: Rows, imap: IntersectionMap) -> pd.DataFrame:
    """Movement, queue and spacing statistics in one long table: ``scope, key, statistic,
    value``."""
    parts = []
    for scope, table, key in (("movement", movement_stats(vehicles, rows, imap), "movement"),
                              ("approach", queue_stats(rows), "approach"),
                              ("spacing", spacing_stats(rows), "scope_key")):
        long = table.melt(id_vars=key, var_name="statistic", value_name="value")
        parts.append(long.rename(columns={key: "key"}).assign(scope=scope))
    return pd.concat(parts)[["scope", "key", "statistic", "value"]].reset_index(drop=True)


def _histogram(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    values = np.clip(values[np.isfinite(values)], edges[0], edges[-1])
    return np.histogram(values, bins=edges)[0]


def distributions(vehicles: pd.DataFrame, rows: Rows) -> pd.DataFrame:
    """Fixed-bin histograms: ``quantity, group, bin_lo, bin_hi, count``.

    Speed and acceleration are per row (all vehicles, and per cluster); travel time per vehicle
    and cluster.
    """
    cluster_of_row = vehicles["cluster"].to_numpy()[rows.vehicle_code]
    parts = []

    def add(quantity, group, values, edges):
        parts.append(pd.DataFrame({"quantity": quantity, "group": group, "bin_lo": edges[:-1],
                                   "bin_hi": edges[1:], "count": _histogram(values, edges)}))

    for group in ["all", *sorted(c for c in set(vehicles["cluster"]) if c)]:
        sel = np.ones(len(cluster_of_row), bool) if group == "all" else cluster_of_row == group
        add("speed_mps", group, rows.signed_speed[sel], BINS["speed_mps"])
        add("accel_mps2", group, rows.smoothed_accel[sel], BINS["accel_mps2"])
        vsel = (np.ones(len(vehicles), bool) if group == "all"
                else (vehicles["cluster"] == group).to_numpy())
        add("travel_time_s", group, vehicles["travel_time_s"].to_numpy()[vsel],
            BINS["travel_time_s"])
    return pd.concat(parts, ignore_index=True)


def _normalise(counts: np.ndarray) -> np.ndarray:
    p = np.asarray(counts, dtype=np.float64) + DIVERGENCE_EPS
    return p / p.sum()


def kl_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """KL(p || q) in nats of two histograms on the same bins (counts or probabilities)."""
    p, q = _normalise(p), _normalise(q)
    return float(np.sum(p * np.log(p / q)))


def js_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """Jensen-Shannon divergence in bits (0 = identical, 1 = disjoint) of two histograms."""
    p, q = _normalise(p), _normalise(q)
    m = (p + q) / 2
    return float((np.sum(p * np.log2(p / m)) + np.sum(q * np.log2(q / m))) / 2)


def compare_distributions(reference: pd.DataFrame, other: pd.DataFrame) -> pd.DataFrame:
    """KL(reference || other) and JS per quantity and group present in both tables."""
    records = []
    for (quantity, group), ref in reference.groupby(["quantity", "group"], sort=True):
        oth = other[(other["quantity"] == quantity) & (other["group"] == group)]
        if len(oth) != len(ref):
            continue
        p, q = ref["count"].to_numpy(), oth["count"].to_numpy()
        records.append({"quantity": quantity, "group": group, "kl_nats": kl_divergence(p, q),
                        "js_bits": js_divergence(p, q)})
    return pd.DataFrame.from_records(records)
