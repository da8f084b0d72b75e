"""The one Recording schema (docs/DESIGN.md section 4), for SUMO's ground truth and every rollout.

A Recording is a folder with ``recording.parquet`` (one row per vehicle per 0.1 s step inside
the study area) and ``recording.json`` (the sidecar: scenario, seed, network hash, signal plan
and its timeline, driver, checkpoint hash, code version, vehicle accounting and the parquet's
checksum). The metrics never know who drove: only ``controller`` and the sidecar say.

Columns:

========== ======= =================================================================
step       int64   simulation step (time / 0.1 s)
time       float64 simulation time (s)
vehicle_id str     SUMO vehicle id
x, y       float64 front-bumper centre (m), junction centre at (0, 0), x east, y north
heading    float64 radians, math convention (0 = east, counter-clockwise)
speed      float64 |displacement| / 0.1 s over the last step (causal, from positions)
accel      float64 change of ``speed`` over the last step / 0.1 s (causal, from positions)
lane_id    str     map-matched lane ("" off-lane)
in_junction bool   inside the junction polygon
approach   str     EB/WB/NB, from the route
maneuver   str     L/T/R, from the route
signal     str     state of the vehicle's link (r/y/g/G) at this step; "" once the vehicle
                   is on its exit lane (no link ahead)
controller str     "sumo" or the name of the driver that produced the position
========== ======= =================================================================

``approaching.parquet`` (:data:`APPROACHING_SCHEMA`, written where the run kept it; its rows
and checksum in the sidecar) holds the vehicles on the network that have not yet entered the
study area, one row per vehicle per step: ``step``, ``vehicle_id``, ``x``, ``y``, ``speed``
(the same causal speed), ``approach``, ``maneuver``. SUMO drives them in the ground truth and in
the loop alike; the features' approaching stream reads them (:class:`.features.Approaching`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .errors import InputError
from .fileio import atomic_write, atomic_write_text
from .intersection_map import IntersectionMap
from .links import vehicle_links

#: Bumped whenever the meaning of a column or of the sidecar changes.
RECORDING_VERSION = 1
PARQUET_NAME = "recording.parquet"
SIDECAR_NAME = "recording.json"
#: Keys every sidecar has (:func:`write_recording` and the runs' metadata write them).
SIDECAR_KEYS = ("recording_version", "kind", "scenario", "driver", "signal_timeline",
                "vehicles", "rows", "parquet_sha256")

SCHEMA = pa.schema([
    ("step", pa.int64()), ("time", pa.float64()), ("vehicle_id", pa.string()),
    ("x", pa.float64()), ("y", pa.float64()), ("heading", pa.float64()),
    ("speed", pa.float64()), ("accel", pa.float64()), ("lane_id", pa.string()),
    ("in_junction", pa.bool_()), ("approach", pa.string()), ("maneuver", pa.string()),
    ("signal", pa.string()), ("controller", pa.string()),
])
COLUMNS = tuple(SCHEMA.names)
_FLOAT_COLUMNS = tuple(f.name for f in SCHEMA if pa.types.is_floating(f.type))
APPROACHING_NAME = "approaching.parquet"
APPROACHING_SCHEMA = pa.schema([
    ("step", pa.int64()), ("vehicle_id", pa.string()), ("x", pa.float64()),
    ("y", pa.float64()), ("speed", pa.float64()), ("approach", pa.string()),
    ("maneuver", pa.string()),
])
APPROACHING_COLUMNS = tuple(APPROACHING_SCHEMA.names)


@dataclass(frozen=True)
class Recording:
    """A Recording in memory: the table (one row per vehicle per step, :data:`SCHEMA`) and its
    sidecar, as every reader and writer of the package passes it around."""

    frame: pd.DataFrame
    meta: dict
    #: The vehicles not yet in the study area (module docstring); None where not kept.
    approaching: pd.DataFrame | None = None

    @property
    def timeline(self) -> list[list]:
        """The signal timeline, ``[[first_step, state], ...]`` (:func:`states_at` reads it)."""
        return self.meta["signal_timeline"]

    @property
    def driver(self) -> str:
        """Who drove: ``sumo`` for the ground truth, else the driver's name."""
        return self.meta["driver"]

    @property
    def scenario(self) -> dict:
        """Signal plan, seed, duration and demand of the run."""
        return self.meta["scenario"]

    @property
    def vehicles(self) -> dict:
        """The vehicle accounting: inserted, leaving by every cause, still in the network."""
        return self.meta.get("vehicles", {})

    def with_meta(self, **extra) -> Recording:
        """The same table with ``extra`` added to (or replacing keys of) the sidecar."""
        return Recording(self.frame, {**self.meta, **extra}, self.approaching)


# --------------------------------------------------------------------------- signal timeline


