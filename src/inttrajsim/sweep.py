"""Sweeps: every combination of drivers, signal plans, evaluation seeds and repetitions, run on
Dask distributed and gathered into one tidy table (`inttrajsim sweep`, notebook 05_sweep).

A sweep is a list of :class:`RolloutSpec`. Each one is one task: the rollout
(:func:`.pipeline.run_rollout`, itself in a watched child process, so a SUMO crash is a
reported error, not a dead worker), then its evaluation by the one metrics module
(:func:`.evaluation.evaluate`), written beside the recording, and its rows of the tidy table
written last, as the mark that the rollout is finished. A rerun of the sweep keeps every
finished rollout and runs only what is missing; a rollout that fails is reported with its error
and the others go on.

Parallelism is Dask's: by default a :class:`distributed.LocalCluster` of one single-threaded
worker process per core (libsumo holds one simulation per process), or any running Dask cluster
given by its scheduler address (docs/sweeps.md: Slurm through dask-jobqueue). ``workers=0``
runs the same tasks one after another in this process (the baseline of benchmarks/sweep.py).

The tidy table has one row per rollout x cluster x metric: ``label`` (the driver as named in
the sweep), ``driver``, ``checkpoint_sha256``, ``plan``, ``seed`` (the demand's seed; the
evaluation demand is seed + 1000), ``repetition``, ``source`` (``table``: the paper's cluster
table; ``outcomes``: how the vehicles left; ``macro``: movement and queue statistics),
``cluster``, ``metric``, ``value``, and the rollout's ``wall_s``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import InputError
from .scales import get_scale

if TYPE_CHECKING:  # annotations only: the map is loaded where a task needs it
    from .intersection_map import IntersectionMap

#: The rollout folders of a sweep, under its output folder.
ROLLOUTS_DIR = "rollouts"
#: In each rollout folder, written last: its rows of the tidy table.
ROWS_NAME = "sweep_rows.parquet"
#: The rollout's per-step quantities and per-vehicle events of the realism score, each with
#: the :data:`.realism.QUANTITIES_VERSION` they were computed by in its parquet metadata
#: (:data:`REALISM_KEY`).
QUANTITIES_NAME = "realism_quantities.parquet"
EVENTS_NAME = "realism_events.parquet"
REALISM_KEY = b"inttrajsim_realism_version"
#: The rollout's per-vehicle table, in its evaluation folder.
VEHICLES_PATH = Path("evaluation") / "vehicles.parquet"
#: The rollout's histograms (:func:`.macro.distributions`), in its evaluation folder.
DISTRIBUTIONS_PATH = Path("evaluation") / "distributions.csv"
#: The quantities whose distributions :func:`divergence_table` compares with the reference's.
DIVERGED_QUANTITIES = ("speed_mps", "accel_mps2")
#: ... beside the rollout's key (:func:`rollout_key`), written when the rollout starts: what
#: the folder is being made for. The rows file carries the key it was made for in its parquet
#: metadata (:data:`ROWS_KEY`), so rows and key are written in one atomic step.
SPEC_NAME = "sweep_spec.json"
ROWS_KEY = b"inttrajsim_rollout_key"
#: ... and the version of the evaluation its rows come from (:data:`.evaluation.EVALUATION_VERSION`):
#: a finished rollout evaluated by an older version is evaluated again, not run again.
ROWS_EVALUATION = b"inttrajsim_evaluation_version"
#: :func:`finished_damage`'s reason for such a rollout.
OLDER_EVALUATION = "evaluated by an older version"
#: Version of :func:`rollout_key`'s contents: bumped when they change (every rollout reruns).
KEY_VERSION = 2
#: A label, a plan's folder name: letters, digits, '_', '-' and '.', not starting with '.'.
FOLDER_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")
#: A +RULE of a --driver: a rule's name (model_driver.RULES).
RULE_NAME = re.compile(r"[a-z][a-z0-9_]*")
#: Seconds that ``--scheduler`` is given to answer, for the connection and for saying that it
#: is a Dask scheduler.
SCHEDULER_TIMEOUT_S = 10.0
#: The dashboard of a local sweep's cluster: on loopback only, on a free port.
LOCAL_DASHBOARD = "127.0.0.1:0"
#: Dask settings of a local sweep's cluster: its servers' periodic work made rarer. With
#: Dask's defaults the scheduler, the nannies and two workers waiting on their rollouts kept
#: 0.15 of this 2-core machine's cores busy (mostly the 20 ms event-loop tick and the workers'
#: 10 ms statistical profiler), taken from the rollouts; with these, 0.02 (docs/benchmarks.md).
#: The tasks are whole rollouts, minutes long: a coarser tick, no profile and monitors once a
#: second lose nothing a sweep uses. A worker saturation of 1 gives a single-threaded worker
#: one rollout at a time (Dask's 1.1 assigns it two), so each next rollout goes to the worker
#: that frees up first.
LOCAL_CLUSTER_CONFIG = {"distributed.admin.tick.interval": "1s",
                        "distributed.worker.profile.enabled": False,
                        "distributed.admin.system-monitor.interval": "1s",
                        "distributed.worker.memory.monitor-interval": "1s",
                        "distributed.scheduler.worker-saturation": 1.0}
#: Characters that :func:`parse_driver` reads as structure: a checkpoint path with one of them
#: cannot be named in a --driver (link or copy it to a path without them).
DRIVER_SPEC_CHARS = "=+@"
#: The sweep's outputs by default: OUT/NAME.parquet|csv (the tidy table) and
#: OUT/NAME_rollouts.csv (one line per rollout: status, error, wall time). Sweeps of other
#: names may share OUT and so its finished rollouts.
DEFAULT_NAME = "sweep"
#: Driver seed of repetition r > 0 of a sampled driver: the demand stays the seed's. Every
#: driver's repetition r > 0 also runs SUMO with another seed of its own (SUMO's drivers outside
#: the driver's control, their speed factors and dawdling: :attr:`RolloutSpec.sumo_seed`), so
#: that SUMO's repetitions are the spread a sampled driver's are measured against (issue 27).
REPETITION_SEED_STRIDE = 2**32
#: Columns that tell the rollouts apart, in the tidy table's sort order.
KEY_COLUMNS = ("label", "plan", "seed", "repetition")
TIDY_COLUMNS = (*KEY_COLUMNS, "driver", "checkpoint_sha256", "source", "cluster", "metric",
                "value", "wall_s")
#: The macro values whose spread over repetitions :func:`spread_table` measures: name ->
#: (cluster, metric) of the tidy table's ``macro`` rows; a cluster ending in ``*`` is the
#: largest value over the clusters it begins (the longest queue of any approach).
SPREAD_METRICS = {"control_delay_mean_s": ("movement all", "control_delay_mean_s"),
                  "travel_time_p95_s": ("movement all", "travel_time_p95_s"),
                  "queue_max_veh": ("approach *", "queue_max_veh")}
#: The measure :func:`ranking_agreement` ranks the plans by.
RANKING_METRIC = "control_delay_mean_s"


@dataclass(frozen=True)
class RolloutSpec:
    """One rollout of a sweep."""

    label: str
    driver: str
    checkpoint: str | None
    plan: str
    seed: int
    repetition: int = 0
    sample: bool = False
    replan_steps: int = 1  # steps a learned driver drives of each plan (1: the paper's loop)
    rules: tuple[str, ...] = ()  # named driver rules (model_driver.RULES); none: the model's own

    @property
    def name(self) -> str:
        """The rollout's folder name under ``rollouts/``: the label, the plan's name (a shipped
        plan's, else its file's, made a folder name: never the path given) and the seed."""
        return f"{self.label}/{plan_folder(self.plan)}/seed{self.seed}-rep{self.repetition}"

    @property
    def driver_seed(self) -> int:
        return self.seed + REPETITION_SEED_STRIDE * self.repetition

    @property
    def sumo_seed(self) -> int | None:
        """SUMO's own seed of the rollout: the demand's for repetition 0 (None), another for
        each later one (:func:`.scenario.repetition_seed`), whatever the driver."""
        from .scales import eval_seed
        from .scenario import repetition_seed

        return repetition_seed(eval_seed(self.seed), self.repetition)


class DriverSpec(NamedTuple):
    """One ``--driver`` of a sweep: ``[LABEL=]DRIVER[:CHECKPOINT][@N][+RULE...]``."""

    label: str
    driver: str
    checkpoint: str | None
    replan_steps: int | None  # @N; None: as the checkpoint records (1 for other drivers)
    rules: tuple[str, ...]  # +RULE, each one of model_driver.RULES


def plan_folder(plan: str) -> str:
    """The folder name of a plan given as a shipped name or a file path: the name, or the file's
    name without ``.add.xml`` (every character but letters, digits, '_', '-' and '.' made '_')
    and 8 hex digits of the hash of its absolute path, so that two files never share a folder
    and none is a shipped plan's. Its contents are in the rollout's key, not here."""
    from .scenario import plan_names

    if plan in plan_names():
        return plan
    name = Path(plan).name.removesuffix(".xml").removesuffix(".add")
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", name).lstrip(".") or "plan"
    where = hashlib.sha256(str(Path(plan).resolve()).encode()).hexdigest()[:8]
    return f"{name}-{where}"


def parse_driver(text: str) -> DriverSpec:
    """The parts of a sweep's ``--driver`` text (:class:`DriverSpec`); :class:`InputError` for
    a malformed one. ``=``, ``+`` and ``@`` are its structure, so a checkpoint path holding one
    of them cannot be named here (the error says to link or copy it)."""
    escape = (f"(a checkpoint path with {', '.join(repr(c) for c in DRIVER_SPEC_CHARS)} cannot "
              f"be named in --driver: link or copy it to a path without them)")
    label, eq, rest = text.partition("=")
    if not eq:
        label, rest = "", text
    elif not FOLDER_NAME.fullmatch(label):
        raise InputError(f"--driver {text!r}: label {label!r} before '=' is no folder name; use "
                         f"letters, digits, '-' and '_' {escape}")
    rest, *rules = rest.split("+")
    for rule in rules:
        if not RULE_NAME.fullmatch(rule):
            raise InputError(f"--driver {text!r}: '+{rule}' is no rule name, e.g. +no_reverse "
                             f"{escape}")
    if len(set(rules)) != len(rules):
        raise InputError(f"--driver {text!r} repeats a +RULE: name each rule once")
    replan = None
    head, at, tail = rest.rpartition("@")
    if at:
        if not (tail.isascii() and tail.isdigit()):
            raise InputError(f"--driver {text!r}: after @ comes the number of steps the driver "
                             f"drives of each plan, e.g. inttrajsim:PATH@5 {escape}")
        rest, replan = head, int(tail)
    driver, _, checkpoint = rest.partition(":")
    if not driver:
        raise InputError(f"--driver {text!r}: write [LABEL=]DRIVER[:CHECKPOINT][@N][+RULE], "
                         f"e.g. sumo or inttrajsim:results/paper/checkpoints/inttrajsim/best.pt")
    return DriverSpec(label or driver, driver, checkpoint or None, replan, tuple(rules))


def plan_sweep(drivers: list[str], plans: list[str], seeds: list[int], repetitions: int = 1,
               sample: bool = False) -> list[RolloutSpec]:
    """Every combination, each checked before anything runs: drivers (their checkpoints
    loaded), plans, seeds, repetitions; :class:`InputError` naming the first problem."""
    from .drivers import make_driver
    from .intersection_map import IntersectionMap
    from .pipeline import check_seed
    from .registry import LEARNED_DRIVERS
    from .scenario import load_plan

    if not drivers or not plans or not seeds:
        raise InputError("a sweep needs at least one --driver, one --plan and one --seeds value")
    if repetitions < 1:
        raise InputError(f"--repetitions {repetitions} is not positive: pass at least 1")
    if len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds {' '.join(map(str, seeds))} repeats a seed: list each once")
    for seed in seeds:
        check_seed(seed, "--seeds value")
    imap = IntersectionMap()
    loaded = [load_plan(plan, n_links=imap.n_links).path for plan in plans]
    if len(set(loaded)) != len(loaded):
        raise InputError(f"--plan {' --plan '.join(plans)} names a plan twice: list each once")
    folders = [plan_folder(plan) for plan in plans]
    if len(set(folders)) != len(folders):
        raise InputError(f"plans {', '.join(plans)} would share a rollout folder (their names "
                         f"{', '.join(folders)}): give the plan files different names")
    parsed = [parse_driver(d) for d in drivers]
    labels = [label for label, *_ in parsed]
    if len(set(labels)) != len(labels):
        raise InputError(f"driver labels {', '.join(labels)} repeat: name each checkpoint "
                         f"apart with LABEL=, e.g. route=inttrajsim:PATH")
    resolved = []
    for label, driver, checkpoint, replan, rules in parsed:
        if not FOLDER_NAME.fullmatch(label):
            raise InputError(f"driver label {label!r} is no folder name: use letters, digits, "
                             f"'-' and '_'")
        # A learned driver's checkpoint (the recommended one if none), plan steps and rules as
        # it will drive: "PATH" and "PATH@N" with the N it records are the same rollouts.
        # --sample is for the learned drivers; SUMO and constant velocity ignore it.
        sampled = sample and driver in LEARNED_DRIVERS
        made = make_driver(driver, checkpoint, sample=sampled, imap=imap, replan_steps=replan,
                           rules=rules or None)
        resolved.append((label, driver, getattr(made, "checkpoint", None), sampled,
                         getattr(made, "replan_steps", 1), tuple(getattr(made, "rules", ()))))
    return [RolloutSpec(label, driver, checkpoint, plan, seed, r, sampled, replan, rules)
            for label, driver, checkpoint, sampled, replan, rules in resolved for plan in plans
            for seed in seeds
            for r in range(repetitions)]


def tidy_rows(evaluation, meta: dict, spec: RolloutSpec) -> pd.DataFrame:
    """The rollout's rows of the tidy table (without ``wall_s``)."""
    table = evaluation.table.melt(id_vars="Trajectory Cluster", var_name="metric")
    table = table.rename(columns={"Trajectory Cluster": "cluster"}).assign(source="table")
    outcomes = evaluation.outcomes.melt(var_name="metric").assign(source="outcomes",
                                                                  cluster="all")
    macro = evaluation.macro.assign(cluster=evaluation.macro["scope"] + " "
                                    + evaluation.macro["key"].astype(str))
    macro = macro.rename(columns={"statistic": "metric"})[["cluster", "metric", "value"]]
    rows = pd.concat([table, outcomes, macro.assign(source="macro")], ignore_index=True)
    rows["value"] = rows["value"].astype(float)
    return rows.assign(label=spec.label, plan=spec.plan, seed=spec.seed,
                       repetition=spec.repetition, driver=spec.driver,
                       checkpoint_sha256=meta.get("checkpoint_sha256") or "")


