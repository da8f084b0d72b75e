"""The pipeline's steps as functions: what the command line and the notebooks both call.

Each step checks its input first (clear :class:`InputError` before any long run), keeps an
existing output that was made from the same inputs (so an interrupted pipeline resumes where
it stopped) and refuses, unless ``force``, to overwrite an output made from other inputs.
"""

from __future__ import annotations

import math
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import InputError
from .scales import DEFAULT_SEED, EVAL_SEED_OFFSET, MAX_SEED, eval_seed, get_scale

if TYPE_CHECKING:
    import pandas as pd


def check_seed(seed: int, option: str = "--seed") -> None:
    """A seed the whole pipeline can take: SUMO's ``--seed`` is a 32-bit signed integer and
    the evaluation demand adds :data:`.scales.EVAL_SEED_OFFSET`."""
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
        raise InputError(f"{option} {seed!r} is out of range: pass an integer from 0 to "
                         f"{MAX_SEED} (SUMO's seed is 32-bit and the evaluation demand adds "
                         f"{EVAL_SEED_OFFSET})")


def check_duration(duration: float | None) -> None:
    """A ``--duration`` a run can take: positive, finite and at most
    :data:`.constants.MAX_DURATION_S` (checked before any work)."""
    from .constants import MAX_DURATION_S

    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise InputError(f"--duration {duration} is not a positive, finite number: pass a "
                         f"number of simulated seconds > 0")
    if duration is not None and duration > MAX_DURATION_S:
        raise InputError(f"--duration {duration:g} s is longer than a run may be "
                         f"({MAX_DURATION_S:g} s, a day of traffic): pass a shorter one")


def check_run_arguments(seed: int, duration: float | None = None) -> None:
    check_duration(duration)
    check_seed(seed)


def kept(folder: Path, expected: dict, force: bool) -> bool:
    """True if ``folder`` already holds the recording ``expected`` describes (then it is kept);
    an :class:`InputError` if it holds another one and ``force`` is not set."""
    from .recording import check_data, read_metadata

    if force or not (folder / "recording.json").exists():
        return False
    meta = read_metadata(folder)
    if all(meta.get(key) == value for key, value in expected.items()):
        try:
            check_data(folder, meta)
        except InputError as exc:
            print(f"{folder}: recording of this scenario is damaged ({exc}); regenerating it")
            return False
        print(f"{folder}: recording of this scenario already present and verified, kept "
              f"(--force regenerates it)")
        return True
    old = meta.get("scenario", {})
    raise InputError(
        f"{folder} already holds a recording of another run (driver {meta.get('driver')}, seed "
        f"{old.get('seed')}, {old.get('duration_s')} s, plan {old.get('plan', {}).get('name')}, "
        f"driver settings {meta.get('driver_settings')}): pass --force to overwrite it or choose "
        f"another --out")


