"""The pipeline's steps as functions: what the command line and the notebooks both call.

Each step checks its input first (clear :class:`InputError` before any long run), keeps an
existing output that was made from the same inputs (so an interrupted pipeline resumes where
it stopped) and refuses, unless ``force``, to overwrite an output made from other inputs.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .errors import InputError
from .scales import DEFAULT_SEED, eval_seed, get_scale

if TYPE_CHECKING:
    import pandas as pd


def check_run_arguments(seed: int, duration: float | None = None) -> None:
    if duration is not None and not duration > 0:
        raise InputError(f"--duration {duration} is not positive: pass a number of simulated "
                         f"seconds > 0")
    if seed < 0:
        raise InputError(f"--seed {seed} is negative: pass a seed >= 0")


def kept(folder: Path, expected: dict, force: bool) -> bool:
    """True if ``folder`` already holds the recording ``expected`` describes (then it is kept);
    an :class:`InputError` if it holds another one and ``force`` is not set."""
    from .recording import read_metadata

    if force or not (folder / "recording.json").exists():
        return False
    meta = read_metadata(folder)
    if all(meta.get(key) == value for key, value in expected.items()):
        print(f"{folder}: recording of this scenario already present, kept (--force "
              f"regenerates it)")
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
                        progress: bool = True) -> list[Path]:
    """Ground-truth recordings: ``out`` itself when ``duration`` is given, else ``out/train``
    (seed) and ``out/eval`` (seed + 1000) at the scale's horizons, as far as ``parts`` asks."""
    from .groundtruth import record_ground_truth
    from .intersection_map import IntersectionMap
    from .recording import write_recording
    from .scenario import Scenario, load_plan

    sizes = get_scale(scale)
    check_run_arguments(seed, duration)
    imap = IntersectionMap()
    signal_plan = load_plan(plan, n_links=imap.n_links)
    out = Path(out)
    if duration is not None:
        jobs = [(out, Scenario(signal_plan, seed, duration))]
    else:
        jobs = [(out / part, Scenario(signal_plan, *(
            (seed, sizes.train_duration) if part == "train"
            else (eval_seed(seed), sizes.eval_duration)))) for part in parts]
    todo = [(folder, scenario) for folder, scenario in jobs  # check all before the first run
            if not kept(folder, {"scenario": scenario.to_json(), "driver": "sumo"}, force)]
    for folder, scenario in todo:
        frame, meta = record_ground_truth(scenario, imap, progress=progress)
        path = write_recording(frame, {**meta, "scale": sizes.name}, folder)
        v = meta["vehicles"]
        print(f"{path}: {len(frame)} rows, {v['recorded']} of {v['inserted']} vehicles, "
              f"seed {scenario.seed}, {scenario.duration:g} s, plan {scenario.plan.name}")
    return [folder for folder, _ in jobs]


def run_rollout(out: str | Path, driver: str, checkpoint: str | None = None,
                scale: str = "paper", seed: int = DEFAULT_SEED, duration: float | None = None,
                plan: str = "paper", sample: bool = False, force: bool = False,
                progress: bool = True) -> Path:
    """Simulation-in-the-loop on the scale's evaluation demand (seed + 1000), into ``out``."""
    from .closed_loop import make_driver, simulate
    from .intersection_map import IntersectionMap
    from .recording import write_recording
    from .scenario import Scenario, load_plan

    sizes = get_scale(scale)
    check_run_arguments(seed, duration)
    imap = IntersectionMap()
    the_driver = make_driver(driver, checkpoint, sample=sample, seed=seed, imap=imap)
    scenario = Scenario(load_plan(plan, n_links=imap.n_links), eval_seed(seed),
                        duration if duration is not None else sizes.eval_duration)
    out = Path(out)
    expected = {"scenario": scenario.to_json(), "driver": the_driver.name,
                "checkpoint_sha256": getattr(the_driver, "checkpoint_sha256", None),
                "driver_settings": getattr(the_driver, "settings", None)}
    if kept(out, expected, force):
        return out
    frame, meta = simulate(scenario, the_driver, imap, progress=progress)
    path = write_recording(frame, {**meta, "scale": sizes.name}, out)
    v = meta["vehicles"]
    removed = ", ".join(f"{k} {len(ids)}" for k, ids in v["removed"].items()) or "none"
    print(f"{path}: {len(frame)} rows, driver {the_driver.name}, {v['inserted']} vehicles "
          f"inserted, {v['driven_by_driver']} driven by the driver, {len(v['completed'])} "
          f"completed, removed: {removed}")
    return out


def recording_summary(folders: list[Path]) -> pd.DataFrame:
    """One row per recording: seed, horizon, vehicles, rows, and vehicles per movement."""
    import pandas as pd

    from .recording import read_recording

    records = []
    for folder in folders:
        frame, meta = read_recording(folder)
        per_vehicle = frame.groupby("vehicle_id")[["approach", "maneuver"]].first()
        movement = (per_vehicle["approach"] + " " + per_vehicle["maneuver"]).value_counts()
        records.append({"recording": str(folder), "driver": meta["driver"],
                        "seed": meta["scenario"]["seed"],
                        "duration_s": meta["scenario"]["duration_s"],
                        "vehicles": meta["vehicles"]["inserted"], "rows": len(frame),
                        **movement.sort_index().to_dict()})
    return pd.DataFrame.from_records(records)


def evaluate_into(recording: str | Path, out: str | Path) -> pd.DataFrame:
    """`inttrajsim evaluate`: every table of a recording into ``out``; returns the cluster table."""
    from .evaluation import evaluate_dir

    result, _ = evaluate_dir(recording, out)
    return result.table