def _file_sha256(path: str | Path, what: str) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as exc:
        raise InputError(f"{what} {path} cannot be read ({exc.strerror or exc})") from None
    return h.hexdigest()


def rollout_key(spec: RolloutSpec, scale: str, duration: float | None) -> dict:
    """What a rollout is made from, by content: the checkpoint's and the plan's sha256 (not
    their paths), the driver and its settings (label, plan steps, rules and their version,
    sampling: how and with which seed) and the scenario (scale, demand seed, duration, SUMO's
    seed of a repetition). A rollout folder whose key differs is run again."""
    from .model_driver import PLANNING, RULES_VERSION, SAMPLING
    from .registry import LEARNED_DRIVERS
    from .scenario import load_plan

    plan = load_plan(spec.plan)
    sampled = spec.sample and spec.driver in LEARNED_DRIVERS  # others ignore --sample
    return {"key_version": KEY_VERSION, "label": spec.label, "driver": spec.driver,
            "checkpoint_sha256": (_file_sha256(spec.checkpoint, "checkpoint")
                                  if spec.checkpoint else None),
            "plan": plan.name, "plan_sha256": plan.sha256, "replan_steps": spec.replan_steps,
            "planning": PLANNING if spec.replan_steps > 1 else None,
            "rules": list(spec.rules),
            **({"rules_version": RULES_VERSION} if spec.rules else {}), "sample": sampled,
            **({"sampling": SAMPLING.to_json()} if sampled else {}),
            "driver_seed": spec.driver_seed if sampled else None,
            "scale": scale, "seed": spec.seed, "repetition": spec.repetition,
            **({"sumo_seed": spec.sumo_seed} if spec.sumo_seed is not None else {}),
            "duration_s": duration if duration is not None else get_scale(scale).eval_duration}


