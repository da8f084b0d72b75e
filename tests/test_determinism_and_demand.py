"""Determinism of the ground truth and the calibration of the demand."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pandas as pd
import pytest

from inttrajsim.groundtruth import record_ground_truth
from inttrajsim.scales import DEFAULT_SEED, SCALES, eval_seed
from inttrajsim.scenario import Scenario, generate_demand


def test_same_seed_same_table_other_seed_other_table(short_recording, imap, paper_plan):
    frame = short_recording.frame
    again = record_ground_truth(Scenario(paper_plan, 1, 400.0), imap, progress=False,
                                diagnostics=True).frame
    pd.testing.assert_frame_equal(frame, again)
    other = record_ground_truth(Scenario(paper_plan, 2, 400.0), imap, progress=False).frame
    assert len(other) != len(frame) or not other[["x", "y"]].equals(frame[["x", "y"]])


def movements_of(routes, imap):
    counts: dict[tuple[str, str], int] = {}
    for vehicle in ET.parse(routes).getroot().iter("vehicle"):
        edges = vehicle.find("route").get("edges").split()
        key = imap.movement_of_route(edges)
        counts[key] = counts.get(key, 0) + 1
    return counts


@pytest.mark.parametrize("seed", [eval_seed(DEFAULT_SEED), 7])
def test_evaluation_demand_is_calibrated(seed, imap):
    """4000 s bring 1026 +- 10% vehicles (the paper's evaluation), every movement within 25% of
    the mean of the nine."""
    counts = movements_of(generate_demand(seed, SCALES["paper"].eval_duration), imap)
    total = sum(counts.values())
    assert len(counts) == 9
    assert abs(total - 1026) <= 0.10 * 1026, total
    mean = total / 9
    assert all(abs(n - mean) <= 0.25 * mean for n in counts.values()), counts