def generate_recordings(out: str | Path, scale: str = "paper", seed: int = DEFAULT_SEED,
                        duration: float | None = None, plan: str = "paper",
                        parts: tuple[str, ...] = ("train", "eval"), force: bool = False,
                        progress: bool = True, random_stops: float | None = None
                        ) -> list[Path]:
    """Ground-truth recordings: ``out`` itself when ``duration`` is given, else ``out/train``
    (seed) and ``out/eval`` (seed + 1000) at the scale's horizons, as far as ``parts`` asks.
    ``random_stops``: the share of vehicles made to stop once at random
    (:class:`.groundtruth.RandomStops`, stop-and-go training data)."""
    from .fileio import locked_folder
    from .groundtruth import RandomStops, record_ground_truth
    from .intersection_map import IntersectionMap
    from .recording import write_recording
    from .scenario import Scenario, load_plan

    if not str(out).strip():
        raise InputError("--out is empty: pass the path of a folder (e.g. --out data/ci)")
    sizes = get_scale(scale)
    check_run_arguments(seed, duration)
    if random_stops is not None and not 0.0 < random_stops <= 1.0:
        raise InputError(f"--random-stops {random_stops} is not a share of the vehicles: pass "
                         f"a number in (0, 1]")
    stops = RandomStops(random_stops) if random_stops is not None else None
    imap = IntersectionMap()
    signal_plan = load_plan(plan, n_links=imap.n_links)
    out = Path(out)
    if duration is not None:
        jobs = [(out, Scenario(signal_plan, seed, duration))]
    else:
        jobs = [(out / part, Scenario(signal_plan, *(
            (seed, sizes.train_duration) if part == "train"
            else (eval_seed(seed), sizes.eval_duration)))) for part in parts]
    with ExitStack() as held:  # every folder checked and locked before the first run
        todo = [(folder, scenario) for folder, scenario in jobs
                if not kept(held.enter_context(locked_folder(folder)),
                            {"scenario": scenario.to_json(), "driver": "sumo",
                             "random_stops": stops.to_json() if stops else None}, force)]
        for folder, scenario in todo:
            recording = record_ground_truth(scenario, imap, progress=progress, stops=stops)
            path = write_recording(recording.with_meta(scale=sizes.name), folder)
            v = recording.vehicles
            print(f"{path}: {len(recording.frame)} rows, {v['recorded']} of {v['inserted']} vehicles, "
                  f"seed {scenario.seed}, {scenario.duration:g} s, plan {scenario.plan.name}")
    return [folder for folder, _ in jobs]


#: In a rollout's folder while it runs: the placement log the watcher reads after a crash,
#: and the child's result; temporary files (``.tmp``) that the next run into a folder deletes
#: if a killed run left them.
_PLACEMENT_LOG = ".placements.tmp"
_CHILD_RESULT = ".rollout-result.tmp"
#: Written into a rollout's folder when SUMO crashes: the last placements, for a bug report.
CRASH_PLACEMENTS_NAME = "crash_placements.csv"


def _route_file(routes: str | Path | None):
    """The checked route file (:func:`.routes.check_routes` against the compiled map), or
    None: the parent checks it before the child starts, the child reads it the same way."""
    if routes is None:
        return None
    from .routes import check_routes, network_edges
    from .scenario import compile_network

    return check_routes(routes, network_edges(compile_network()))


