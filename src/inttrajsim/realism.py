"""A realism score across rollouts: the Waymo sim-agents meta-metric (Montali et al., arXiv
2305.12032) on this intersection: how much of SUMO's behaviour a driver's distribution covers.

For one demand, SUMO's ground truth and K rollouts of a driver of the same demand: for every
vehicle both have, the driver's K rollouts give a histogram per per-step quantity
(:data:`QUANTITIES`, fixed bins, additive smoothing :data:`SMOOTHING`), and SUMO's values of
that vehicle are scored by their mean log likelihood under it; per-vehicle events
(:data:`EVENTS`) are Bernoulli terms, the driver's probability of the event being its share of
the K rollouts (smoothed), scored by the likelihood of what SUMO's vehicle did. Each term is
exp(mean log likelihood over vehicles), in (0, 1]; the score is their weighted sum with
:data:`WEIGHTS`, the 2025 challenge's weights (:data:`WAYMO_2025_WEIGHTS`, mapped onto these
terms by :data:`WAYMO_TERMS`).

Per-step quantities (:func:`step_quantities`): longitudinal speed (signed), smoothed
longitudinal acceleration (the metrics module's), distance between the footprint centres of
the vehicle and the nearest other vehicle at the same step, time to collision with the vehicle
ahead (:func:`time_to_collision`), and distance to the nearest lane centre line (off-lane).
Footprints are :mod:`.footprints`' 5 m x 1.8 m rectangles behind the front bumper, with that
module's headings (a standing car aligned with its lane). Events: a footprint collision (the
vehicle's rectangle overlapped another's at some step: the evaluation's ``footprint_contact``),
leaving off the map, and a red-light violation (the metrics module's).

The ceiling a driver's score is read against (sweep.realism_table) is SUMO against SUMO: the
same demand run by SUMO with other seeds, scored as a driver's rollouts are.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .constants import VEHICLE_LENGTH, VEHICLE_WIDTH
from .footprints import centres, footprint_headings
from .intersection_map import IntersectionMap
from .metrics import Rows

#: Farther vehicles (and none at all) count as this far (m): the last bin.
NEAREST_CAP_M = 50.0
#: Larger times to collision, and no vehicle ahead or none closing in, count as this (s): the
#: last bin. The 2025 challenge's cap and bins (MAXIMUM_TIME_TO_COLLISION, 10 bins over 0-5 s).
TTC_CAP_S = 5.0
#: Per-step quantities and their bin edges (values beyond the ends fall in the end bins).
QUANTITIES: dict[str, np.ndarray] = {
    "speed_mps": np.arange(-4.0, 20.0 + 1e-9, 0.5),
    "accel_mps2": np.arange(-10.0, 10.0 + 1e-9, 0.5),
    "nearest_vehicle_m": np.arange(0.0, NEAREST_CAP_M + 1e-9, 1.0),
    "ttc_s": np.arange(0.0, TTC_CAP_S + 1e-9, 0.5),
    "off_lane_m": np.arange(0.0, 5.0 + 1e-9, 0.25),
}
EVENTS = ("collision", "off_map", "red_light_violation")
#: Version of what :func:`step_quantities` computes, stored with its results (sweep): results
#: of an older version are computed again. 2: TTC, footprint collisions, centre distances;
#: 3: footprints along each vehicle's path (:func:`.footprints.path_headings`).
QUANTITIES_VERSION = 3
#: The meta-metric weights of the Waymo Open Sim Agents Challenge 2025, as configured in
#: waymo-research/waymo-open-dataset, src/waymo_open_dataset/wdl_limited/sim_agents_metrics/
#: challenge_2025_sim_agents_config.textproto (``metametric_weight`` of each feature):
#: kinematic 0.20, interactive 0.45, map-based 0.35.
WAYMO_2025_WEIGHTS: dict[str, float] = {
    "linear_speed": 0.05, "linear_acceleration": 0.05, "angular_speed": 0.05,
    "angular_acceleration": 0.05,
    "distance_to_nearest_object": 0.10, "collision_indication": 0.25, "time_to_collision": 0.10,
    "distance_to_road_edge": 0.05, "offroad_indication": 0.25, "traffic_light_violation": 0.05,
}
#: Each term here and the Waymo features whose weights it takes. Vehicles here follow their
#: lanes' curves, so the angular terms have no counterpart of their own: each goes to its
#: longitudinal twin (kinematic: speed 0.10, acceleration 0.10). Off the map is Waymo's
#: off-road, the distance off the lane centre its distance to the road edge.
WAYMO_TERMS: dict[str, tuple[str, ...]] = {
    "speed_mps": ("linear_speed", "angular_speed"),
    "accel_mps2": ("linear_acceleration", "angular_acceleration"),
    "nearest_vehicle_m": ("distance_to_nearest_object",),
    "collision": ("collision_indication",),
    "ttc_s": ("time_to_collision",),
    "off_map": ("offroad_indication",),
    "off_lane_m": ("distance_to_road_edge",),
    "red_light_violation": ("traffic_light_violation",),
}
#: Weights of the terms (sum 1).
WEIGHTS: dict[str, float] = {term: sum(WAYMO_2025_WEIGHTS[f] for f in features)
                             for term, features in WAYMO_TERMS.items()}
#: The terms of each of Waymo's three groups.
GROUPS: dict[str, tuple[str, ...]] = {
    "kinematic": ("speed_mps", "accel_mps2"),
    "interactive": ("nearest_vehicle_m", "collision", "ttc_s"),
    "map": ("off_map", "off_lane_m", "red_light_violation"),
}
#: Pseudo-count added to every histogram bin and to both outcomes of an event (the bins and
#: this are this module's own; the challenge's are coarser, with a pseudo-count of 0.1).
SMOOTHING = 0.5
#: A vehicle ahead, for the time to collision (the challenge's interaction_features): its
#: heading within this of the vehicle's (rad) ...
AHEAD_MAX_HEADING_RAD = np.radians(75.0)
#: ... and within this (rad) where it overlaps the vehicle's straight trail by less than
#: :data:`AHEAD_SMALL_OVERLAP_M` (m) sideways.
AHEAD_SMALL_OVERLAP_HEADING_RAD = np.radians(10.0)
AHEAD_SMALL_OVERLAP_M = 0.5
#: Same-step pairs handled at once (memory bound of :func:`_neighbours`).
PAIRS_PER_CHUNK = 2_000_000


def time_to_collision(offset: np.ndarray, heading: np.ndarray, other_heading: np.ndarray,
                      speed: np.ndarray, other_speed: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (a vehicle, another at the same step): the time (s) until the vehicle's
    footprint reaches the other's if both keep their speeds (capped at :data:`TTC_CAP_S`, the
    cap also where the vehicle does not close in) and the gap (m) between them, both infinite
    where the other is not ahead. ``offset``: (n, 2) the other's footprint centre minus the
    vehicle's; speeds along each one's heading.

    As the 2025 challenge's time to collision with the object in front: the other lies ahead
    of the vehicle's front, overlaps its straight trail sideways, and heads within
    :data:`AHEAD_MAX_HEADING_RAD` of it (within :data:`AHEAD_SMALL_OVERLAP_HEADING_RAD` where
    the overlap is below :data:`AHEAD_SMALL_OVERLAP_M`); the gap is from the vehicle's front
    to the other's nearest corner along the vehicle's heading, closed at the difference of
    their speeds. So it covers the leader and anything standing or driving in the vehicle's
    path; a vehicle crossing at a right angle is left to the TTC events (metrics.ttc_events)."""
    half_length, half_width = VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2
    cos, sin = np.cos(heading), np.sin(heading)
    along = offset[:, 0] * cos + offset[:, 1] * sin
    across = -offset[:, 0] * sin + offset[:, 1] * cos
    turn = np.abs(np.angle(np.exp(1j * (other_heading - heading))))
    c, s = np.abs(np.cos(turn)), np.abs(np.sin(turn))
    gap = along - half_length - (half_length * c + half_width * s)
    overlap = np.abs(across) - half_width - (half_length * s + half_width * c)  # < 0: overlap
    ahead = ((gap > 0.0) & (turn <= AHEAD_MAX_HEADING_RAD) & (overlap < 0.0)
             & ((overlap < -AHEAD_SMALL_OVERLAP_M) | (turn <= AHEAD_SMALL_OVERLAP_HEADING_RAD)))
    closing = speed - other_speed
    ttc = np.where(closing > 0.0, gap / np.where(closing > 0.0, closing, 1.0), TTC_CAP_S)
    return np.where(ahead, np.minimum(ttc, TTC_CAP_S), np.inf), np.where(ahead, gap, np.inf)


