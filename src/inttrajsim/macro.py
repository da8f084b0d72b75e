"""Macro statistics and distribution summaries of a Recording ("macro- and micro-statistics").

Beyond the paper's tables: per movement throughput, travel time and control delay; per
approach the longest queue of each signal cycle; the bumper-to-bumper gaps of standing queues;
the lags and gaps in the oncoming stream that permissive left turners accept and reject
(:func:`permissive_gaps`); the distance of every row to the nearest other vehicle
(:func:`nearest_vehicle`); fixed-bin histograms of speed, longitudinal acceleration and
travel time, and the KL and Jensen-Shannon divergences that compare a rollout's histograms
with the ground truth's.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from . import footprints
from .intersection_map import IntersectionMap
from .metrics import Rows
from .constants import STEP_LENGTH, VEHICLE_LENGTH, VEHICLE_WIDTH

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


def gap_stats(rows: Rows, imap: IntersectionMap) -> pd.DataFrame:
    """:func:`gap_summary` of the permissive lefts' lags and gaps (:func:`permissive_gaps`): of
    all of them (``all``) and of each approach's with a permissive left turner."""
    gaps = permissive_gaps(rows, imap)
    scopes = [("all", gaps), *((a, g) for a, g in gaps.groupby("approach", sort=True))]
    return pd.DataFrame([{"scope_key": k, **gap_summary(g)} for k, g in scopes]).astype(
        {"scope_key": object})


def macro_table(vehicles: pd.DataFrame, rows: Rows, imap: IntersectionMap) -> pd.DataFrame:
    """Movement, queue, spacing and permissive-gap statistics in one long table: ``scope,
    key, statistic, value``. (The nearest-vehicle distances, :func:`nearest_vehicle`, take
    about twice the rest of an evaluation at paper scale: benchmarks/gaps.py has them, the
    sweep's realism score its per-step centre distances.)"""
    parts = []
    for scope, table, key in (("movement", movement_stats(vehicles, rows, imap), "movement"),
                              ("approach", queue_stats(rows), "approach"),
                              ("spacing", spacing_stats(rows), "scope_key"),
                              ("gaps", gap_stats(rows, imap), "scope_key")):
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


# ----------------------------------------------------------------------------- gap acceptance

#: A permissive left turner is ready to take a gap once its front is no more than this far (m)
#: before its stop line (one vehicle length): from then on the oncoming stream is presented to it.
GAP_READY_M = VEHICLE_LENGTH
#: Columns of :func:`permissive_gaps`.
GAP_COLUMNS = ("vehicle_id", "approach", "kind", "start_s", "end_s", "gap_s", "accepted",
               "censored")
_OPPOSITE = {"EB": "WB", "WB": "EB", "NB": "SB", "SB": "NB"}


def conflict_points(imap: IntersectionMap) -> pd.DataFrame:
    """Where each left turn meets the oncoming traffic it yields to: one row per (left link,
    oncoming link) for the through and right links of the opposite approach that the foe
    matrix makes its foes, with the arc lengths of the first meeting of their centre lines
    along each (``s_left``, ``s_oncoming``, m from the start of each link's approach lane) and
    the point ``x, y``. A crossing for the through lanes, the start of the merge for the
    oncoming right turn into the same exit lane. At W University Ave @ NW 17th St: the WB left
    against EB's two through lanes and EB's right, the EB left against WB's two through
    lanes."""
    records = []
    for i, j, s_left, s_oncoming in imap.conflicts:  # foes whose centre lines meet
        left, other = imap.links[int(i)], imap.links[int(j)]
        if (left.maneuver != "L" or left.approach not in _OPPOSITE
                or other.approach != _OPPOSITE[left.approach] or other.maneuver not in ("T", "R")):
            continue
        x, y = left.centre_line.point_at(s_left)
        records.append({"left_link": left.index, "oncoming_link": other.index,
                        "s_left": s_left, "s_oncoming": s_oncoming, "x": float(x),
                        "y": float(y)})
    table = pd.DataFrame.from_records(records, columns=["left_link", "oncoming_link", "s_left",
                                                        "s_oncoming", "x", "y"])
    return table.sort_values(["left_link", "oncoming_link"], ignore_index=True)


