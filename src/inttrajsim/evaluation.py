"""`inttrajsim evaluate`: every table of one Recording, from the metrics and macro modules."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from .fileio import atomic_write, atomic_write_text
from .intersection_map import IntersectionMap
from .macro import distributions, macro_table
from .metrics import Rows, cluster_table, rows_of, ttc_events, vehicle_metrics
from .outcomes import outcome_summary, queue_startup, vehicle_outcomes
from .provenance import code_version
from .recording import Recording, read_recording
from .registry import DRIVERS
from .tables import PAPER_TABLES, paper_table, side_by_side, side_by_side_markdown, to_latex, to_markdown

#: Written last by :func:`write_evaluation`: which recording the folder's tables are of.
EVALUATION_INFO = "evaluation.json"
#: Version of what :func:`evaluate` computes, bumped when its tables change: a sweep evaluates
#: its finished rollouts of an older version again (without running them again). 2: the
#: permissive lefts' gaps among the macro rows (issue 26); 3: footprints along each vehicle's
#: path, SUMO's angle for every driver (:func:`.footprints.path_headings`).
EVALUATION_VERSION = 3
#: Written only for a driver the paper reports (:data:`.tables.PAPER_TABLES`).
PAPER_COMPARISON = ("table_vs_paper.csv", "table_vs_paper.md")


@dataclass(frozen=True)
class Evaluation:
    """All results of one recording."""

    rows: Rows
    vehicles: pd.DataFrame  # one row per vehicle: cluster and events
    table: pd.DataFrame  # per cluster, the paper's columns
    events: pd.DataFrame  # one row per TTC event
    macro: pd.DataFrame  # movement and queue statistics (long format)
    distributions: pd.DataFrame  # fixed-bin histograms
    outcomes: pd.DataFrame  # one row: how the vehicles left, backward travel (outcomes.py)
    startup: pd.DataFrame  # per approach: start-up of the queue at green (outcomes.py)


def evaluate(recording: Recording, imap: IntersectionMap) -> Evaluation:
    rows = rows_of(recording, imap)
    events = ttc_events(rows, imap)
    vehicles = vehicle_metrics(rows, imap, events)
    outcome = vehicle_outcomes(rows, imap)
    vehicles = vehicles.assign(exit=outcome["exit"].to_numpy(),
                               max_backward_m=outcome["max_backward_m"].to_numpy(),
                               footprint_contact=outcome["footprint_contact"].to_numpy())
    return Evaluation(rows=rows, vehicles=vehicles, table=cluster_table(vehicles, imap),
                      events=events,
                      macro=macro_table(vehicles, rows, imap),
                      distributions=distributions(vehicles, rows),
                      outcomes=pd.DataFrame([outcome_summary(vehicles)]),
                      startup=queue_startup(rows, imap))


def write_evaluation(result: Evaluation, meta: dict, rec_dir: str | Path, out_dir: str | Path
                     ) -> list[Path]:
    """table.csv/.md/.tex, vehicles.parquet, events.csv, macro.csv, distributions.csv,
    evaluation.json and, where the paper has a table for the driver, table_vs_paper.csv/.md.

    An evaluation of another recording in ``out_dir`` is removed first (its evaluation.json,
    written last, and the paper comparison this one may not write), so that no file of it
    stays beside the new ones."""
    out = Path(out_dir)
    for name in (EVALUATION_INFO, *PAPER_COMPARISON):
        (out / name).unlink(missing_ok=True)
    driver = meta.get("driver", "")
    name = DRIVERS[driver].display if driver in DRIVERS else driver
    scenario = meta["scenario"]
    scale = meta.get("scale", "custom")
    caption = (f"Evaluation metrics of {name} (scale {scale}, seed {scenario['seed']}, "
               f"{scenario['duration_s']:g} s, plan {scenario['plan']['name']})")
    written = [
        atomic_write(out / "table.csv", lambda p: result.table.to_csv(p, index=False)),
        atomic_write_text(out / "table.md", to_markdown(result.table, caption)),
        atomic_write_text(out / "table.tex", to_latex(result.table, caption,
                                                      f"tab:{driver or 'run'}")),
        atomic_write(out / "vehicles.parquet", lambda p: result.vehicles.to_parquet(p, index=False)),
        atomic_write(out / "events.csv", lambda p: result.events.to_csv(p, index=False)),
        atomic_write(out / "macro.csv", lambda p: result.macro.to_csv(p, index=False)),
        atomic_write(out / "distributions.csv",
                     lambda p: result.distributions.to_csv(p, index=False)),
        atomic_write(out / "outcomes.csv", lambda p: result.outcomes.to_csv(p, index=False)),
        atomic_write(out / "startup.csv", lambda p: result.startup.to_csv(p, index=False)),
    ]
    if driver in PAPER_TABLES:
        paper = paper_table(driver)
        written.append(atomic_write(out / "table_vs_paper.csv", lambda p: side_by_side(
            result.table, paper).to_csv(p, index=False)))
        written.append(atomic_write_text(out / "table_vs_paper.md", side_by_side_markdown(
            result.table, paper, f"{caption}: ours / the paper's")))
    info = {"recording": str(rec_dir), "recording_sha256": meta["parquet_sha256"],
            "driver": driver, "scale": scale,
            "scenario": {k: scenario[k] for k in ("seed", "duration_s")},
            "plan": scenario["plan"]["name"], "vehicles": len(result.vehicles),
            "code_version": code_version()}
    written.append(atomic_write_text(out / EVALUATION_INFO, json.dumps(info, indent=1)))
    return written


def evaluate_dir(rec_dir: str | Path, out_dir: str | Path,
                 imap: IntersectionMap | None = None) -> tuple[Evaluation, list[Path]]:
    recording = read_recording(rec_dir)
    result = evaluate(recording, imap or IntersectionMap())
    return result, write_evaluation(result, recording.meta, rec_dir, out_dir)