def _rows_meta(path: Path, name: bytes) -> str | None:
    """Entry ``name`` of a rows file's metadata (None where it has none): :data:`ROWS_KEY`, the
    key it was written for, or :data:`ROWS_EVALUATION`."""
    import pyarrow.parquet as pq

    metadata = pq.read_schema(path).metadata or {}
    value = metadata.get(name)
    return value.decode() if value is not None else None


def _write_rows(path: Path, rows: pd.DataFrame, key: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .evaluation import EVALUATION_VERSION
    from .fileio import atomic_write

    table = pa.Table.from_pandas(rows, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), ROWS_KEY: key.encode(),
                                           ROWS_EVALUATION: str(EVALUATION_VERSION).encode()})
    atomic_write(path, lambda p: pq.write_table(table, p))


def finished_damage(folder: Path, key: str) -> str | None:
    """Why the rollout folder does not hold a finished rollout of ``key``: None if it does
    (rows of this key, the recording verified against its checksum, the evaluation's files
    readable, evaluated by this version of the code), else a short reason ("missing", "made
    from other inputs", "damaged: ...", :data:`OLDER_EVALUATION`)."""
    import pyarrow.parquet as pq

    from .evaluation import EVALUATION_VERSION
    from .recording import check_data, read_metadata

    rows_path = folder / ROWS_NAME
    if not rows_path.exists():
        return "missing"
    try:
        if _rows_meta(rows_path, ROWS_KEY) != key:
            return "made from other inputs"
        pd.read_parquet(rows_path, columns=["wall_s"])
        check_data(folder, read_metadata(folder))
        for name in (QUANTITIES_NAME, EVENTS_NAME):
            pq.read_metadata(folder / name)
        pd.read_csv(folder / DISTRIBUTIONS_PATH, nrows=1)
    except Exception as exc:  # any unreadable part: the rollout is run again
        return f"damaged: {_error_text(exc)}"
    if _rows_meta(rows_path, ROWS_EVALUATION) != str(EVALUATION_VERSION):
        return OLDER_EVALUATION
    return None