def _neighbours(step: np.ndarray, centre: np.ndarray, heading: np.ndarray, speed: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per row: the distance (m) to the nearest other footprint centre at the same step
    (capped at :data:`NEAREST_CAP_M`) and the time to collision with the nearest vehicle ahead
    (:func:`time_to_collision`; :data:`TTC_CAP_S` without one)."""
    nearest, ttc = np.full(len(step), NEAREST_CAP_M), np.full(len(step), TTC_CAP_S)
    if not len(step):
        return nearest, ttc
    order = np.argsort(step, kind="stable")
    bounds = np.flatnonzero(np.r_[True, np.diff(step[order]) != 0, True])
    size = np.diff(bounds)
    # Every row paired with every row of its step (a step holds tens of vehicles: no spatial
    # prefilter is worth it), whole steps of about PAIRS_PER_CHUNK pairs at a time.
    pairs_before = np.r_[0, np.cumsum(size.astype(np.int64) ** 2)]
    starts = np.unique(np.searchsorted(pairs_before, np.arange(0, pairs_before[-1],
                                                               PAIRS_PER_CHUNK), "right") - 1)
    for g0, g1 in zip(starts, np.r_[starts[1:], len(size)]):
        row = order[bounds[g0]:bounds[g1]]
        n = np.repeat(size[g0:g1], size[g0:g1])  # per row: how many rows its step has
        first = np.repeat(bounds[g0:g1] - bounds[g0], size[g0:g1])
        a = np.repeat(np.arange(len(row)), n)
        b = np.repeat(first, n) + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        keep = a != b
        a, b = row[a[keep]], row[b[keep]]
        if not len(a):
            continue
        offset = centre[b] - centre[a]
        segment = np.flatnonzero(np.r_[True, a[1:] != a[:-1]])  # pairs of one row together
        nearest[a[segment]] = np.minimum(
            np.minimum.reduceat(np.hypot(offset[:, 0], offset[:, 1]), segment), NEAREST_CAP_M)
        pair_ttc, gap = time_to_collision(offset, heading[a], heading[b], speed[a], speed[b])
        ahead = np.flatnonzero(np.isfinite(gap))
        closest = ahead[np.lexsort((gap[ahead], a[ahead]))]  # per row, the smallest gap first
        closest = closest[np.unique(a[closest], return_index=True)[1]]
        ttc[a[closest]] = pair_ttc[closest]
    return nearest, ttc


def step_quantities(rows: Rows, vehicles: pd.DataFrame, imap: IntersectionMap
                    ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per row: vehicle, the :data:`QUANTITIES`; per vehicle: the :data:`EVENTS` flags. From
    an evaluation's rows and vehicles (:func:`.evaluation.evaluate`: the per-vehicle flags,
    ``exit`` and ``footprint_contact`` are not computed again)."""
    f = rows.frame
    xy = f[["x", "y"]].to_numpy()
    heading = footprint_headings(f, imap)
    speed = np.nan_to_num(rows.signed_speed)  # no speed known: standing, for the TTC
    nearest, ttc = _neighbours(f["step"].to_numpy(), centres(f["x"], f["y"], heading),
                               heading, speed)
    per_row = pd.DataFrame({
        "vehicle_id": f["vehicle_id"].to_numpy(), "speed_mps": rows.signed_speed,
        "accel_mps2": rows.smoothed_accel, "nearest_vehicle_m": nearest, "ttc_s": ttc,
        "off_lane_m": imap.match(xy).distance})
    flags = pd.DataFrame({
        "vehicle_id": vehicles["vehicle_id"].to_numpy(),
        "collision": vehicles["footprint_contact"].to_numpy(dtype=bool),
        "off_map": (vehicles["exit"] == "off_map").to_numpy(),
        "red_light_violation": vehicles["red_light_violation"].to_numpy(dtype=bool),
    }).set_index("vehicle_id")
    return per_row, flags


def _bins(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)


def realism_score(truth: tuple[pd.DataFrame, pd.DataFrame],
                  rollouts: list[tuple[pd.DataFrame, pd.DataFrame]]) -> dict[str, float]:
    """Each term's likelihood score and the weighted ``score``, from :func:`step_quantities`
    of SUMO's recording and of the driver's K rollouts of the same demand; ``vehicles``: how
    many vehicles both have."""
    truth_rows, truth_flags = truth
    ids = set(truth_flags.index)
    for _, flags in rollouts:
        ids &= set(flags.index)
    ids = sorted(ids)
    result: dict[str, float] = {"vehicles": float(len(ids)), "rollouts": float(len(rollouts))}
    if not ids:
        return {**result, **{k: float("nan") for k in (*WEIGHTS, "score")}}
    code = {v: i for i, v in enumerate(ids)}
    for name, edges in QUANTITIES.items():
        n_bins = len(edges) - 1
        counts = np.zeros((len(ids), n_bins))
        for rows, _ in rollouts:
            part = rows[rows["vehicle_id"].isin(code) & np.isfinite(rows[name])]
            np.add.at(counts, (part["vehicle_id"].map(code).to_numpy(),
                               _bins(part[name].to_numpy(), edges)), 1.0)
        prob = (counts + SMOOTHING) / (counts.sum(1, keepdims=True) + SMOOTHING * n_bins)
        part = truth_rows[truth_rows["vehicle_id"].isin(code) & np.isfinite(truth_rows[name])]
        log_p = np.log(prob[part["vehicle_id"].map(code).to_numpy(),
                            _bins(part[name].to_numpy(), edges)])
        per_vehicle = pd.Series(log_p).groupby(part["vehicle_id"].to_numpy()).mean()
        result[name] = float(np.exp(per_vehicle.mean()))
    k = len(rollouts)
    for event in EVENTS:
        hits = sum(flags.loc[ids, event].to_numpy(dtype=float) for _, flags in rollouts)
        p = (hits + SMOOTHING) / (k + 2 * SMOOTHING)
        happened = truth_flags.loc[ids, event].to_numpy(dtype=bool)
        result[event] = float(np.exp(np.mean(np.log(np.where(happened, p, 1.0 - p)))))
    result["score"] = float(sum(WEIGHTS[t] * result[t] for t in WEIGHTS))
    return result
