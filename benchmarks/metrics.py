"""Benchmark of `inttrajsim evaluate`: seconds to evaluate a paper-scale evaluation recording.

    python benchmarks/metrics.py [RECORDING_DIR]   # default data/paper/eval (make reproduce)

Times the whole evaluation in memory (per-row quantities, the six metrics, crossing and
rear-end TTC, macro statistics, distributions) on the recording as it is, and on a denser
copy with every vehicle duplicated 3.5 m to its side under another id (about twice the rows
and four times the candidate TTC pairs), for headroom against busier rollouts.
Goal: a 4000 s recording of about 650k rows in under 10 s on 2 cores.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pandas as pd

from inttrajsim.evaluation import evaluate
from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.recording import Recording, read_recording


def bench(name: str, recording: Recording, imap: IntersectionMap) -> None:
    frame = recording.frame
    start = time.perf_counter()
    result = evaluate(recording, imap)
    wall = time.perf_counter() - start
    print(f"{name}: {len(frame):,} rows, {frame['vehicle_id'].nunique()} vehicles, "
          f"{len(result.events)} TTC events | {wall:.1f} s | {len(frame) / wall:,.0f} rows/s")


def main() -> None:
    rec = sys.argv[1] if len(sys.argv) > 1 else "data/paper/eval"
    recording = read_recording(rec)
    imap = IntersectionMap()
    bench(rec, recording, imap)
    frame = recording.frame
    twin = frame.copy()
    twin["vehicle_id"] = twin["vehicle_id"] + "_twin"
    normal = np.column_stack([-np.sin(twin["heading"]), np.cos(twin["heading"])])
    twin[["x", "y"]] = twin[["x", "y"]].to_numpy() + 3.5 * normal
    bench(f"{rec} + side-by-side twins",
          Recording(pd.concat([frame, twin], ignore_index=True), recording.meta), imap)


if __name__ == "__main__":
    main()