def run_one(spec: RolloutSpec, out: str, scale: str, duration: float | None) -> dict:
    """One sweep task: rollout, evaluation, rows (kept if already finished with the same
    :func:`rollout_key`). Returns the rollout's line of ``rollouts.csv``; raises what the
    rollout raised. A folder made from other inputs, or damaged, is run again; its old rows
    stay until the new ones replace them (atomically), and never count for the new key. A
    finished rollout evaluated by an older version of the code is evaluated again from its
    verified recording (status "evaluated again"), keeping its wall time."""
    import torch

    from .fileio import atomic_write_text
    from .pipeline import run_rollout
    from .recording import read_metadata, read_recording

    torch.set_num_threads(1)  # one core per worker; the rollout's child takes its own
    folder = Path(out) / ROLLOUTS_DIR / spec.name
    rows_path = folder / ROWS_NAME
    key_dict = rollout_key(spec, scale, duration)
    key = json.dumps(key_dict, sort_keys=True)
    damage = finished_damage(folder, key)
    if damage in (None, OLDER_EVALUATION):
        wall = float(pd.read_parquet(rows_path, columns=["wall_s"])["wall_s"].iloc[0])
        if damage is None:
            return {**_line(spec), "status": "kept", "wall_s": wall, "error": "", "note": ""}
        _evaluate_rollout(folder, spec, key, wall)
        return {**_line(spec), "status": "evaluated again", "wall_s": wall, "error": "",
                "note": OLDER_EVALUATION}
    note = "" if damage == "missing" else f"{damage}; run again"
    spec_path = folder / SPEC_NAME
    # The recording in the folder may be kept (run_rollout verifies it) only if the folder was
    # being made for this key and its sidecar is readable; else it is overwritten.
    force = not (spec_path.exists() and spec_path.read_text() == key)
    if not force:
        try:
            read_metadata(folder)
        except InputError as exc:
            force = (folder / "recording.json").exists()
            note = note or f"damaged: {exc}; run again"
    atomic_write_text(spec_path, key)
    start = time.perf_counter()
    for overwrite in ((False, True) if not force else (True,)):
        try:
            run_rollout(folder, spec.driver, spec.checkpoint, scale=scale, seed=spec.seed,
                        duration=duration, plan=spec.plan, sample=spec.sample, progress=False,
                        driver_seed=spec.driver_seed, replan_steps=spec.replan_steps,
                        rules=spec.rules, sumo_seed=spec.sumo_seed, force=overwrite)
            break
        except InputError:  # e.g. a recording of this key made from a plan path since moved
            if overwrite:
                raise
    recording = read_recording(folder)
    made = {"checkpoint_sha256": recording.meta.get("checkpoint_sha256"),
            "plan_sha256": recording.scenario["plan"]["sha256"]}
    for name, value in made.items():
        if value != key_dict[name]:
            raise InputError(f"{name.split('_')[0]} of rollout {spec.name} changed while it "
                             f"ran: run the sweep again")
    wall = _evaluate_rollout(folder, spec, key, start=start, recording=recording)
    return {**_line(spec), "status": "finished", "wall_s": wall, "error": "", "note": note}


def _evaluate_rollout(folder: Path, spec: RolloutSpec, key: str, wall: float | None = None,
                      start: float | None = None, recording=None) -> float:
    """Evaluate the rollout in ``folder`` (its recording read if not given) and write its
    evaluation, realism quantities and, last, its rows of ``key`` with the rollout's wall time
    (``wall``, or the seconds since ``start``); that wall time."""
    from .evaluation import evaluate, write_evaluation
    from .intersection_map import IntersectionMap
    from .realism import step_quantities
    from .recording import read_recording

    recording = recording if recording is not None else read_recording(folder)
    imap = IntersectionMap()
    result = evaluate(recording, imap)
    write_evaluation(result, recording.meta, folder, folder / "evaluation")
    per_row, flags = step_quantities(result.rows, result.vehicles, imap)
    write_realism(folder, per_row, flags)
    wall = wall if wall is not None else time.perf_counter() - start
    _write_rows(folder / ROWS_NAME, tidy_rows(result, recording.meta, spec).assign(wall_s=wall),
                key)
    return wall