def run_rollout(out: str | Path, driver: str, checkpoint: str | None = None,
                scale: str = "paper", seed: int = DEFAULT_SEED, duration: float | None = None,
                plan: str = "paper", sample: bool = False, force: bool = False,
                progress: bool = True, rules: tuple[str, ...] | None = None,
                driver_seed: int | None = None, replan_steps: int | None = None,
                routes: str | Path | None = None, sumo_seed: int | None = None) -> Path:
    """Simulation-in-the-loop on the scale's evaluation demand (seed + 1000), into ``out``;
    ``sumo_seed``: SUMO's own seed where it is not the demand's (a repetition of the demand,
    :func:`.scenario.repetition_seed`);
    ``rules``: named rules of a learned driver (:data:`.model_driver.RULES`);
    ``replan_steps``: steps a learned driver drives of each plan (both None: as its checkpoint
    records; a learned driver without ``checkpoint`` is the recommended one); ``routes``: a
    SUMO route file to run instead of the scale's demand (:func:`.scenario.check_routes`);
    ``driver_seed``:
    the seed of a sampling driver's draws (default ``seed``; a sweep's repetitions of one
    demand differ in it).

    Everything is checked here first (arguments, plan, checkpoint, the output folder, which
    stays locked for the run); the rollout itself runs in a child process that this one
    watches, so that a crash of SUMO (a signal, not a Python error) is reported as one
    :class:`.errors.SimulationCrashed` naming the step, the simulated time and the vehicles
    just placed, with the run's last placements kept in ``out/crash_placements.csv``.
    """
    from .drivers import make_driver
    from .fileio import locked_folder
    from .intersection_map import IntersectionMap
    from .recording import SIDECAR_NAME
    from .scenario import Scenario, load_plan

    sizes = get_scale(scale)
    check_run_arguments(seed, duration)
    imap = IntersectionMap()
    driver_seed = seed if driver_seed is None else driver_seed
    the_driver = make_driver(driver, checkpoint, sample=sample, seed=driver_seed, imap=imap,
                             rules=rules, replan_steps=replan_steps)
    route_file = _route_file(routes)
    horizon = (duration if duration is not None else
               route_file.last_depart + 1.0 if route_file else sizes.eval_duration)
    if sumo_seed is not None and (isinstance(sumo_seed, bool) or not isinstance(sumo_seed, int)
                                  or not 0 <= sumo_seed < 2**31):
        raise InputError(f"SUMO seed {sumo_seed!r} is not a whole number from 0 to 2^31 - 1")
    scenario = Scenario(load_plan(plan, n_links=imap.n_links), eval_seed(seed), horizon,
                        routes=route_file, sumo_seed=sumo_seed)
    expected = {"scenario": scenario.to_json(), "driver": the_driver.name,
                "checkpoint_sha256": getattr(the_driver, "checkpoint_sha256", None),
                "driver_settings": getattr(the_driver, "settings", None)}
    with locked_folder(out) as folder:
        if kept(folder, expected, force):
            return folder
        (folder / SIDECAR_NAME).unlink(missing_ok=True)  # the old run no longer vouched for
        (folder / CRASH_PLACEMENTS_NAME).unlink(missing_ok=True)
        job = {"out": str(folder), "driver": driver,
               "checkpoint": getattr(the_driver, "checkpoint", None), "sample": sample,
               "seed": driver_seed, "plan": str(plan), "scenario_seed": scenario.seed,
               "sumo_seed": sumo_seed,
               "duration": scenario.duration, "scale": sizes.name, "progress": progress,
               "rules": list(getattr(the_driver, "rules", ())),
               "replan_steps": getattr(the_driver, "replan_steps", 1),
               "routes": route_file.path if route_file else None}
        result = _watch_rollout(folder, job)
    print(result)
    return folder


def _watch_rollout(folder: Path, job: dict, command: list[str] | None = None) -> str:
    """Run :func:`rollout_child` on ``job`` in a child process (``command``, by default this
    Python calling it) and wait for it; its summary line, or the error it ended with (SUMO's
    crash included)."""
    import json
    import signal
    import subprocess
    import sys

    from .closed_loop import PlacementLog
    from .errors import SimulationCrashed
    from .constants import STEP_LENGTH
    from .scenario import die_with_parent

    log, result = folder / _PLACEMENT_LOG, folder / _CHILD_RESULT
    result.unlink(missing_ok=True)
    PlacementLog.reserve(log)  # a full disk is one line here, not a SIGBUS in the child
    try:
        proc = subprocess.run(
            command or [sys.executable, "-c", "from inttrajsim.pipeline import rollout_child; "
                        "rollout_child()"], input=json.dumps(job), text=True,
            preexec_fn=die_with_parent)
        if proc.returncode == 0:
            return json.loads(result.read_text())["summary"]
        if proc.returncode == 2:
            raise InputError(json.loads(result.read_text())["error"])
        if proc.returncode > 0:
            raise RuntimeError(f"the {job['driver']} rollout failed with exit code "
                               f"{proc.returncode} (its traceback is above)")
        name = signal.Signals(-proc.returncode).name
        step, rows = (PlacementLog.read(log) if log.exists() and log.stat().st_size
                      else (-1, None))
        if rows is None or step < 0:
            raise SimulationCrashed(
                f"SUMO crashed ({name}) in the {job['driver']} rollout (seed "
                f"{job['scenario_seed']}, plan {job['plan']}) before the driver placed any "
                f"vehicle")
        rows.to_csv(folder / CRASH_PLACEMENTS_NAME, index=False)
        placed = rows.loc[rows["step"] == step, "vehicle_id"].tolist()
        raise SimulationCrashed(
            f"SUMO crashed ({name}) in simulation step {step + 1} (t = "
            f"{(step + 1) * STEP_LENGTH:.1f} s) of the {job['driver']} rollout (seed "
            f"{job['scenario_seed']}, plan {job['plan']}), right after the driver placed "
            f"{len(placed)} vehicles ({', '.join(placed[:12])}{' ...' if len(placed) > 12 else ''}"
            f"); no recording was written; the last {rows['step'].nunique()} steps' placements "
            f"are in {folder / CRASH_PLACEMENTS_NAME} for a bug report")
    finally:
        log.unlink(missing_ok=True)
        result.unlink(missing_ok=True)


