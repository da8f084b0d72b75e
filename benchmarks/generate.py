"""Benchmark of the ground-truth recorder: simulated seconds per wall second and rows per second.

    python benchmarks/generate.py            # the 4000 s paper-scale evaluation recording
    python benchmarks/generate.py --train    # also the 21600 s training recording (goal < 180 s)

Times the whole path of `inttrajsim generate` for one recording (SUMO run with libsumo, post-
processing, map matching, parquet write) with the demand and network already cached, and
prints one line per recording.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from inttrajsim.groundtruth import record_ground_truth
from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.recording import write_recording
from inttrajsim.scales import DEFAULT_SEED, SCALES, eval_seed
from inttrajsim.scenario import Scenario, generate_demand, load_plan


def bench(name: str, scenario: Scenario, imap: IntersectionMap) -> None:
    generate_demand(scenario.seed, scenario.duration)  # cached: not part of the timing
    start = time.perf_counter()
    recording = record_ground_truth(scenario, imap, progress=False)
    frame, meta = recording.frame, recording.meta
    simulated = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        write_recording(recording, tmp)
    wall = time.perf_counter() - start
    sim_s = meta["end_time_s"]
    print(f"{name}: {scenario.duration:g} s demand ({sim_s:g} s simulated), "
          f"{meta['vehicles']['inserted']} vehicles, {len(frame)} rows | wall {wall:.1f} s "
          f"(SUMO + processing {simulated - start:.1f} s, write {wall - (simulated - start):.1f} s)"
          f" | {sim_s / wall:.0f} simulated s per wall s | {len(frame) / wall:,.0f} rows/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", action="store_true", help="also time the training recording")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args()
    imap = IntersectionMap()
    plan = load_plan("paper", n_links=imap.n_links)
    paper = SCALES["paper"]
    bench("eval", Scenario(plan, eval_seed(args.seed), paper.eval_duration), imap)
    if args.train:
        bench("train", Scenario(plan, args.seed, paper.train_duration), imap)


if __name__ == "__main__":
    main()