def compress_timeline(steps: np.ndarray, states: list[str]) -> list[list]:
    """Run-length encode per-step signal states as ``[[first_step, state], ...]``."""
    out: list[list] = []
    for step, state in zip(steps, states):
        if not out or out[-1][1] != state:
            out.append([int(step), state])
    return out


def states_at(timeline: list[list], steps: np.ndarray) -> np.ndarray:
    """Signal state strings in force at ``steps`` (2-d char array: rows = steps, cols = links)."""
    starts = np.array([s for s, _ in timeline], dtype=np.int64)
    chars = np.array([list(state) for _, state in timeline])
    k = np.searchsorted(starts, np.asarray(steps, dtype=np.int64), side="right") - 1
    return chars[np.clip(k, 0, None)]


# --------------------------------------------------------------------------- annotation


def annotate(frame: pd.DataFrame, imap: IntersectionMap, timeline: list[list]) -> pd.DataFrame:
    """Add the map-derived columns ``lane_id``, ``in_junction`` and ``signal``.

    ``frame`` holds ``step, vehicle_id, x, y, heading, approach, maneuver`` with steps
    increasing within each vehicle; the same function serves SUMO's ground truth and a
    driver's own positions. ``signal`` is the state of the vehicle's link (see
    :func:`vehicle_links`), "" once the vehicle has reached its exit lane.
    """
    match = imap.match(frame[["x", "y"]].to_numpy(), frame["heading"].to_numpy(),
                       imap.movement_code(frame["approach"].to_numpy(),
                                          frame["maneuver"].to_numpy()))
    out = frame.copy()
    out["lane_id"] = match.lane_id
    out["in_junction"] = match.in_junction
    link, reached_exit = vehicle_links(out, imap)
    states = states_at(timeline, frame["step"].to_numpy())
    shown = (link >= 0) & ~reached_exit
    signal = np.full(len(frame), "", dtype=object)
    signal[shown] = states[np.flatnonzero(shown), link[shown]]
    out["signal"] = signal
    return out


# --------------------------------------------------------------------------- validation and I/O


def validate(frame: pd.DataFrame) -> None:
    """Raise ``ValueError`` unless ``frame`` is a well-formed Recording table."""
    missing = [c for c in COLUMNS if c not in frame.columns]
    if missing:
        raise ValueError(f"recording lacks columns {missing}")
    bad = [c for c in _FLOAT_COLUMNS if not np.isfinite(frame[c].to_numpy(np.float64)).all()]
    if bad:
        raise ValueError(f"recording has NaN or infinite values in {bad}")
    steps = frame[["vehicle_id", "step"]].sort_values(["vehicle_id", "step"], kind="stable")
    same = steps["vehicle_id"].to_numpy()[1:] == steps["vehicle_id"].to_numpy()[:-1]
    if (np.diff(steps["step"].to_numpy())[same] <= 0).any():
        raise ValueError("recording has repeated steps for a vehicle")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_recording(recording: Recording, out_dir: str | Path) -> Path:
    """Write ``recording`` (table and sidecar) into ``out_dir``; returns the parquet path.

    Both files are written to temporary names and renamed into place, the sidecar last, so
    a folder with a sidecar always holds a complete recording.
    """
    frame = recording.frame
    validate(frame)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = pa.Table.from_pandas(
        frame.loc[:, list(COLUMNS)].sort_values(["step", "vehicle_id"], kind="stable"),
        schema=SCHEMA, preserve_index=False)
    parquet, sidecar = out / PARQUET_NAME, out / SIDECAR_NAME
    sidecar.unlink(missing_ok=True)  # an old sidecar must never vouch for a new parquet
    atomic_write(parquet, lambda tmp: pq.write_table(table, tmp, compression="zstd"))
    meta = {key: value for key, value in recording.meta.items()
            if key not in ("approaching_rows", "approaching_sha256")}
    meta.update(recording_version=RECORDING_VERSION, rows=table.num_rows,
                parquet_sha256=_sha256(parquet))
    extra = out / APPROACHING_NAME
    extra.unlink(missing_ok=True)
    if recording.approaching is not None:
        far = pa.Table.from_pandas(
            recording.approaching.loc[:, list(APPROACHING_COLUMNS)].sort_values(
                ["step", "vehicle_id"], kind="stable"),
            schema=APPROACHING_SCHEMA, preserve_index=False)
        atomic_write(extra, lambda tmp: pq.write_table(far, tmp, compression="zstd"))
        meta.update(approaching_rows=far.num_rows, approaching_sha256=_sha256(extra))
    atomic_write_text(sidecar, json.dumps(meta, indent=1))
    return parquet


#: The fix of a damaged recording: a command that finds its folder holding one refuses to
#: overwrite it without --force.
_REGENERATE = "regenerate the recording (rerun the command that wrote it, with --force)"


