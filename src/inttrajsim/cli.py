"""Command line: ``inttrajsim generate | train | evaluate-open-loop | simulate | evaluate |
ssm-check | reproduce``.

Bad input ends with one line on stderr naming the problem and the fix, and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import InputError, SimulationCrashed
from .options import add_arguments as add_training_options
from .scales import DEFAULT_SEED, SCALES, get_scale


def _generate(args: argparse.Namespace) -> int:
    from .pipeline import generate_recordings

    generate_recordings(args.out, args.scale, args.seed, args.duration, args.plan,
                        force=args.force, progress=not args.quiet,
                        random_stops=args.random_stops)
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from .pipeline import check_seed, run_rollout

    if args.sample_seed is not None:
        if not args.sample:
            raise InputError("--sample-seed without --sample: only a sampling driver draws; "
                             "add --sample or drop --sample-seed")
        check_seed(args.sample_seed, "--sample-seed")
    run_rollout(args.out, args.driver, args.checkpoint, args.scale, args.seed, args.duration,
                args.plan, args.sample, args.force, progress=not args.quiet,
                rules=None if args.rule is None else tuple(args.rule),
                replan_steps=args.replan_steps, routes=args.routes,
                driver_seed=args.sample_seed)
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from .evaluation import evaluate_dir
    from .fileio import locked_folder

    with locked_folder(args.out):
        result, written = evaluate_dir(args.recording, args.out)
    total = result.table[result.table["Trajectory Cluster"] == "Total"].iloc[0]
    print(f"{args.out}: {len(result.vehicles)} vehicles, "
          + ", ".join(f"{c} {int(total[c])}" for c in result.table.columns[2:9]))
    for path in written:
        print(f"  {path}")
    return 0


def _ssm_check(args: argparse.Namespace) -> int:
    from .fileio import atomic_write, locked_folder
    from .intersection_map import IntersectionMap
    from .recording import read_metadata, read_recording
    from .ssm import check_rerunnable, ttc_cross_check

    check_rerunnable(read_metadata(args.recording), args.recording)  # before any work
    with locked_folder(args.out) as out:
        pairs, summary = ttc_cross_check(read_recording(args.recording), IntersectionMap(),
                                         progress=not args.quiet, where=args.recording)
        atomic_write(out / "ttc_cross_check_pairs.csv", lambda p: pairs.to_csv(p, index=False))
        atomic_write(out / "ttc_cross_check.csv", lambda p: summary.to_csv(p, index=False))
    print(summary.to_string(index=False))
    return 0


def _train(args: argparse.Namespace) -> int:
    from .options import given
    from .pipeline import train_recipe
    from .recipe import fine_tune_config, new_config, resume_config
    from .train import train

    values = given(args)
    if args.recipe is not None:
        extra = sorted({*values} - {"seed"}) + [f for f in ("data", "fine_tune", "resume")
                                                if getattr(args, f)]
        if extra:
            raise InputError(f"--recipe {args.recipe} runs the recipe's own stages and options "
                             f"(src/inttrajsim/recipes/{args.recipe}.toml): pass no "
                             f"{', '.join('--' + e.replace('_', '-') for e in extra)} with it "
                             f"(rerunning the same command resumes it)")
        best = train_recipe(args.recipe, args.scale or "paper",
                            (args.model,) if args.model else None, seed=values.get("seed", 0),
                            out=args.out, device=args.device, threads=args.threads,
                            progress=not args.quiet)
        for model, path in best.items():
            print(f"{model}: recipe {args.recipe} trained, best checkpoint {path}")
        return 0
    if not args.model or not args.out:
        raise InputError("pass --model inttrajsim|earlier and --out DIR, or --recipe NAME "
                         "(e.g. --recipe rest)")
    if args.resume and args.fine_tune:
        raise InputError("--resume goes on with a run, --fine-tune starts one: pass one")
    start = args.resume or args.fine_tune
    scale = args.scale or "paper"
    data = [Path(d) for d in args.data] if args.data else [Path("data") / scale / "train"]
    if len(set(data)) != len(data):
        raise InputError(f"--data {' '.join(map(str, data))} repeats a recording: list each once")
    for folder in data:
        if not (folder / "recording.json").exists():
            raise InputError(f"no training recording in {folder}: write one with `inttrajsim "
                             f"generate --scale {scale} --out data/{scale}` or pass --data")
    if args.resume:
        config = resume_config(args.resume, args.model, values)
    elif args.fine_tune:
        config = fine_tune_config(args.fine_tune, args.model, values)
    else:
        get_scale(scale)
        config = new_config(args.model, scale, values)
    if start and args.scale and args.scale != config.scale:
        raise InputError(f"--scale {args.scale}: {start} was trained at scale {config.scale}, "
                         f"which it keeps")
    last = train(config, data, args.out, device=args.device, resume=args.resume,
                 progress=not args.quiet, threads=args.threads, init=args.fine_tune)
    print(f"{args.out}: {config.model.model} trained for {last.get('epoch', 0)} epochs, "
          f"last validation NLL {last.get('val_nll', float('nan')):.2f}, best checkpoint "
          f"{Path(args.out) / 'best.pt'}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from .fileio import check_output_folder
    from .sweep import check_scheduler, plan_sweep, run_sweep

    get_scale(args.scale)
    if args.scheduler is not None:
        check_scheduler(args.scheduler)
    specs = plan_sweep(args.driver, args.plan or ["paper"], args.seeds, args.repetitions,
                       args.sample)
    check_output_folder(args.out)
    _, lines = run_sweep(specs, args.out, scale=args.scale, duration=args.duration,
                         workers=args.workers, scheduler=args.scheduler,
                         progress=not args.quiet, name=args.name)
    counts = lines["status"].value_counts().to_dict()
    print(f"{args.out}: {len(lines)} rollouts ({', '.join(f'{v} {k}' for k, v in counts.items())}"
          f"); table {Path(args.out) / (args.name + '.parquet')}")
    return 1 if counts.get("failed") else 0


def _evaluate_open_loop(args: argparse.Namespace) -> int:
    from .pipeline import evaluate_open_loop
    from .fileio import locked_folder

    if not (Path(args.data) / "recording.json").exists():
        raise InputError(f"no recording in {args.data}: pass a folder written by `inttrajsim "
                         f"generate` (e.g. data/paper/eval)")
    with locked_folder(args.out):
        path = evaluate_open_loop(args.checkpoint, args.data, args.out, device=args.device,
                                  progress=not args.quiet)
    print(path.read_text(), end="")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from .notebook import reproduce

    reproduce(args.scale, args.seed, from_scratch=args.from_scratch, sweep=args.sweep)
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
    gen.add_argument("--random-stops", type=float, metavar="SHARE",
                     help="stop-and-go training data: this share of the vehicles stops once "
                     "on its approach lane, 3-55 m before the stop line, for 2-20 s")
    gen.add_argument("--out", required=True, help="output folder")
    gen.add_argument("--force", action="store_true", help="overwrite existing recordings")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(func=_generate)

    tr = sub.add_parser(
        "train", help="train IntTrajSim or the earlier model: a named recipe, or one run",
        description="--recipe NAME runs every stage of a named recipe (src/inttrajsim/recipes/; "
                    "default out results/SCALE/checkpoints/NAME), generating its recordings "
                    "where missing; rerun the command to resume it. Otherwise one run of "
                    "--model into --out: best.pt, last.pt, metrics.csv and config.json.")
    tr.add_argument("--recipe", help="a named recipe: as_specified (the paper's) or rest (the "
                    "recommended)")
    tr.add_argument("--model", help="inttrajsim or earlier (with --recipe: one of its models)")
    tr.add_argument("--scale", help=f"one of {', '.join(SCALES)}: sets the epochs, batch size "
                    "and exemplars per epoch (default paper; a fine-tuned or resumed run keeps "
                    "its checkpoint's)")
    tr.add_argument("--data", action="append", help="training recording folder (default "
                    "data/SCALE/train); repeat it to train on several (e.g. a --random-stops "
                    "recording): the first one validates")
    add_training_options(tr)
    tr.add_argument("--fine-tune", metavar="CHECKPOINT", help="start from the weights of "
                    "CHECKPOINT and train --epochs more with its options, except those given "
                    "(the learning rate goes on where its decay left it)")
    tr.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda")
    tr.add_argument("--threads", type=int, help="torch CPU threads (default: torch's, or with "
                    "--resume the checkpoint's); results depend on it and it is recorded")
    tr.add_argument("--resume", help="OUT/last.pt of an interrupted run: go on from there "
                    "with its configuration (only --epochs may change)")
    tr.add_argument("--out", help="output folder")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)

    ol = sub.add_parser(
        "evaluate-open-loop", help="ADE/FDE, minADE_25/minFDE_25 and NLL on a recording",
        description="Predict every exemplar of the recording with each checkpoint and with "
                    "constant velocity; writes OUT/open_loop.csv.")
    ol.add_argument("--checkpoint", required=True, nargs="+", help="checkpoint(s) (best.pt)")
    ol.add_argument("--data", required=True, help="recording folder (e.g. data/paper/eval)")
    ol.add_argument("--out", required=True, help="output folder")
    ol.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda")
    ol.add_argument("--quiet", action="store_true", help="no progress bar")
    ol.set_defaults(func=_evaluate_open_loop)

    sim = sub.add_parser(
        "simulate", help="simulation-in-the-loop: a driver drives the vehicles inside SUMO",
        description="SUMO inserts the evaluation demand (seed + 1000) and runs the plan; each "
                    "vehicle is driven by SUMO for its first 20 steps in the study area, then "
                    "by the driver. Writes DIR/recording.parquet and DIR/recording.json.")
    sim.add_argument("--driver", required=True,
                     help="sumo, constant-velocity, inttrajsim or earlier")
    sim.add_argument("--checkpoint", help="model checkpoint of driver inttrajsim or earlier "
                     "(default: the recommended recipe's, results/paper/checkpoints/rest/)")
    sim.add_argument("--sample", action="store_true",
                     help="drive a mode drawn from the model's prior at each plan instead of "
                     "the most likely one (docs/loop.md, \"Sampled rollouts\")")
    sim.add_argument("--sample-seed", type=int, metavar="N", help="seed of --sample's draws "
                     "(default: --seed); the same seed gives the same rollout")
    sim.add_argument("--rule", action="append",
                     help="a named rule on a learned driver's output (repeatable): hold_at_red "
                     "holds a car slower than 1 m/s still at a red or yellow, no_reverse drops "
                     "the backward part of a step, decel_limit brakes at most 4.5 m/s^2 (SUMO's "
                     "passenger car), give_way holds a car short of a junction conflict where "
                     "a car with the right of way comes first, keep_clear shortens a step that "
                     "would put the car's footprint into another's; reported in the sidecar")
    sim.add_argument("--replan-steps", type=int, default=None, metavar="N",
                     help="a learned driver drives the first N steps (0.1 s each) of each plan "
                     "before it plans again (1-20; default: as its checkpoint's recipe "
                     "records, 5 for the recommended one, 1 for the paper's loop)")
    sim.add_argument("--routes", metavar="FILE", help="a SUMO route file (.rou.xml) on the "
                     "map's edges to run instead of the scale's demand (its vehicles, trips "
                     "and flows; --duration defaults to its last departure)")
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

    sw = sub.add_parser(
        "sweep", help="every combination of drivers, plans, seeds (and repetitions) on Dask",
        description="Run each rollout on a Dask cluster (default: a local one, one "
                    "single-threaded worker process per core), evaluate it, and write "
                    "OUT/NAME.parquet|csv (one row per rollout x cluster x metric), "
                    "OUT/NAME_rollouts.csv (status, error, wall time per rollout) and the rollout "
                    "folders OUT/rollouts/LABEL/PLAN/seedS-repR. Finished rollouts are kept "
                    "while their inputs (checkpoint and plan contents, driver settings, "
                    "scenario) are the same: rerun the same command to resume a killed sweep; "
                    "a changed input or a damaged rollout is run again.")
    sw.add_argument("--driver", action="append", required=True,
                    help="[LABEL=]DRIVER[:CHECKPOINT][@N][+RULE], repeatable: sumo, "
                    "constant-velocity, inttrajsim:PATH, earlier:PATH; LABEL tells checkpoints "
                    "of one model apart; @N: a learned driver drives N steps of each plan "
                    "(simulate --replan-steps); +RULE: a named driver rule (simulate --rule), "
                    "each once; a CHECKPOINT path may hold none of '=', '+' and '@'")
    sw.add_argument("--plan", action="append", help="signal plan name or file, repeatable, "
                    "each once (default paper)")
    sw.add_argument("--seeds", type=int, nargs="+", required=True,
                    help="demand seeds (each evaluation demand is seed + 1000)")
    sw.add_argument("--repetitions", type=int, default=1, help="rollouts per demand of each "
                    "driver (default 1): repetition r > 0 runs SUMO with a seed of its own, and "
                    "a sampling driver draws with one of its own")
    sw.add_argument("--sample", action="store_true", help="learned drivers sample their modes "
                    "(simulate --sample)")
    sw.add_argument("--scale", default="paper", help=f"one of {', '.join(SCALES)}")
    sw.add_argument("--duration", type=float, help="seconds of demand instead of the scale's")
    sw.add_argument("--workers", type=int, help="local worker processes (default: one per "
                    "core; 0: one rollout after another in this process)")
    sw.add_argument("--scheduler", help="address of a running Dask scheduler (e.g. "
                    "tcp://host:8786) instead of a local cluster (whose dashboard listens on "
                    "127.0.0.1 only); it must answer within 10 s")
    sw.add_argument("--out", required=True, help="output folder")
    sw.add_argument("--name", default="sweep", help="name of the table files (default sweep); "
                    "sweeps of other names into the same --out share its finished rollouts")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    sw.set_defaults(func=_sweep)

    rep = sub.add_parser(
        "reproduce", help="run the notebooks with papermill: every table and figure",
        description="Execute notebooks/01_data, (02_train per model,) 03_closed_loop per "
                    "driver and 04_paper; executed copies go to results/SCALE/notebooks/, "
                    "tables to results/SCALE/, figures to figures/ (paper scale).")
    rep.add_argument("--scale", default="paper", help=f"one of {', '.join(SCALES)}; ci always "
                     "runs from scratch")
    rep.add_argument("--seed", type=int, default=DEFAULT_SEED)
    rep.add_argument("--from-scratch", action="store_true", help="also generate the training "
                     "recording and train both models (paper: about 2 hours on 2 cores)")
    rep.add_argument("--sweep", action="store_true", help="also run the sweeps behind notebooks "
                     "05_sweep and 06_what_if (paper: about an hour on 2 cores; without it "
                     "they read the committed sweep tables)")
    rep.set_defaults(func=_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as exc:
        print(f"inttrajsim: error: {exc}", file=sys.stderr)
        return 2
    except SimulationCrashed as exc:
        print(f"inttrajsim: error: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
