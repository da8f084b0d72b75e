"""Command line: ``inttrajsim generate | simulate | evaluate | ssm-check``.

Bad input ends with one line on stderr naming the problem and the fix, and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import InputError
from .scales import DEFAULT_SEED, SCALES, eval_seed, get_scale


def _kept(folder: Path, expected: dict, force: bool) -> bool:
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
        f"{old.get('seed')}, {old.get('duration_s')} s, plan {old.get('plan', {}).get('name')}):"
        f" pass --force to overwrite it or choose another --out")


def _scenario_args(args: argparse.Namespace) -> None:
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration {args.duration} is not positive: pass a number of "
                         f"simulated seconds > 0")
    if args.seed < 0:
        raise InputError(f"--seed {args.seed} is negative: pass a seed >= 0")


def _generate(args: argparse.Namespace) -> int:
    from .groundtruth import record_ground_truth
    from .intersection_map import IntersectionMap
    from .recording import write_recording
    from .scenario import Scenario, load_plan

    scale = get_scale(args.scale)
    _scenario_args(args)
    imap = IntersectionMap()
    plan = load_plan(args.plan, n_links=imap.n_links)
    out = Path(args.out)
    if args.duration is not None:
        jobs = [(out, Scenario(plan, args.seed, args.duration))]
    else:
        jobs = [(out / "train", Scenario(plan, args.seed, scale.train_duration)),
                (out / "eval", Scenario(plan, eval_seed(args.seed), scale.eval_duration))]

    todo = [(folder, scenario) for folder, scenario in jobs  # check all before the first run
            if not _kept(folder, {"scenario": scenario.to_json(), "driver": "sumo"}, args.force)]
    for folder, scenario in todo:
        frame, meta = record_ground_truth(scenario, imap, progress=not args.quiet)
        path = write_recording(frame, {**meta, "scale": scale.name}, folder)
        v = meta["vehicles"]
        print(f"{path}: {len(frame)} rows, {v['recorded']} of {v['inserted']} vehicles, "
              f"seed {scenario.seed}, {scenario.duration:g} s, plan {scenario.plan.name}")
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from .closed_loop import make_driver, simulate
    from .intersection_map import IntersectionMap
    from .recording import write_recording
    from .scenario import Scenario, load_plan

    scale = get_scale(args.scale)
    _scenario_args(args)
    driver = make_driver(args.driver, args.checkpoint, sample=args.sample, seed=args.seed)
    imap = IntersectionMap()
    plan = load_plan(args.plan, n_links=imap.n_links)
    scenario = Scenario(plan, eval_seed(args.seed),
                        args.duration if args.duration is not None else scale.eval_duration)
    out = Path(args.out)
    expected = {"scenario": scenario.to_json(), "driver": driver.name,
                "checkpoint_sha256": getattr(driver, "checkpoint_sha256", None)}
    if _kept(out, expected, args.force):
        return 0
    frame, meta = simulate(scenario, driver, imap, progress=not args.quiet)
    path = write_recording(frame, {**meta, "scale": scale.name}, out)
    v = meta["vehicles"]
    removed = ", ".join(f"{k} {len(ids)}" for k, ids in v["removed"].items()) or "none"
    print(f"{path}: {len(frame)} rows, driver {driver.name}, {v['inserted']} vehicles inserted, "
          f"{v['driven_by_driver']} driven by the driver, {len(v['completed'])} completed, "
          f"removed: {removed}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from .evaluation import evaluate_dir

    result, written = evaluate_dir(args.recording, args.out)
    total = result.table[result.table["Trajectory Cluster"] == "Total"].iloc[0]
    print(f"{args.out}: {len(result.vehicles)} vehicles, "
          + ", ".join(f"{c} {int(total[c])}" for c in result.table.columns[2:9]))
    for path in written:
        print(f"  {path}")
    return 0


def _ssm_check(args: argparse.Namespace) -> int:
    from .fileio import atomic_write
    from .intersection_map import IntersectionMap
    from .recording import read_recording
    from .ssm import ttc_cross_check

    frame, meta = read_recording(args.recording)
    pairs, summary = ttc_cross_check(frame, meta, IntersectionMap(), progress=not args.quiet)
    out = Path(args.out)
    atomic_write(out / "ttc_cross_check_pairs.csv", lambda p: pairs.to_csv(p, index=False))
    atomic_write(out / "ttc_cross_check.csv", lambda p: summary.to_csv(p, index=False))
    print(summary.to_string(index=False))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="inttrajsim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser(
        "generate", help="SUMO ground-truth recording(s) of the intersection",
        description="Run SUMO on the intersection and write DIR/recording.parquet and "
                    "DIR/recording.json; without --duration, DIR/train and DIR/eval at the "
                    "scale's sizes (eval seed = seed + 1000).")
    gen.add_argument("--scale", default="paper", help=f"one of {', '.join(SCALES)} "
                     "(default paper)")
    gen.add_argument("--seed", type=int, default=DEFAULT_SEED, help="demand and SUMO seed")
    gen.add_argument("--duration", type=float, help="one recording of this many simulated "
                     "seconds of demand instead of the scale's train and eval pair")
    gen.add_argument("--plan", default="paper", help="signal plan: a shipped name or the path "
                     "of a SUMO additional file with <tlLogic id=\"C\">")
    gen.add_argument("--out", required=True, help="output folder")
    gen.add_argument("--force", action="store_true", help="overwrite existing recordings")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(func=_generate)

    sim = sub.add_parser(
        "simulate", help="simulation-in-the-loop: a driver drives the vehicles inside SUMO",
        description="SUMO inserts the evaluation demand (seed + 1000) and runs the plan; each "
                    "vehicle is driven by SUMO for its first 20 steps in the study area, then "
                    "by the driver. Writes DIR/recording.parquet and DIR/recording.json.")
    sim.add_argument("--driver", required=True,
                     help="sumo, constant-velocity, inttrajsim or earlier")
    sim.add_argument("--checkpoint", help="model checkpoint (drivers inttrajsim and earlier)")
    sim.add_argument("--sample", action="store_true",
                     help="sample the next position instead of the most likely mode's mean")
    sim.add_argument("--scale", default="paper", help=f"one of {', '.join(SCALES)} "
                     "(default paper: the 4000 s evaluation demand)")
    sim.add_argument("--seed", type=int, default=DEFAULT_SEED,
                     help="seed of the scale (the evaluation demand uses seed + 1000)")
    sim.add_argument("--duration", type=float, help="seconds of demand instead of the scale's")
    sim.add_argument("--plan", default="paper", help="signal plan name or file")
    sim.add_argument("--out", required=True, help="output folder")
    sim.add_argument("--force", action="store_true", help="overwrite an existing recording")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=_simulate)

    ev = sub.add_parser(
        "evaluate", help="traffic-engineering metrics of a recording, per trajectory cluster",
        description="Write DIR/table.csv|md|tex (the paper's columns per cluster), "
                    "vehicles.parquet, events.csv, macro.csv, distributions.csv and, for a "
                    "driver the paper reports, table_vs_paper.csv|md.")
    ev.add_argument("recording", help="folder with recording.parquet and recording.json")
    ev.add_argument("--out", required=True, help="output folder")
    ev.set_defaults(func=_evaluate)

    ssm = sub.add_parser(
        "ssm-check", help="rerun a SUMO recording with SUMO's SSM device and compare TTC",
        description="Rerun the recording's scenario with SUMO's SSM device (TTC < 1 s) and "
                    "write DIR/ttc_cross_check.csv (per movement pair) and "
                    "DIR/ttc_cross_check_pairs.csv.")
    ssm.add_argument("recording", help="folder of a ground-truth recording")
    ssm.add_argument("--out", required=True, help="output folder")
    ssm.add_argument("--quiet", action="store_true", help="no progress bar")
    ssm.set_defaults(func=_ssm_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as exc:
        print(f"inttrajsim: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