def read_metadata(rec_dir: str | Path) -> dict:
    """The sidecar of the recording in ``rec_dir``; :class:`InputError` if absent or corrupted."""
    sidecar = Path(rec_dir) / SIDECAR_NAME
    if not sidecar.exists():
        raise InputError(f"no complete recording in {rec_dir} ({SIDECAR_NAME} missing): "
                         f"write one with `inttrajsim generate --out {rec_dir}`")
    try:
        meta = json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{sidecar} is corrupted ({exc}): {_REGENERATE}") from None
    if not isinstance(meta, dict):
        raise InputError(f"{sidecar} is corrupted (a JSON {type(meta).__name__}, not an "
                         f"object): {_REGENERATE}")
    missing = [key for key in SIDECAR_KEYS if key not in meta]
    if missing:
        raise InputError(f"{sidecar} is corrupted (no {', '.join(missing)}): {_REGENERATE}")
    if meta.get("recording_version") != RECORDING_VERSION:
        raise InputError(f"{sidecar} has recording version {meta.get('recording_version')}, "
                         f"this code reads version {RECORDING_VERSION}: {_REGENERATE}")
    return meta


def check_data(rec_dir: str | Path, meta: dict) -> None:
    """:class:`InputError` unless the folder's parquet exists and has its sidecar's checksum."""
    files = [(PARQUET_NAME, meta["parquet_sha256"])]
    if "approaching_sha256" in meta:
        files.append((APPROACHING_NAME, meta["approaching_sha256"]))
    for name, checksum in files:
        parquet = Path(rec_dir) / name
        if not parquet.is_file():
            raise InputError(f"{parquet} is missing: {_REGENERATE}")
        if _sha256(parquet) != checksum:
            raise InputError(f"{parquet} does not match the checksum in its sidecar "
                             f"(truncated, corrupted or modified): {_REGENERATE}")


#: The characters of a SUMO signal state (one per link); "" once past the links.
_SIGNAL_CHARS = frozenset("rRyYgGsuoO")
#: Each schema type and the stored types read as it (an edited file may widen or narrow them).
_SAME_KIND = {pa.int64(): pa.types.is_integer, pa.float64(): pa.types.is_floating,
              pa.string(): lambda t: pa.types.is_string(t) or pa.types.is_large_string(t)
              or pa.types.is_string_view(t), pa.bool_(): pa.types.is_boolean}


def _remedy(rec_dir: str | Path, meta: dict) -> str:
    if meta.get("driver") == "sumo":
        return f"regenerate it with `inttrajsim generate --out {rec_dir} ... --force`"
    return (f"regenerate it with `inttrajsim simulate --out {rec_dir} ... --force` (or "
            f"`inttrajsim generate ... --force` for SUMO's ground truth)")


def check_table(table: pa.Table, meta: dict, imap: IntersectionMap | None,
                where: str | Path) -> pa.Table:
    """The Recording table ``table`` (as stored) cast to :data:`SCHEMA`, checked as a whole:
    every column present with its type and no missing values, positions and other numbers
    finite, one row per vehicle and step, and approach, maneuver, lane and signal values
    the map knows; :class:`InputError` naming the column otherwise. Vectorised: a paper-scale
    recording (~1.7M rows) takes well under a second."""
    def bad(problem: str) -> InputError:
        return InputError(f"{where}: {problem}: {_remedy(Path(where).parent, meta)}")

    _typed_columns(table, SCHEMA, bad)
    table = table.select(list(COLUMNS))
    try:
        table = table.cast(SCHEMA)
    except (pa.ArrowException, ValueError) as exc:
        raise bad(f"its columns do not convert to the schema ({exc})") from None
    for name in _FLOAT_COLUMNS:  # pandas writes NaN as a missing value
        values = table.column(name).to_numpy(zero_copy_only=False)
        if table.column(name).null_count or not np.isfinite(values).all():
            count = int((~np.isfinite(values)).sum())  # missing values read as NaN
            raise bad(f"column {name} has NaN, infinite or missing values ({count} rows)")
    for name in COLUMNS:
        if table.column(name).null_count:
            raise bad(f"column {name} has missing values ({table.column(name).null_count} rows)")
    if table.num_rows != meta.get("rows"):
        raise bad(f"has {table.num_rows} rows, its sidecar says {meta.get('rows')}")
    steps = table.column("step").to_numpy()
    if len(steps) and steps.min() < 0:
        raise bad(f"column step has negative steps ({steps.min()})")
    imap = imap or IntersectionMap()
    approaches = sorted({a for a, _ in imap.movements})
    known = {"approach": approaches, "maneuver": sorted({m for _, m in imap.movements}),
             "lane_id": ["", *imap.lane_ids],
             "signal": ["", *sorted(_SIGNAL_CHARS)]}
    for name, values in known.items():
        seen = pc.unique(table.column(name)).to_pylist()
        unknown = sorted(set(seen) - set(values))
        if unknown:
            shown = ", ".join(values) if len(values) < 12 else "those of the network"
            raise bad(f"column {name} has {unknown[0]!r}, not a value the map knows "
                      f"(it knows {shown})")
    movements = pa.table({"approach": table.column("approach"),
                          "maneuver": table.column("maneuver")}).group_by(
        ["approach", "maneuver"]).aggregate([]).to_pylist()
    unknown = sorted({(m["approach"], m["maneuver"]) for m in movements} - set(imap.movements))
    if unknown:
        raise bad(f"columns approach, maneuver have the movement {''.join(unknown[0])}, which "
                  f"the map does not have")
    vehicles = pc.dictionary_encode(table.column("vehicle_id")).combine_chunks().indices
    key = pa.table({"v": vehicles, "s": table.column("step")})
    groups = key.group_by(["v", "s"]).aggregate([])
    if groups.num_rows != table.num_rows:
        raise bad(f"has {table.num_rows - groups.num_rows} duplicated (vehicle_id, step) rows")
    return table


