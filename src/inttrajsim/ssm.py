"""Cross-check of our TTC events against SUMO's own SSM device (Surrogate Safety Measures).

The recording's scenario is rerun with every vehicle carrying an SSM device (TTC threshold
1.0 s, deterministic equipment); the rerun's trajectories are checked to be identical to the
recording's, so both measures judge the same traffic. SSM extrapolates each vehicle along its
route lanes at its current speed and, for crossing and merging paths, compares the estimated
times at which the two vehicles occupy the conflict area; our TTC asks when two 5 m x 1.8 m
boxes moving along the paths the vehicles actually drove would overlap.
"""

from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import pandas as pd

from .errors import InputError
from .groundtruth import record_ground_truth
from .intersection_map import IntersectionMap
from .metrics import TTC_THRESHOLD_S, rows_of, ttc_events
from .recording import COLUMNS, Recording
from .scenario import scenario_from_metadata

#: SSM encounter type codes of SUMO (MSDevice_SSM::EncounterType) that this report names.
SSM_TYPES = {2: "following", 3: "following", 4: "following", 5: "merging", 6: "merging",
             7: "merging", 8: "merging", 9: "crossing", 10: "crossing", 11: "crossing"}
#: How far ahead (s) our TTC is searched when reporting our minimum for SSM's conflict pairs.
CROSS_CHECK_HORIZON_S = 5.0


def ssm_options(output: Path) -> list[str]:
    return ["--device.ssm.probability", "1", "--device.ssm.deterministic", "true",
            "--device.ssm.measures", "TTC", "--device.ssm.thresholds", str(TTC_THRESHOLD_S),
            "--device.ssm.trajectories", "false", "--device.ssm.range", "50",
            "--device.ssm.file", str(output)]


def parse_ssm(path: Path) -> pd.DataFrame:
    """One row per unordered vehicle pair of SSM's conflicts: ``vehicle_a, vehicle_b, type,
    min_ttc_s, time_s``."""
    records = []
    for conflict in ET.parse(path).getroot().iter("conflict"):
        ttc = conflict.find("minTTC")
        if ttc is None or ttc.get("value") in (None, "NA"):
            continue
        a, b = sorted((conflict.get("ego"), conflict.get("foe")))
        code = int(float(ttc.get("type")))
        records.append({"vehicle_a": a, "vehicle_b": b, "type": SSM_TYPES.get(code, str(code)),
                        "min_ttc_s": float(ttc.get("value")), "time_s": float(ttc.get("time"))})
    columns = ["vehicle_a", "vehicle_b", "type", "min_ttc_s", "time_s"]
    table = pd.DataFrame.from_records(records, columns=columns)
    return (table.sort_values("min_ttc_s").drop_duplicates(["vehicle_a", "vehicle_b"])
            .sort_values(["time_s", "vehicle_a"]).reset_index(drop=True))


def check_rerunnable(meta: dict, where: str = "the recording") -> None:
    """:class:`InputError` unless SUMO's rerun of the recording's scenario drives what it
    holds: a ground truth that SUMO drove, without ``--random-stops`` (whose stops are the
    run's own, not the scenario's)."""
    driver = meta.get("driver")
    if meta.get("kind") != "ground_truth" or driver != "sumo":
        raise InputError(f"{where} was driven by {driver} ({meta.get('kind')}), and ssm-check "
                         f"reruns its scenario with SUMO driving: pass a ground truth written by "
                         f"`inttrajsim generate`")
    if meta.get("random_stops"):
        raise InputError(f"{where} is a --random-stops recording, whose stops a rerun of its "
                         f"scenario does not make: pass one generated without --random-stops")


def ttc_cross_check(recording: Recording, imap: IntersectionMap, progress: bool = False,
                    where: str = "the recording") -> tuple[pd.DataFrame, pd.DataFrame]:
    """(pairs, per movement pair) of SSM's conflicts beside our TTC events.

    ``pairs``: every pair that SSM or we flag, with SSM's minimum TTC and ours (searched up to
    :data:`CROSS_CHECK_HORIZON_S`). ``summary``: counts per movement pair. Only for a SUMO
    ground truth (:func:`check_rerunnable`), checked before SUMO starts.
    """
    check_rerunnable(recording.meta, where)
    frame = recording.frame
    scenario = scenario_from_metadata(recording.meta)
    with tempfile.TemporaryDirectory() as tmp:
        output = Path(tmp) / "ssm.xml"
        rerun = record_ground_truth(scenario, imap, progress=progress,
                                    extra_options=ssm_options(output)).frame
        ssm = parse_ssm(output)
    recorded = frame[list(COLUMNS)].sort_values(["step", "vehicle_id"]).reset_index(drop=True)
    if not recorded.equals(rerun[list(COLUMNS)].reset_index(drop=True)):
        raise RuntimeError("the SSM rerun drove different trajectories than the recording")

    rows = rows_of(recording, imap)
    ours = ttc_events(rows, imap)
    wide = ttc_events(rows, imap, threshold_s=CROSS_CHECK_HORIZON_S)
    ours_min = wide.groupby(["vehicle_a", "vehicle_b"])["min_ttc_s"].min()
    ours_events = ours.groupby(["vehicle_a", "vehicle_b"]).size()
    keys = sorted(set(zip(ssm["vehicle_a"], ssm["vehicle_b"])) | set(ours_events.index))
    movement = (frame.groupby("vehicle_id")[["approach", "maneuver"]].first()
                .pipe(lambda m: m["approach"] + " " + m["maneuver"]))
    ssm_idx = ssm.set_index(["vehicle_a", "vehicle_b"])
    pairs = pd.DataFrame({
        "vehicle_a": [a for a, _ in keys], "vehicle_b": [b for _, b in keys],
        "movement_a": [movement[a] for a, _ in keys], "movement_b": [movement[b] for _, b in keys],
        "ssm_type": [ssm_idx["type"].get(k, "") for k in keys],
        "ssm_min_ttc_s": [ssm_idx["min_ttc_s"].get(k, float("nan")) for k in keys],
        "our_min_ttc_s": [ours_min.get(k, float("nan")) for k in keys],
        "our_events": [int(ours_events.get(k, 0)) for k in keys],
    })
    pairs["movement_pair"] = [" x ".join(sorted(p)) for p in zip(pairs["movement_a"],
                                                                  pairs["movement_b"])]
    summary = (pairs.assign(ssm_conflicts=pairs["ssm_type"] != "")
               .groupby("movement_pair")
               .agg(ssm_conflicts=("ssm_conflicts", "sum"), our_events=("our_events", "sum"),
                    ssm_min_ttc_s=("ssm_min_ttc_s", "min"), our_min_ttc_s=("our_min_ttc_s", "min"))
               .reset_index())
    return pairs, summary
