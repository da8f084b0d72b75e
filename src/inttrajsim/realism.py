"""A realism score across rollouts, in the spirit of the Waymo sim-agents meta-metric
(Montali et al., arXiv 2305.12032): how much of SUMO's behaviour a driver's distribution covers.

For one demand, SUMO's ground truth and K rollouts of a driver (K repetitions of a sampling
driver, or the one rollout of a deterministic one): for every vehicle both have, the driver's
K rollouts give a histogram per per-step quantity (:data:`QUANTITIES`, fixed bins, additive
smoothing :data:`SMOOTHING`), and SUMO's values of that vehicle are scored by their mean log
likelihood under it; per-vehicle events (:data:`EVENTS`) are Bernoulli terms, the driver's
probability of the event being its share of the K rollouts (smoothed), scored by the
likelihood of what SUMO's vehicle did. Each term is exp(mean log likelihood over vehicles), in
(0, 1]; the score is their weighted sum with :data:`WEIGHTS`.

Per-step quantities: longitudinal speed (signed), smoothed longitudinal acceleration (the
metrics module's), distance to the nearest other vehicle's centre at the same step, and
distance to the nearest lane centre line (off-lane). TTC is left out: it is an event count that
the tables report; the nearest-vehicle distance covers closeness. Events: a collision (centres
closer than the vehicle width at some step: the two 5 m x 1.8 m boxes then overlap whatever
their headings, so this is a lower bound on collisions), leaving off the map, and a red-light
violation (the metrics module's).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .intersection_map import IntersectionMap
from .constants import VEHICLE_WIDTH
from .metrics import Rows

#: Per-step quantities and their bin edges (values beyond the ends fall in the end bins).
QUANTITIES: dict[str, np.ndarray] = {
    "speed_mps": np.arange(-4.0, 20.0 + 1e-9, 0.5),
    "accel_mps2": np.arange(-10.0, 10.0 + 1e-9, 0.5),
    "nearest_vehicle_m": np.arange(0.0, 50.0 + 1e-9, 1.0),
    "off_lane_m": np.arange(0.0, 5.0 + 1e-9, 0.25),
}
EVENTS = ("collision", "off_map", "red_light_violation")
#: Weights of the terms (sum 1): kinematics and interaction first, as in the Waymo metric,
#: then map adherence and the safety events.
WEIGHTS: dict[str, float] = {"speed_mps": 0.15, "accel_mps2": 0.15, "nearest_vehicle_m": 0.2,
                             "off_lane_m": 0.15, "collision": 0.15, "off_map": 0.1,
                             "red_light_violation": 0.1}
#: Pseudo-count added to every histogram bin and to both outcomes of an event.
SMOOTHING = 0.5
#: Farther vehicles (and none at all) count as this far (m): the last bin.
NEAREST_CAP_M = 50.0


def step_quantities(rows: Rows, vehicles: pd.DataFrame, imap: IntersectionMap
                    ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per row: vehicle, the :data:`QUANTITIES`; per vehicle: the :data:`EVENTS` flags. From
    an evaluation's rows and vehicles (:func:`.evaluation.evaluate`: the per-vehicle flags and
    ``exit`` are not computed again)."""
    f = rows.frame
    xy = f[["x", "y"]].to_numpy()
    nearest = np.full(len(f), NEAREST_CAP_M)
    steps = f["step"].to_numpy()
    order = np.argsort(steps, kind="stable")
    bounds = np.flatnonzero(np.r_[True, np.diff(steps[order]) != 0, True])
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        idx = order[lo:hi]
        if len(idx) < 2:
            continue
        d = np.linalg.norm(xy[idx, None] - xy[None, idx], axis=-1)
        np.fill_diagonal(d, np.inf)
        nearest[idx] = np.minimum(d.min(axis=1), NEAREST_CAP_M)
    per_row = pd.DataFrame({
        "vehicle_id": f["vehicle_id"].to_numpy(), "speed_mps": rows.signed_speed,
        "accel_mps2": rows.smoothed_accel, "nearest_vehicle_m": nearest,
        "off_lane_m": imap.match(xy).distance})
    collided = per_row.groupby("vehicle_id")["nearest_vehicle_m"].min() < VEHICLE_WIDTH
    flags = pd.DataFrame({
        "vehicle_id": vehicles["vehicle_id"].to_numpy(),
        "red_light_violation": vehicles["red_light_violation"].to_numpy(),
        "off_map": (vehicles["exit"] == "off_map").to_numpy()}).set_index("vehicle_id")
    flags["collision"] = collided.reindex(flags.index).fillna(False).astype(bool)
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