def rollout_child() -> None:
    """The child process of :func:`run_rollout`: reads the job (JSON) from stdin, runs the
    closed loop with its placement log and writes the recording; exit code 2 and the message
    in the result file for bad input."""
    import json
    import sys

    from .closed_loop import PlacementLog, simulate
    from .drivers import make_driver
    from .fileio import atomic_write_text
    from .intersection_map import IntersectionMap
    from .recording import write_recording
    from .scenario import Scenario, load_plan

    import libsumo

    job = json.loads(sys.stdin.read())
    folder = Path(job["out"])
    try:
        imap = IntersectionMap()
        driver = make_driver(job["driver"], job["checkpoint"], sample=job["sample"],
                             seed=job["seed"], imap=imap, rules=tuple(job["rules"]),
                             replan_steps=job["replan_steps"])
        route_file = _route_file(job.get("routes"))
        scenario = Scenario(load_plan(job["plan"], n_links=imap.n_links), job["scenario_seed"],
                            job["duration"], routes=route_file, sumo_seed=job["sumo_seed"])
        recording = simulate(scenario, driver, imap, progress=job["progress"],
                             log=PlacementLog(folder / _PLACEMENT_LOG))
        path = write_recording(recording.with_meta(scale=job["scale"]), folder)
    except InputError as exc:
        atomic_write_text(folder / _CHILD_RESULT, json.dumps({"error": str(exc)}))
        sys.exit(2)
    except (libsumo.TraCIException, libsumo.FatalTraCIError) as exc:
        if not job.get("routes"):
            raise
        # what routes.check_routes does not check, SUMO refuses as it loads the file
        atomic_write_text(folder / _CHILD_RESULT, json.dumps({"error": (
            f"SUMO refused route file {job['routes']} ({exc}; SUMO's own message, if any, "
            f"is above): fix the file")}))
        sys.exit(2)
    v = recording.vehicles
    removed = ", ".join(f"{k} {len(ids)}" for k, ids in v["removed"].items()) or "none"
    atomic_write_text(folder / _CHILD_RESULT, json.dumps({"summary": (
        f"{path}: {len(recording.frame)} rows, driver {driver.name}, {v['inserted']} vehicles inserted, "
        f"{v['driven_by_driver']} driven by the driver, {len(v['completed'])} completed, "
        f"removed: {removed}")}))


def driver_exam(driver: str, checkpoint: str | None, out: str | Path,
                rules: tuple[str, ...] | None = None, replan_steps: int | None = None
                ) -> pd.DataFrame:
    """The driving exam (:mod:`.exam`) of a driver, written to ``out/exam.csv``; its results.
    ``rules`` and ``replan_steps``: None drives a checkpoint as it records."""
    from .drivers import make_driver
    from .exam import run_exam
    from .fileio import atomic_write
    from .intersection_map import IntersectionMap

    imap = IntersectionMap()
    the_driver = make_driver(driver, checkpoint, imap=imap, rules=rules,
                             replan_steps=replan_steps)
    if not the_driver.moves_vehicles:
        raise InputError(f"driver {driver} moves no vehicle: the exam is for drivers that do")
    results = run_exam(the_driver, imap)
    atomic_write(Path(out) / "exam.csv", lambda p: results.to_csv(p, index=False))
    return results