def read_recording(rec_dir: str | Path, verify: bool = True,
                   imap: IntersectionMap | None = None) -> Recording:
    """Load a Recording folder (its table sorted by step then vehicle).

    With ``verify`` the parquet's checksum is compared with the sidecar's, so a truncated or
    altered file is an error, not silently wrong data. The table is always checked as a
    whole (:func:`check_table`, against ``imap`` or the default map): a file edited with its
    checksum updated is an error too.
    """
    meta = read_metadata(rec_dir)
    parquet = Path(rec_dir) / PARQUET_NAME
    if verify:
        check_data(rec_dir, meta)
    elif not parquet.exists():
        raise InputError(f"{parquet} is missing: {_REGENERATE}")
    frame = check_table(_read_table(parquet, meta), meta, imap, parquet).to_pandas()
    approaching = None
    if "approaching_sha256" in meta:
        extra = Path(rec_dir) / APPROACHING_NAME
        approaching = _check_approaching(_read_table(extra, meta), meta, imap,
                                         extra).to_pandas()
    return Recording(frame, meta, approaching)


def _read_table(path: Path, meta: dict) -> pa.Table:
    """A recording's parquet file; :class:`InputError` with the remedy if it cannot be read."""
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{path} cannot be read ({exc}): "
                         f"{_remedy(path.parent, meta)}") from None


def _typed_columns(table: pa.Table, schema: pa.Schema, bad) -> None:
    """``bad(problem)`` raised unless ``table`` has every column of ``schema``, each of a type
    that reads as the schema's."""
    for field in schema:
        if field.name not in table.column_names:
            raise bad(f"has no column {field.name}")
        stored = table.schema.field(field.name).type
        if not _SAME_KIND[field.type](stored):
            raise bad(f"column {field.name} is {stored}, not {field.type}")


def _check_approaching(table: pa.Table, meta: dict, imap: IntersectionMap | None,
                       where: Path) -> pa.Table:
    """The approaching table as stored, cast to :data:`APPROACHING_SCHEMA` and checked: every
    column with its type and no missing value, numbers finite, its sidecar's row count, and
    movements the map has; :class:`InputError` naming the problem otherwise."""
    def bad(problem: str) -> InputError:
        return InputError(f"{where}: {problem}: {_remedy(where.parent, meta)}")

    _typed_columns(table, APPROACHING_SCHEMA, bad)
    try:
        table = table.select(list(APPROACHING_COLUMNS)).cast(APPROACHING_SCHEMA)
    except (pa.ArrowException, ValueError) as exc:
        raise bad(f"its columns do not convert to the schema ({exc})") from None
    for name in APPROACHING_COLUMNS:
        column = table.column(name)
        if column.null_count:
            raise bad(f"column {name} has missing values ({column.null_count} rows)")
        if pa.types.is_floating(column.type) and not np.isfinite(
                column.to_numpy(zero_copy_only=False)).all():
            raise bad(f"column {name} has NaN or infinite values")
    if table.num_rows != meta.get("approaching_rows"):
        raise bad(f"has {table.num_rows} rows, its sidecar says {meta.get('approaching_rows')}")
    movements = {(m["approach"], m["maneuver"]) for m in pa.table(
        {"approach": table.column("approach"), "maneuver": table.column("maneuver")}).group_by(
        ["approach", "maneuver"]).aggregate([]).to_pylist()}
    unknown = sorted(movements - set((imap or IntersectionMap()).movements))
    if unknown:
        raise bad(f"has the movement {''.join(unknown[0])}, which the map does not have")
    return table