def _passage_times(values: np.ndarray, target: np.ndarray, time: np.ndarray,
                   group_start: np.ndarray, vehicle_code: np.ndarray, n: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per vehicle the first time ``values`` (per row) reaches ``target`` (per row) from below,
    linearly interpolated between the two rows, and the row that reaches it; NaN and -1 where
    it never does (or already has at the vehicle's first row)."""
    reached = np.asarray(values >= target) & ~group_start
    prev_below = np.r_[False, (values < target)[:-1]]
    hit = np.flatnonzero(reached & prev_below)
    times, rows = np.full(n, np.nan), np.full(n, -1, dtype=np.int64)
    if not len(hit):
        return times, rows
    code, first = np.unique(vehicle_code[hit], return_index=True)
    r = hit[first]
    v0, v1 = values[r - 1], values[r]
    frac = np.where(v1 > v0, (target[r] - v0) / np.where(v1 > v0, v1 - v0, 1.0), 1.0)
    times[code] = time[r - 1] + frac * (time[r] - time[r - 1])
    rows[code] = r
    return times, rows


def _permissive_runs(timeline: list[list], link: int) -> np.ndarray:
    """The runs of permissive green ``g`` of ``link``: rows (first step, first step after; inf
    for a run still on at the end of the timeline)."""
    runs, start = [], None
    for step, state in timeline:
        g = link < len(state) and state[link] == "g"
        if g and start is None:
            start = step
        elif not g and start is not None:
            runs.append((start, step))
            start = None
    if start is not None:
        runs.append((start, np.inf))
    return np.array(runs, dtype=np.float64).reshape(-1, 2)


def permissive_gaps(rows: Rows, imap: IntersectionMap) -> pd.DataFrame:
    """The lags and gaps in the oncoming stream that permissive left turners reject and accept.

    Definitions (the same for SUMO's and a model's recordings; each vehicle's signal link is
    the one it crosses its stop line on, :attr:`Rows.link` there; times are interpolated
    linearly between the 0.1 s rows):

    - *Conflict points* (:func:`conflict_points`): where a left turn's centre line first meets
      the centre line of each oncoming through or right link it yields to.
    - *Arrival* of an oncoming vehicle: the time its front, projected onto its own link's centre
      line, passes the conflict point of that link with the left turn. The oncoming *stream* of
      a left link is the sorted arrival times of all vehicles on its oncoming links, whatever
      their signal.
    - *Crossing* of a left turner: the time its front, projected onto its link, passes the first
      of its link's conflict points. A turner is counted if its link shows the permissive green
      ``g`` at the row of that passage; the run of ``g`` it crosses in is ``[g_start, g_end)``.
    - *Ready*: the latest of ``g_start``, the time its front comes within :data:`GAP_READY_M`
      of its stop line, and the crossing of the previous left turner of the same link (the one
      ahead of it in the queue).
    - Presented to the turner are the intervals of the stream between ready and its crossing:
      the *lag* from ready to the first arrival after it, then each *gap* between consecutive
      arrivals; an interval that closes before the turner crosses is *rejected*. The interval
      the turner crosses in is *accepted*: from ready (a lag) or the last arrival before the
      crossing (a gap) to the first arrival after the crossing, or to ``g_end`` where no
      oncoming vehicle arrives before it (*censored*).

    Gaps are front-to-front, at the conflict point. Returns one row per interval
    (:data:`GAP_COLUMNS`): the turner, its approach, ``lag`` or ``gap``, start and end (s),
    ``gap_s`` (end - start), accepted, censored; a turner's intervals in time order, its last
    accepted.
    """
    f = rows.frame
    n = rows.n_vehicles
    conflicts = conflict_points(imap)
    empty = pd.DataFrame({c: pd.Series(dtype=t) for c, t in zip(
        GAP_COLUMNS, (object, object, object, float, float, float, bool, bool))})
    if not len(f) or not len(conflicts):
        return empty
    time = f["step"].to_numpy(np.float64) * STEP_LENGTH
    xy = f[["x", "y"]].to_numpy(np.float64)
    code, group_start = rows.vehicle_code, rows.group_start
    ids = f["vehicle_id"].to_numpy()[group_start]
    approach = f["approach"].to_numpy()[group_start]
    # each vehicle's link: the one it crosses its stop line on (-1 if it never does)
    cross_rows = np.flatnonzero(rows.crossing)
    vcode, first = np.unique(code[cross_rows], return_index=True)
    vlink = np.full(n, -1, dtype=np.int64)
    vlink[vcode] = rows.link[cross_rows[first]]
    row_link = vlink[code]
    ready_line, _ = _passage_times(rows.along, np.full(len(f), -GAP_READY_M), time,
                                   group_start, code, n)
    parts = []
    for left, conf in conflicts.groupby("left_link", sort=True):
        left = int(left)
        runs = _permissive_runs(rows.timeline, left)
        if not len(runs):
            continue
        # the oncoming stream at the conflict points
        arrivals = []
        for other, s_other in zip(conf["oncoming_link"], conf["s_oncoming"]):
            sel = row_link == other
            if not sel.any():
                continue
            s = np.full(len(f), -np.inf)
            s[sel] = imap.links[int(other)].centre_line.project(xy[sel]).s
            t, _ = _passage_times(s, np.full(len(f), s_other), time, group_start, code, n)
            arrivals.append(t[np.isfinite(t)])
        stream = np.sort(np.concatenate(arrivals)) if arrivals else np.zeros(0)
        # the turners' crossings of their first conflict point
        sel = row_link == left
        if not sel.any():
            continue
        s = np.full(len(f), -np.inf)
        s[sel] = imap.links[left].centre_line.project(xy[sel]).s
        cross_t, cross_row = _passage_times(s, np.full(len(f), conf["s_left"].min()), time,
                                            group_start, code, n)
        turners = np.flatnonzero(cross_row >= 0)
        order = turners[np.argsort(cross_t[turners], kind="stable")]
        all_cross = cross_t[order]
        step = f["step"].to_numpy()[cross_row[order]]
        run = np.searchsorted(runs[:, 0], step, side="right") - 1
        at_g = (run >= 0) & (step < runs[np.clip(run, 0, None), 1])
        for k in np.flatnonzero(at_g):
            v, t_cross = order[k], all_cross[k]
            g_start, g_end = runs[run[k]] * STEP_LENGTH
            ready = max(g_start, all_cross[k - 1] if k else -np.inf,
                        ready_line[v] if np.isfinite(ready_line[v]) else -np.inf)
            ready = min(ready, t_cross)
            inside = stream[(stream > ready) & (stream <= t_cross)]
            after = stream[stream > t_cross]
            end = min(after[0], g_end) if len(after) else g_end
            censored = not len(after) or after[0] > g_end
            if not np.isfinite(end):  # a run of g to the end of the recording, no one after
                end = float(time.max())
            bounds = np.r_[ready, inside, end]
            m = len(bounds) - 1
            parts.append(pd.DataFrame({
                "vehicle_id": ids[v], "approach": approach[v],
                "kind": ["lag"] + ["gap"] * (m - 1), "start_s": bounds[:-1],
                "end_s": bounds[1:], "gap_s": np.diff(bounds),
                "accepted": np.arange(m) == m - 1,
                "censored": (np.arange(m) == m - 1) & censored}))
    if not parts:
        return empty
    return pd.concat(parts, ignore_index=True)[list(GAP_COLUMNS)]


#: Resolution (s) of :func:`raff_critical_gap`'s search.
RAFF_RESOLUTION_S = 0.01


def raff_critical_gap(accepted: np.ndarray, rejected: np.ndarray) -> float:
    """Raff's critical gap (s): the smallest ``t`` on a :data:`RAFF_RESOLUTION_S` grid at which
    as many accepted intervals are shorter than ``t`` as rejected ones are longer; NaN without
    both kinds."""
    accepted, rejected = np.sort(np.asarray(accepted, float)), np.sort(np.asarray(rejected, float))
    if not len(accepted) or not len(rejected):
        return np.nan
    grid = np.arange(0.0, max(accepted.max(), rejected.max()) + 2 * RAFF_RESOLUTION_S,
                     RAFF_RESOLUTION_S)
    shorter = np.searchsorted(accepted, grid, side="left")
    longer = len(rejected) - np.searchsorted(rejected, grid, side="right")
    return float(np.round(grid[np.argmax(shorter >= longer)], 6))


def gap_summary(gaps: pd.DataFrame) -> dict:
    """Counts and medians of :func:`permissive_gaps`: turners, accepted and rejected intervals
    (lags and gaps together), the median accepted and rejected interval (s), the median of the
    accepted intervals that are gaps (after at least one oncoming vehicle passed the waiting
    turner), how many accepted intervals are lags and how many are censored at the end of the
    green, and Raff's critical gap (:func:`raff_critical_gap`) of all the intervals."""
    acc, rej = gaps[gaps["accepted"]], gaps[~gaps["accepted"]]
    med = lambda x: float(np.median(x)) if len(x) else np.nan  # noqa: E731
    return {"turners": int(gaps["vehicle_id"].nunique()), "accepted": len(acc),
            "rejected": len(rej), "accepted_median_s": med(acc["gap_s"]),
            "rejected_median_s": med(rej["gap_s"]),
            "accepted_gap_median_s": med(acc.loc[acc["kind"] == "gap", "gap_s"]),
            "accepted_lags": int((acc["kind"] == "lag").sum()),
            "accepted_censored": int(acc["censored"].sum()),
            "raff_critical_gap_s": raff_critical_gap(acc["gap_s"], rej["gap_s"])}


# ----------------------------------------------------------------------------- nearest vehicle

#: Quantiles of :func:`nearest_summary`.
NEAREST_QUANTILES = (0.01, 0.05, 0.1, 0.25, 0.5)


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points ``p`` to segments ``a``-``b`` (broadcast, last axis x, y)."""
    d = b - a
    t = np.clip(((p - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-300), 0.0, 1.0)
    return np.hypot(*np.moveaxis(p - a - t[..., None] * d, -1, 0))


def footprint_distance(front_a: np.ndarray, heading_a: np.ndarray, front_b: np.ndarray,
                       heading_b: np.ndarray) -> np.ndarray:
    """The smallest distance (m) between the footprints of each pair of vehicles (front-bumper
    points (n, 2), headings (n)): :mod:`.footprints`' rectangles, 0 where they touch or
    overlap. For two disjoint convex polygons it is the smallest distance of a corner of one
    to an edge of the other."""
    fa, fb = np.asarray(front_a, dtype=np.float64), np.asarray(front_b, dtype=np.float64)
    ha, hb = np.asarray(heading_a, dtype=np.float64), np.asarray(heading_b, dtype=np.float64)
    ca = footprints.corners(fa[:, 0], fa[:, 1], ha)
    cb = footprints.corners(fb[:, 0], fb[:, 1], hb)
    depth = footprints.penetration(footprints.centres(fa[:, 0], fa[:, 1], ha), ha,
                                   footprints.centres(fb[:, 0], fb[:, 1], hb), hb)

    def corner_to_edges(p, q):  # corners of p (n, 4, 2) to the edges of q
        a, b = q[:, None], np.roll(q, -1, axis=1)[:, None]  # (n, 1, 4, 2)
        return _point_segment_distance(p[:, :, None], a, b).min(axis=(1, 2))

    distance = np.minimum(corner_to_edges(ca, cb), corner_to_edges(cb, ca))
    return np.where(depth > 0.0, 0.0, distance)


def nearest_vehicle(frame: pd.DataFrame, imap: IntersectionMap | None = None) -> pd.DataFrame:
    """Per row of a Recording table (any row order), the nearest other vehicle present at the
    same step: ``nearest_vehicle`` (its id, "" where the row's vehicle is alone),
    ``footprint_m`` (:func:`footprint_distance` between the two footprints, 0 in contact; the
    footprint headings of :func:`.footprints.footprint_headings`, a standing car aligned with
    its lane) and ``centre_m`` (the smallest distance between the footprints' centres, to
    whichever vehicle is nearest by centre); NaN where alone. Indexed like ``frame``.

    Every pair at a step is compared by centre; the footprint distance is computed only for
    the pairs whose centres are within the row's smallest centre distance plus one box
    diagonal (no other pair can be nearer: footprints lie within half a diagonal of their
    centres)."""
    n = len(frame)
    out = pd.DataFrame({"nearest_vehicle": np.full(n, "", dtype=object),
                        "footprint_m": np.full(n, np.nan), "centre_m": np.full(n, np.nan)},
                       index=frame.index)
    if n < 2:
        return out
    heading = footprints.footprint_headings(frame, imap)
    front = frame[["x", "y"]].to_numpy(np.float64)
    centre = footprints.centres(front[:, 0], front[:, 1], heading)
    step = frame["step"].to_numpy(np.int64)
    order = np.argsort(step, kind="stable")
    sorted_step = step[order]
    lo = np.searchsorted(sorted_step, step, side="left")
    count = np.searchsorted(sorted_step, step, side="right") - lo
    i = np.repeat(np.arange(n), count)
    offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    j = order[np.repeat(lo, count) + offset]
    keep = i != j
    i, j = i[keep], j[keep]
    d_centre = np.hypot(*(centre[i] - centre[j]).T)
    best_centre = np.full(n, np.inf)
    np.minimum.at(best_centre, i, d_centre)
    diagonal = float(np.hypot(VEHICLE_LENGTH, VEHICLE_WIDTH))
    near = d_centre <= best_centre[i] + diagonal
    i, j = i[near], j[near]
    d_fp = footprint_distance(front[i], heading[i], front[j], heading[j])
    pick = np.lexsort((j, d_fp, i))  # per row: the smallest distance, then the first row
    i, j, d_fp = i[pick], j[pick], d_fp[pick]
    first = np.r_[True, i[1:] != i[:-1]]
    rows_i = i[first]
    vid = frame["vehicle_id"].to_numpy()
    nearest = out["nearest_vehicle"].to_numpy().copy()
    nearest[rows_i] = vid[j[first]]
    fp = np.full(n, np.nan)
    fp[rows_i] = d_fp[first]
    out["nearest_vehicle"] = nearest
    out["footprint_m"] = fp
    out["centre_m"] = np.where(np.isfinite(best_centre), best_centre, np.nan)
    return out


def nearest_summary(nearest: pd.DataFrame) -> dict:
    """The distribution of :func:`nearest_vehicle` over the rows that have a neighbour: how
    many rows, the share in footprint contact (distance 0), and the quantiles
    :data:`NEAREST_QUANTILES` of the footprint and centre distances (m)."""
    have = nearest[np.isfinite(nearest["footprint_m"])]
    out = {"rows": len(have),
           "contact_share": float((have["footprint_m"] <= 0.0).mean()) if len(have) else np.nan}
    for column, name in (("footprint_m", "footprint"), ("centre_m", "centre")):
        values = have[column].to_numpy()
        for q in NEAREST_QUANTILES:
            out[f"{name}_p{int(round(q * 100)):02d}_m"] = (float(np.quantile(values, q))
                                                          if len(values) else np.nan)
    return out
