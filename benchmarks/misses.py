"""Where a rollout's unsafe decelerations and reversing come from: the rows behind two metrics.

    python benchmarks/misses.py ROLLOUT_FOLDER [ROLLOUT_FOLDER ...]

For each recording (e.g. a validation rollout of benchmarks/recipes.py under data/paper/recipes/)
prints, for the vehicles the metric flags: the signal state and the distance to the stop line
where it first flags them, the smoothed deceleration there and the largest 0.1 s speed drop
around it (a jump between two plans shows as a drop far above the smoothed value); for
reversing, the backward speed, the length and backward travel of each reversing run and
whether the vehicle stood (speed below 0.1 m/s) throughout it. Use it on validation rollouts,
not on the evaluation seeds.
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from inttrajsim.constants import STEP_LENGTH
from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.metrics import FLAGS, rows_of
from inttrajsim.recording import read_recording

#: Bins (m) of the distance past the stop line where a vehicle is first flagged.
ALONG_BINS = [-100.0, -40.0, -20.0, -10.0, -3.0, 0.0, 5.0, 20.0, 100.0]


def first_rows(flag: np.ndarray, vehicle_code: np.ndarray) -> np.ndarray:
    """The first flagged row of every flagged vehicle."""
    rows = np.flatnonzero(flag)
    return pd.Series(rows).groupby(vehicle_code[rows]).first().to_numpy()


def _bins(along: np.ndarray) -> str:
    counts = pd.cut(pd.Series(along), ALONG_BINS).value_counts().sort_index()
    return ", ".join(f"({i.left:g}, {i.right:g}]: {c}" for i, c in counts.items() if c)


def runs_of(flag: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` of every run of True (rows sorted by vehicle then step, so a run never
    spans two vehicles: the reversing flag needs 11 rows of one vehicle)."""
    edges = np.diff(np.r_[0, flag.astype(np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def report(folder: str, imap: IntersectionMap) -> None:
    rows = rows_of(read_recording(folder), imap)
    f = rows.frame
    speed, along = f["speed"].to_numpy(), rows.along
    n = f["vehicle_id"].nunique()
    print(f"\n{folder}: {n} vehicles")

    unsafe = FLAGS["unsafe_deceleration"].rows(rows, imap)
    first = first_rows(unsafe, rows.vehicle_code)
    print(f"unsafe deceleration: {len(first)} vehicles ({100 * len(first) / n:.1f} %)")
    if len(first):
        drops = [np.max(-np.diff(speed[max(r - 5, 0):r + 6])) / STEP_LENGTH for r in first]
        print("  signal at the first flagged row:",
              pd.Series(f["signal"].to_numpy()[first]).value_counts().to_dict())
        print("  distance past the stop line (m):",
              _bins(along[first]))
        print(f"  speed there: median {np.median(speed[first]):.1f} m/s; smoothed decel. median "
              f"{-np.median(rows.smoothed_accel[first]):.2f} m/s^2; largest 0.1 s drop around it "
              f"median {np.median(drops):.2f}, p90 {np.percentile(drops, 90):.2f} m/s^2")

    hardest = -pd.Series(rows.smoothed_accel).groupby(rows.vehicle_code).min()
    print("  hardest smoothed braking per vehicle (m/s^2): "
          + ", ".join(f"p{q} {np.nanpercentile(hardest, q):.2f}" for q in (50, 90, 95, 99)))

    reversing = FLAGS["reversing"].rows(rows, imap)
    first = first_rows(reversing, rows.vehicle_code)
    print(f"reversing: {len(first)} vehicles ({100 * len(first) / n:.1f} %)")
    if len(first):
        print("  signal at the first flagged row:",
              pd.Series(f["signal"].to_numpy()[first]).value_counts().to_dict())
        print("  distance past the stop line (m):", _bins(along[first]))
        runs = runs_of(reversing)
        back = np.array([-rows.signed_speed[a:b].sum() * STEP_LENGTH for a, b in runs])
        length = np.array([b - a for a, b in runs]) * STEP_LENGTH
        standing = np.mean([speed[a:b].max() < 0.1 for a, b in runs])
        print(f"  {len(runs)} runs: backward speed median "
              f"{-100 * np.median(rows.signed_speed[reversing]):.2f} cm/s; run length median "
              f"{np.median(length):.1f} s, p90 {np.percentile(length, 90):.1f} s; backward travel "
              f"median {100 * np.median(back):.1f} cm, p90 {100 * np.percentile(back, 90):.1f} cm; "
              f"standing throughout: {100 * standing:.0f} % of the runs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", help="recording folders")
    args = parser.parse_args()
    imap = IntersectionMap()
    for folder in args.folders:
        report(folder, imap)


if __name__ == "__main__":
    main()