def write_realism(folder: Path, per_row: pd.DataFrame, flags: pd.DataFrame) -> None:
    """The rollout's :func:`.realism.step_quantities` into its folder, each file atomically
    and marked with the :data:`.realism.QUANTITIES_VERSION` that computed it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .fileio import atomic_write
    from .realism import QUANTITIES_VERSION

    for name, frame, index in ((QUANTITIES_NAME, per_row, False), (EVENTS_NAME, flags, True)):
        table = pa.Table.from_pandas(frame, preserve_index=index)
        table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                               REALISM_KEY: str(QUANTITIES_VERSION).encode()})
        atomic_write(folder / name, lambda p, t=table: pq.write_table(t, p))


def realism_current(folder: Path) -> bool:
    """Whether the rollout folder's realism files are there and of this code's
    :data:`.realism.QUANTITIES_VERSION`."""
    import pyarrow.parquet as pq

    from .realism import QUANTITIES_VERSION

    for name in (QUANTITIES_NAME, EVENTS_NAME):
        path = folder / name
        if not path.exists() or ((pq.read_schema(path).metadata or {}).get(REALISM_KEY)
                                 != str(QUANTITIES_VERSION).encode()):
            return False
    return True


def realism_inputs(folder: Path, imap: IntersectionMap | None = None
                   ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """A finished rollout's :func:`.realism.step_quantities` as stored in its folder; where
    they are missing or of an older :data:`.realism.QUANTITIES_VERSION` (a rollout finished by
    an older version of the code), computed again from its recording and evaluation and
    written back (:func:`write_realism`), so the rollout itself is kept. ``imap``: the
    intersection map, loaded here if needed and not given."""
    from .intersection_map import IntersectionMap
    from .metrics import rows_of
    from .realism import step_quantities
    from .recording import read_recording

    if realism_current(folder):
        return pd.read_parquet(folder / QUANTITIES_NAME), pd.read_parquet(folder / EVENTS_NAME)
    vehicles = pd.read_parquet(folder / VEHICLES_PATH)
    if "footprint_contact" not in vehicles:
        raise InputError(f"{folder / VEHICLES_PATH} has no footprint_contact (an older "
                         f"evaluation); evaluate it again: `inttrajsim evaluate {folder} --out "
                         f"{folder / VEHICLES_PATH.parent}`, then rerun the sweep")
    imap = imap or IntersectionMap()
    per_row, flags = step_quantities(rows_of(read_recording(folder), imap), vehicles, imap)
    write_realism(folder, per_row, flags)
    return per_row, flags


def _line(spec: RolloutSpec) -> dict:
    return {"rollout": spec.name, **{k: getattr(spec, k) for k in KEY_COLUMNS},
            "driver": spec.driver}


def default_workers() -> int:
    """One worker per core this process may use."""
    return len(os.sched_getaffinity(0))


def submission_order(specs: list[RolloutSpec]) -> list[RolloutSpec]:
    """``specs`` in the order a cluster is given them: the learned drivers' rollouts first,
    those with safety rules first among them, the rest in their order. A learned driver's
    rollout takes about six times as long as SUMO's (docs/benchmarks.md), so one started
    last would be the sweep's tail, its other workers idle."""
    return sorted(specs, key=lambda spec: (spec.checkpoint is None, not spec.rules))


def local_cluster(workers: int):
    """A :class:`distributed.LocalCluster` of ``workers`` single-threaded processes on
    loopback, a free port each (so that sweeps side by side do not clash), its servers and
    workers made with :data:`LOCAL_CLUSTER_CONFIG`."""
    import dask
    from distributed import LocalCluster

    with dask.config.set(LOCAL_CLUSTER_CONFIG):  # a nanny hands its config to its worker
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                            host="127.0.0.1", dashboard_address=LOCAL_DASHBOARD,
                            silence_logs=40)