def recording_summary(folders: list[Path]) -> pd.DataFrame:
    """One row per recording: seed, horizon, vehicles, rows, and vehicles per movement."""
    import pandas as pd

    from .recording import read_recording

    records = []
    for folder in folders:
        recording = read_recording(folder)
        frame, scenario = recording.frame, recording.scenario
        per_vehicle = frame.groupby("vehicle_id")[["approach", "maneuver"]].first()
        movement = (per_vehicle["approach"] + " " + per_vehicle["maneuver"]).value_counts()
        records.append({"recording": str(folder), "driver": recording.driver,
                        "seed": scenario["seed"], "duration_s": scenario["duration_s"],
                        "vehicles": recording.vehicles["inserted"], "rows": len(frame),
                        **movement.sort_index().to_dict()})
    return pd.DataFrame.from_records(records)


def evaluate_into(recording: str | Path, out: str | Path) -> pd.DataFrame:
    """`inttrajsim evaluate`: every table of a recording into ``out``; returns the cluster table."""
    from .evaluation import evaluate_dir

    result, _ = evaluate_dir(recording, out)
    return result.table


def evaluate_open_loop(checkpoints: list[str | Path], data_dir: str | Path, out_dir: str | Path,
                       device: str = "auto", progress: bool = True,
                       exemplars: int | None = None) -> Path:
    """Evaluate each checkpoint and constant velocity on the recording ``data_dir``: every
    exemplar, or ``exemplars`` of them evenly spaced (:attr:`.scales.Scale.open_loop_exemplars`).

    Writes ``out_dir/open_loop.csv`` (one row per predictor) and returns its path.
    """
    import numpy as np

    from .dataset import load_exemplars
    from .open_loop import (CONSTANT_VELOCITY, constant_velocity_metrics, exemplar_tensors,
                           open_loop_metrics, write_table)
    from .checkpoint import load_checkpoint, resolve_device

    dev = resolve_device(device)
    models = [(Path(c), *load_checkpoint(c, device=dev)) for c in checkpoints]  # fail early
    ex = load_exemplars(data_dir, progress=progress)
    tensors = exemplar_tensors(ex.arrays)
    index = np.arange(len(ex))
    if exemplars is not None and exemplars < len(index):
        index = np.unique(np.linspace(0, len(ex) - 1, exemplars).astype(int))
    sha = ex.meta["parquet_sha256"]
    rows = [{"predictor": CONSTANT_VELOCITY, "exemplars": len(index),
             **constant_velocity_metrics(tensors, index), "checkpoint": "", "data_sha256": sha}]
    for path, model, ckpt in models:
        metrics = open_loop_metrics(model, tensors, index, dev, progress=progress)
        rows.append({"predictor": ckpt["model"], "exemplars": len(index), **metrics,
                     "checkpoint": str(path), "data_sha256": sha})
    return write_table(rows, Path(out_dir) / "open_loop.csv")


def _stages_to_train(recipe, folders: dict[str, Path], model: str) -> list:
    """The stages of ``recipe`` to run or keep, in order: the last one, and the parent of each
    of those whose run has not finished (a stage whose children are all trained is not needed:
    a shipped recipe commits the last stage's checkpoint only)."""
    from .checkpoint import BEST_NAME, LAST_NAME, read_checkpoint

    def finished(stage) -> bool:
        last = folders[stage.name] / LAST_NAME
        if last.exists():
            ckpt = read_checkpoint(last, model)
            return ckpt["epoch"] >= ckpt["config"]["epochs"]
        return (folders[stage.name] / BEST_NAME).exists()

    by_name = {stage.name: stage for stage in recipe.stages}
    chosen, stage = [], recipe.stages[-1]
    while True:
        chosen.append(stage)
        if finished(stage) or stage.parent not in by_name:
            break
        stage = by_name[stage.parent]
    return chosen[::-1]


