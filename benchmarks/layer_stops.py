"""Where the safety layers' stoppages come from (issue 26), on the validation demands only.

    python benchmarks/layer_stops.py [--seeds 7] [--plan paper] [--workers 1]

For every validation demand (paper scale, seed + 1000; the evaluation seeds and the what-if
plans are not used here): the recommended driver with ``give_way`` and ``keep_clear``, each
layer's step lengths logged per vehicle and step. For the vehicles the paper's metrics flag with
a mid-intersection or a pre-stopbar stoppage, each standing episode (speed under 0.5 m/s, in the
junction or before it) is put down to the last layer that shortened one of the vehicle's steps
in the 1.5 s before it began, or to the model where neither did; and every standing vehicle
step to the layer that shortened it, or to the model (the layers left its own short step alone).
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

#: Below this speed (m/s) a vehicle stands; the 15 steps (1.5 s) before an episode are searched.
STANDING_MPS, BEFORE_STEPS = 0.5, 15
FLAGS = {"mid_intersection_stoppage": True, "pre_stopbar_stoppage": False}  # -> in junction


class Logged:
    """A layer whose every call's step lengths, before and after, are kept by scene step."""

    def __init__(self, layer, log: dict, key: str) -> None:
        self.layer, self.log, self.key = layer, log, key

    def __getattr__(self, name: str):  # the sidecar reads the layer's counters
        return getattr(self.layer, name)

    def __call__(self, scene, step, *rest):
        out = self.layer(scene, step, *rest)
        ids = np.asarray(scene.vehicle_ids)[np.asarray(scene.controlled, dtype=bool)]
        self.log.setdefault(scene.step, {})[self.key] = (
            ids, np.hypot(*np.asarray(step).T), np.hypot(*np.asarray(out).T))
        return out


def run(job: tuple[int, str]) -> pd.DataFrame:
    """One rollout of ``job`` = (demand seed, plan): one row per standing episode and cause."""
    import torch

    from inttrajsim.closed_loop import simulate
    from inttrajsim.drivers import make_driver
    from inttrajsim.evaluation import evaluate
    from inttrajsim.intersection_map import IntersectionMap
    from inttrajsim.scales import SCALES, eval_seed
    from inttrajsim.scenario import Scenario, load_plan

    torch.set_num_threads(1)
    seed, plan = job
    imap = IntersectionMap()
    scenario = Scenario(load_plan(plan, n_links=imap.n_links), eval_seed(seed),
                        SCALES["paper"].eval_duration)
    driver = make_driver("inttrajsim", imap=imap, rules=("give_way", "keep_clear"))
    log: dict = {}
    driver.give_way = Logged(driver.give_way, log, "give_way")
    driver.keep_clear = Logged(driver.keep_clear, log, "keep_clear")
    recording = simulate(scenario, driver, imap, progress=False)
    vehicles = evaluate(recording, imap).vehicles
    parts = []
    for t, d in log.items():
        ids, planned, after_gw = d["give_way"]
        after_kc = d["keep_clear"][2]
        parts.append(pd.DataFrame({"step": t, "vehicle_id": ids, "planned": planned,
                                   "give_way": after_gw, "keep_clear": after_kc}))
    steps = pd.concat(parts)
    steps["cause"] = np.select([steps["give_way"] < steps["planned"] - 1e-6,
                                steps["keep_clear"] < steps["give_way"] - 1e-6],
                               ["give_way", "keep_clear"], "model")
    frame = recording.frame.merge(steps[["step", "vehicle_id", "cause"]],
                                  on=["step", "vehicle_id"], how="inner")
    frame = frame.sort_values(["vehicle_id", "step"])
    rows = []
    for flag, in_junction in FLAGS.items():
        flagged = set(vehicles.loc[vehicles[flag].astype(bool), "vehicle_id"])
        for vid, t in frame[frame["vehicle_id"].isin(flagged)].groupby("vehicle_id"):
            t = t.reset_index(drop=True)
            stand = ((t["speed"] < STANDING_MPS) & (t["in_junction"] == in_junction)).to_numpy()
            cause = t["cause"].to_numpy()
            for i in np.flatnonzero(stand & ~np.r_[False, stand[:-1]]):
                before = cause[max(i - BEFORE_STEPS, 0):i + 1]
                layers = before[before != "model"]
                rows.append({"seed": seed, "plan": plan, "stoppage": flag, "vehicle_id": vid,
                             "started by": layers[-1] if len(layers) else "model",
                             **{f"standing steps, {c}": int((stand & (cause == c)).sum())
                                for c in ("model", "give_way", "keep_clear")}})
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[7])
    parser.add_argument("--plan", default="paper")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        episodes = pd.concat(list(pool.map(run, [(s, args.plan) for s in args.seeds])))
    pd.set_option("display.width", 200)
    print("standing episodes by what started them:")
    print(pd.crosstab(episodes["stoppage"], episodes["started by"], margins=True).to_string())
    # each vehicle's standing steps once per stoppage kind (its episodes repeat the totals)
    per_vehicle = episodes.drop_duplicates(["seed", "stoppage", "vehicle_id"])
    print("\nstanding vehicle steps by what limited the step:")
    print(per_vehicle.groupby("stoppage")[[c for c in episodes if c.startswith("standing")]]
          .sum().to_string())


if __name__ == "__main__":
    main()
