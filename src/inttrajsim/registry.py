"""The one registry of drivers: every name, display name, colour and paper table in one place
(docs/DESIGN.md section 12: adding a driver starts here)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DriverInfo:
    """What the package knows of a driver besides how to build it (:mod:`.drivers`)."""

    name: str  # the --driver name and the Recording's ``driver``
    display: str  # in captions and prose
    colour: str  # in every figure
    learned: bool  # drives from a checkpoint of the model of the same name
    paper_table: str | None  # the paper's table of this driver (paper_tables/NAME.csv)


DRIVERS: dict[str, DriverInfo] = {d.name: d for d in (
    DriverInfo("sumo", "SUMO ground truth", "#444444", False, "table3_sumo_ground_truth"),
    DriverInfo("constant-velocity", "constant velocity", "#9467bd", False, None),
    DriverInfo("inttrajsim", "IntTrajSim", "#1f77b4", True, "table1_new_model"),
    DriverInfo("earlier", "the earlier model", "#ff7f0e", True, "table2_earlier_model"),
)}
#: The learned drivers (each needs a checkpoint), in the order the tables show them.
LEARNED_DRIVERS = tuple(name for name, info in DRIVERS.items() if info.learned)