def run_sweep(specs: list[RolloutSpec], out: str | Path, scale: str = "paper",
              duration: float | None = None, workers: int | None = None,
              scheduler: str | None = None, progress: bool = True, name: str = DEFAULT_NAME
              ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Run ``specs`` (from :func:`plan_sweep`) into ``out``; the tidy table and the rollouts'
    lines, both also written to ``out`` (``NAME.parquet``, ``NAME.csv``,
    ``NAME_rollouts.csv``).

    ``scheduler``: address of a running Dask scheduler; else a local cluster of ``workers``
    single-threaded processes (default: one per core); ``workers=0``: one after another here.
    """
    from tqdm import tqdm

    from .fileio import atomic_write, check_output_folder, locked_folder

    from .pipeline import check_duration

    check_duration(duration)
    if not name or "/" in name or name.startswith("."):
        raise InputError(f"--name {name!r} is no file name: use letters, digits, '-' and '_'")
    if workers is not None and workers < 0:
        raise InputError(f"--workers {workers} is negative: pass 0 (one by one here) or more")
    root = check_output_folder(out)
    if scheduler is not None:
        check_scheduler(scheduler)
    lines: list[dict] = []
    bar = tqdm(total=len(specs), desc="sweep", unit="rollout", disable=not progress)

    def record(line: dict) -> None:
        lines.append(line)
        bar.update(1)
        failed = sum(x["status"] == "failed" for x in lines)
        bar.set_postfix(finished=len(lines) - failed, failed=failed,
                        running=min(len(specs) - len(lines), slots), refresh=True)
        if line["status"] == "failed":
            tqdm.write(f"{line['rollout']}: failed: {line['error']}")
        elif line.get("note"):
            tqdm.write(f"{line['rollout']}: {line['note']}")

    with locked_folder(root):
        if scheduler is None and workers == 0:
            slots = 1
            for spec in specs:
                try:
                    record(run_one(spec, str(root), scale, duration))
                except Exception as exc:  # reported; the other rollouts go on
                    record({**_line(spec), "status": "failed", "wall_s": float("nan"),
                            "error": _error_text(exc), "note": ""})
        else:
            from distributed import Client, as_completed

            if scheduler is not None:
                cluster, client = None, Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
            else:
                cluster = local_cluster(workers or default_workers())
                client = Client(cluster)
            try:
                slots = max(1, sum(client.nthreads().values()))
                futures = {client.submit(run_one, spec, str(root), scale, duration,
                                         key=f"rollout-{spec.name}", pure=False): spec
                           for spec in submission_order(specs)}
                for future in as_completed(futures):
                    spec = futures[future]
                    if future.status == "finished":
                        record(future.result())
                    else:
                        record({**_line(spec), "status": "failed", "wall_s": float("nan"),
                                "error": _error_text(future.exception()), "note": ""})
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
        bar.close()
        done = {line["rollout"] for line in lines if line["status"] != "failed"}
        specs = [spec for spec in specs if spec.name in done]  # a failed one's rows are stale
        table = gather_table(root, specs)
        summary = pd.DataFrame.from_records(lines).sort_values(list(KEY_COLUMNS),
                                                               ignore_index=True)
        atomic_write(root / f"{name}.parquet", lambda p: table.to_parquet(p, index=False))
        atomic_write(root / f"{name}.csv", lambda p: table.to_csv(p, index=False))
        atomic_write(root / f"{name}_rollouts.csv", lambda p: summary.to_csv(p, index=False))
        realism = realism_table(root, specs)
        if len(realism):
            summary_of_realism = realism_summary(realism)
            atomic_write(root / f"{name}_realism.csv", lambda p: realism.to_csv(p, index=False))
            atomic_write(root / f"{name}_realism_summary.csv",
                         lambda p: summary_of_realism.to_csv(p, index=False))
        spread = spread_table(table)
        if len(spread):
            atomic_write(root / f"{name}_spread.csv", lambda p: spread.to_csv(p, index=False))
        divergence = divergence_table(root, specs)
        if len(divergence):
            atomic_write(root / f"{name}_divergence.csv",
                         lambda p: divergence.to_csv(p, index=False))
    return table, summary


def check_scheduler(address: str, timeout: float | None = None) -> None:
    """:class:`InputError`, within ``timeout`` seconds (default :data:`SCHEDULER_TIMEOUT_S`),
    unless a Dask scheduler answers at ``address``: a known scheme, something listening, and
    a reply to Dask's ``identity`` call that names a scheduler."""
    import asyncio

    from distributed.comm import connect, parse_address
    from distributed.comm.addressing import parse_host_port
    from distributed.comm.registry import backends

    timeout = SCHEDULER_TIMEOUT_S if timeout is None else timeout
    fix = "start one (`dask scheduler`) and pass the address it prints, e.g. tcp://HOST:8786"
    try:
        scheme, location = parse_address(address)
    except (ValueError, TypeError) as exc:
        raise InputError(f"--scheduler {address!r} is no address ({exc}): {fix}") from None
    if scheme not in backends:
        raise InputError(f"--scheduler {address!r}: unknown scheme {scheme!r}, use one of "
                         f"{', '.join(sorted(backends))}: {fix}")
    if scheme in ("tcp", "tls"):
        try:
            host, port = parse_host_port(location, 8786)
            socket.create_connection((host, port), timeout=timeout).close()
        except (ValueError, TypeError) as exc:
            raise InputError(f"--scheduler {address!r} is no address ({exc}): {fix}") from None
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
            raise InputError(f"--scheduler {address!r}: nothing answers there ({reason}): "
                             f"{fix}") from None

    async def identity() -> dict:
        comm = await connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity"})
            return await comm.read()
        finally:
            comm.abort()

    async def bounded() -> dict:
        return await asyncio.wait_for(identity(), timeout)

    try:
        reply = asyncio.run(bounded())
    except (asyncio.TimeoutError, TimeoutError):
        raise InputError(f"--scheduler {address!r}: no Dask scheduler answered within "
                         f"{timeout:g} s (is it another service?): {fix}") from None
    except Exception as exc:  # closed by the peer, a protocol error, ...: not a scheduler
        raise InputError(f"--scheduler {address!r} is not a Dask scheduler "
                         f"({_error_text(exc)}): {fix}") from None
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        kind = reply.get("type") if isinstance(reply, dict) else type(reply).__name__
        raise InputError(f"--scheduler {address!r} is a Dask {kind}, not a scheduler: {fix}")


def _error_text(exc: BaseException | None) -> str:
    """One line: the exception's type and message."""
    if exc is None:
        return "unknown error"
    return " ".join(f"{type(exc).__name__}: {exc}".split())


def gather_table(root: Path, specs: list[RolloutSpec]) -> pd.DataFrame:
    """The tidy table of every finished rollout of ``specs``, in a fixed order."""
    parts = []
    for spec in specs:
        path = root / ROLLOUTS_DIR / spec.name / ROWS_NAME
        if path.exists():
            try:
                parts.append(pd.read_parquet(path))
            except Exception as exc:  # one damaged rollout never blocks the others' table
                print(f"{path}: damaged ({_error_text(exc)}), left out: rerun the sweep")
    if not parts:
        return pd.DataFrame(columns=list(TIDY_COLUMNS))
    table = pd.concat(parts, ignore_index=True)[list(TIDY_COLUMNS)]
    return table.sort_values([*KEY_COLUMNS, "source", "cluster", "metric"], ignore_index=True)


def realism_table(root: Path, specs: list[RolloutSpec], reference: str = "sumo"
                  ) -> pd.DataFrame:
    """The realism score (:mod:`.realism`) of every label on every plan and seed against the
    ``reference`` label's repetition 0 of the same demand (the truth), with a ceiling: the
    reference's own repetitions 1.. (SUMO with other seeds) scored as rollouts against the
    truth, ``ceiling_kind`` "sumo seeds". The label is scored with as many of its
    repetitions as the ceiling has rollouts (its first ones), and the ceiling with as many as
    the label has where it has fewer, so both use one K (``rollouts``). Where the reference
    has repetition 0 only, the ceiling is the truth scored against itself K times
    (``ceiling_kind`` "self": the best score that many rollouts can reach, higher than SUMO's
    own spread allows). One row per label, plan and seed: ``vehicles``, ``rollouts``, every
    term, ``score``, ``ceiling``, ``ceiling_kind`` and ``relative`` = score / ceiling. Empty
    without the reference. Stored quantities of an older version are computed again
    (:func:`realism_inputs`)."""
    from .intersection_map import IntersectionMap
    from .realism import realism_score

    imap: IntersectionMap | None = None  # loaded once, only if a rollout's files are stale
    loaded: dict[str, tuple[pd.DataFrame, pd.DataFrame]] = {}

    def load(spec: RolloutSpec) -> tuple[pd.DataFrame, pd.DataFrame]:
        nonlocal imap
        if spec.name not in loaded:
            folder = root / ROLLOUTS_DIR / spec.name
            if imap is None and not realism_current(folder):
                imap = IntersectionMap()
            loaded[spec.name] = realism_inputs(folder, imap)
        return loaded[spec.name]

    groups: dict[tuple[str, str, int], list[RolloutSpec]] = {}
    for spec in sorted(specs, key=lambda s: s.repetition):
        if (root / ROLLOUTS_DIR / spec.name / ROWS_NAME).exists():
            groups.setdefault((spec.label, spec.plan, spec.seed), []).append(spec)
    ceilings: dict[tuple[str, int, int], float] = {}
    records = []
    for (label, plan, seed), members in groups.items():
        references = groups.get((reference, plan, seed), [])
        if label == reference or not references or references[0].repetition != 0:
            continue
        truth = load(references[0])
        others = references[1:]
        k = min(len(others), len(members)) if others else len(members)
        if (plan, seed, k) not in ceilings:
            ceiling_rollouts = [load(s) for s in others[:k]] if others else [truth] * k
            ceilings[plan, seed, k] = realism_score(truth, ceiling_rollouts)["score"]
        score = realism_score(truth, [load(s) for s in members[:k]])
        ceiling = ceilings[plan, seed, k]
        records.append({"label": label, "plan": plan, "seed": seed, **score,
                        "ceiling": ceiling, "ceiling_kind": "sumo seeds" if others else "self",
                        "relative": score["score"] / ceiling})
    return pd.DataFrame.from_records(records)


def realism_summary(realism: pd.DataFrame) -> pd.DataFrame:
    """Per label and plan of a :func:`realism_table`: ``demands`` (seeds), the kinds of
    ceiling used, the mean ``score`` and ``ceiling`` over demands, and the mean ``relative``
    score with its 95 % t interval over demands (``relative_low``, ``relative_high``:
    :func:`.intervals.t_interval`; NaN with one demand)."""
    from .intervals import t_interval

    records = []
    for (label, plan), group in realism.groupby(["label", "plan"], sort=True):
        mean, low, high = t_interval(group["relative"].to_numpy())
        records.append({"label": label, "plan": plan, "demands": len(group),
                        "ceiling_kind": "+".join(sorted(set(group["ceiling_kind"]))),
                        "rollouts": int(group["rollouts"].min()),
                        "score": float(group["score"].mean()),
                        "ceiling": float(group["ceiling"].mean()), "relative": mean,
                        "relative_low": low, "relative_high": high})
    return pd.DataFrame.from_records(records)


def rollout_values(table: pd.DataFrame) -> pd.DataFrame:
    """One row per rollout (``label, plan, seed, repetition``) of a tidy table, one column per
    :data:`SPREAD_METRICS` value (NaN where the rollout has none)."""
    keys = list(KEY_COLUMNS)
    macro = table[table["source"] == "macro"]
    columns = {}
    for name, (cluster, metric) in SPREAD_METRICS.items():
        rows = macro[macro["metric"] == metric]
        if cluster.endswith("*"):
            rows = rows[rows["cluster"].str.startswith(cluster[:-1])]
        else:
            rows = rows[rows["cluster"] == cluster]
        columns[name] = rows.groupby(keys)["value"].max()
    rollouts = table[keys].drop_duplicates().set_index(keys)
    return rollouts.join(pd.DataFrame(columns)).reset_index()


def spread_table(table: pd.DataFrame, reference: str = "sumo") -> pd.DataFrame:
    """The spread over repetitions of one demand, from a sweep's tidy table: per label, plan,
    seed and :data:`SPREAD_METRICS` value, where the label has at least 2 repetitions of the
    demand: ``repetitions``, ``mean``, ``std`` (sample standard deviation over them), the
    ``reference`` label's on the same demand (``reference_repetitions``, ``reference_std``:
    SUMO's own spread with seeds of its own, NaN with fewer than 2) and ``ratio`` = std /
    reference_std (NaN where the reference's is NaN or 0)."""
    values = rollout_values(table)
    records = []
    for (label, plan, seed), group in values.groupby(["label", "plan", "seed"], sort=True):
        if len(group) < 2:
            continue
        ref = values[(values["label"] == reference) & (values["plan"] == plan)
                     & (values["seed"] == seed)]
        for name in SPREAD_METRICS:
            std = float(group[name].std(ddof=1))
            ref_std = float(ref[name].std(ddof=1)) if len(ref) >= 2 else float("nan")
            records.append({"label": label, "plan": plan, "seed": seed, "metric": name,
                            "repetitions": len(group), "mean": float(group[name].mean()),
                            "std": std, "reference_repetitions": len(ref),
                            "reference_std": ref_std,
                            "ratio": std / ref_std if ref_std > 0 else float("nan")})
    return pd.DataFrame.from_records(records)


def ranking_agreement(table: pd.DataFrame, reference: str = "sumo", resamples: int = 1000,
                      seed: int = 0) -> pd.DataFrame:
    """How often a driver ranks a sweep's plans as the ``reference`` does, under its own
    sampling noise. For each label other than the reference: the plans both ran, on the demand
    seeds both ran on every one of them; ``resamples`` seeded bootstrap resamples each draw
    one repetition of the label per plan and demand, rank the plans by the mean
    :data:`RANKING_METRIC` over demands, and compare with the reference's ranking (by its mean
    over all its repetitions and those demands) by Kendall's tau (tau-b; a resample whose
    plans all tie counts 0). One row per label with at least 2 such plans: ``plans``,
    ``demands``, ``resamples``, ``identical_share`` (share of resamples with tau 1: the same
    ranking) and ``mean_tau``."""
    from scipy.stats import kendalltau

    values = rollout_values(table).dropna(subset=[RANKING_METRIC])
    ref = values[values["label"] == reference]
    records = []
    for label, own in values[values["label"] != reference].groupby("label", sort=True):
        rng = np.random.default_rng(seed)  # each label's draws, whatever the others
        plans = sorted(set(own["plan"]) & set(ref["plan"]))
        seeds = sorted(set.intersection(*(set(who.loc[who["plan"] == p, "seed"])
                                          for who in (own, ref) for p in plans))
                       if plans else set())
        if len(plans) < 2 or not seeds:
            continue
        ref_mean = [ref.loc[(ref["plan"] == p) & ref["seed"].isin(seeds), RANKING_METRIC].mean()
                    for p in plans]
        draws = np.zeros((resamples, len(plans)))
        for i, plan in enumerate(plans):
            for s in seeds:
                reps = own.loc[(own["plan"] == plan) & (own["seed"] == s),
                               RANKING_METRIC].to_numpy()
                draws[:, i] += reps[rng.integers(0, len(reps), resamples)]
        taus = np.array([kendalltau(d, ref_mean).statistic for d in draws / len(seeds)])
        taus = np.nan_to_num(taus, nan=0.0)
        records.append({"label": label, "plans": len(plans), "demands": len(seeds),
                        "resamples": resamples,
                        "identical_share": float(np.mean(np.isclose(taus, 1.0))),
                        "mean_tau": float(taus.mean())})
    return pd.DataFrame.from_records(records)


def divergence_table(root: Path, specs: list[RolloutSpec], reference: str = "sumo"
                     ) -> pd.DataFrame:
    """Per finished rollout (``label, plan, seed, repetition``): the Jensen-Shannon divergence
    in bits of its :data:`DIVERGED_QUANTITIES` distributions (all vehicles) to those of the
    ``reference`` label's rollout of the same plan and seed, one column per quantity; empty
    without the reference. A rollout evaluated with other bins than :data:`.macro.BINS` (an
    older version of the code) is an error that names the command to evaluate it again."""
    from .macro import BINS, compare_distributions

    def load(spec: RolloutSpec) -> pd.DataFrame | None:
        folder = root / ROLLOUTS_DIR / spec.name
        if not (folder / ROWS_NAME).exists():
            return None
        d = pd.read_csv(folder / DISTRIBUTIONS_PATH)
        d = d[(d["group"] == "all") & d["quantity"].isin(DIVERGED_QUANTITIES)]
        for quantity in DIVERGED_QUANTITIES:
            lows = d.loc[d["quantity"] == quantity, "bin_lo"].to_numpy()
            edges = BINS[quantity][:-1]
            if len(lows) != len(edges) or not np.allclose(lows, edges):
                raise InputError(f"{folder / DISTRIBUTIONS_PATH}: its {quantity} bins are not "
                                 f"this code's; evaluate it again: `inttrajsim evaluate {folder}"
                                 f" --out {folder / DISTRIBUTIONS_PATH.parent}`")
        return d

    truths = {(s.plan, s.seed): s for s in specs if s.label == reference and s.repetition == 0}
    loaded: dict[tuple[str, int], pd.DataFrame | None] = {}  # each reference read once
    records = []
    for spec in specs:
        key = (spec.plan, spec.seed)
        if spec.label == reference or key not in truths:
            continue
        if key not in loaded:
            loaded[key] = load(truths[key])
        rollout, truth = load(spec), loaded[key]
        if rollout is None or truth is None:
            continue
        js = compare_distributions(truth, rollout).set_index("quantity")["js_bits"]
        records.append({"label": spec.label, "plan": spec.plan, "seed": spec.seed,
                        "repetition": spec.repetition, **js.reindex(DIVERGED_QUANTITIES)})
    return pd.DataFrame.from_records(records)