def train_recipe(name: str, scale: str = "paper", models: tuple[str, ...] | None = None,
                 seed: int = 0, out: str | Path | None = None, data_dir: str | Path = "data",
                 device: str = "auto", threads: int | None = None,
                 progress: bool = True) -> dict[str, Path]:
    """Every stage of recipe ``name`` (:mod:`.recipe`) for each of ``models`` (default: the
    recipe's), generating its recordings under ``data_dir/SCALE`` where missing: each model's
    best checkpoint of the last stage, by model.

    Resumable: a stage whose run finished is kept, one that was killed goes on from its
    ``last.pt``, so rerunning the same command after an interruption finishes the recipe.
    ``seed`` seeds every stage (its replicate runs). A recipe that extends another trains
    that one first (or keeps it), in that recipe's own folders."""
    from .checkpoint import BEST_NAME, LAST_NAME, read_checkpoint
    from .recipe import (checkpoint_dir, fine_tune_config, get_recipe, new_config,
                         resume_config, stage_values)
    from .train import train

    recipe = get_recipe(name)
    get_scale(scale)
    check_seed(seed)
    models = tuple(models or recipe.models)
    unknown = sorted(set(models) - set(recipe.models))
    if unknown:
        raise InputError(f"recipe {name} trains {', '.join(recipe.models)}, not "
                         f"{', '.join(unknown)}")
    if out is not None and not str(out).strip():
        raise InputError("--out is empty: pass the path of a folder (or leave --out out for "
                         "the recipe's own)")
    out = Path(out) if out is not None else checkpoint_dir(name, scale, seed)
    inherited: dict[str, dict[str, Path]] = {}  # the extended recipe's stage folders, by model
    if recipe.extends is not None:  # that recipe first, in its own folders
        train_recipe(recipe.extends, scale, models, seed, None, data_dir, device, threads,
                     progress)
        base = get_recipe(recipe.extends)
        inherited = {model: base.stage_folders(model, checkpoint_dir(base.name, scale, seed))
                     for model in models}
    data = {}
    for spec in recipe.recordings.values():  # every recording first: no long run fails late
        folder = Path(data_dir) / scale / spec.name
        generate_recordings(folder, scale, spec.seed(), spec.duration(scale),
                            random_stops=spec.random_stops, progress=progress)
        data[spec.name] = folder
    best = {}
    for model in models:
        folders = {**inherited.get(model, {}), **recipe.stage_folders(model, out)}
        for stage in _stages_to_train(recipe, folders, model):
            folder, values = folders[stage.name], stage_values(recipe, stage, scale, seed)
            parent = folders[stage.parent] / BEST_NAME if stage.parent else None
            done = folder / BEST_NAME
            if (folder / LAST_NAME).exists():
                last = read_checkpoint(folder / LAST_NAME, model)
                if last["epoch"] >= last["config"]["epochs"]:
                    print(f"{folder}: stage {stage.name} of {name} already trained, kept")
                    continue
                config, resume = resume_config(folder / LAST_NAME, model, {}), folder / LAST_NAME
            elif done.exists():
                print(f"{folder}: stage {stage.name} of {name} already trained, kept")
                continue
            else:
                resume = None
                if parent is None:
                    config = new_config(model, scale, values)
                else:
                    values.setdefault("epochs", get_scale(scale).training["epochs"])
                    config = fine_tune_config(parent, model, values)
            parent_sha = config.init_sha256
            print(f"[recipe {name}] {model}: stage {stage.name} ({config.epochs} epochs) "
                  f"-> {folder}", flush=True)
            train(config, [data[d] for d in stage.data], folder, device=device, resume=resume,
                  progress=progress, threads=threads, init=None if resume else parent,
                  recipe=recipe.record(stage.name, parent_sha))
        best[model] = folders[recipe.stages[-1].name] / BEST_NAME
    return best
