"""Command line: ``inttrajsim generate | train | evaluate-open-loop | simulate | evaluate |
ssm-check | reproduce``.

Bad input ends with one line on stderr naming the problem and the fix, and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .constants import SUMO_DECEL
from .errors import InputError, SimulationCrashed
from .scales import DEFAULT_SEED, SCALES, get_scale


def _generate(args: argparse.Namespace) -> int:
    from .pipeline import generate_recordings

    generate_recordings(args.out, args.scale, args.seed, args.duration, args.plan,
                        force=args.force, progress=not args.quiet,
                        random_stops=args.random_stops)
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from .pipeline import run_rollout

    run_rollout(args.out, args.driver, args.checkpoint, args.scale, args.seed, args.duration,
                args.plan, args.sample, args.force, progress=not args.quiet,
                rules=tuple(args.rule or ()), replan_steps=args.replan_steps)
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
    from .pipeline import check_run_arguments
    from .models import FRAMES, ModelConfig
    from .perturbation import CREEP_SPEED
    from .checkpoint import default_config, fine_tune_config, resume_config
    from .train import train

    if args.epochs is not None and args.epochs < 1:
        raise InputError(f"--epochs {args.epochs} is not positive: pass at least 1")
    check_run_arguments(args.seed)
    get_scale(args.scale)
    data = [Path(d) for d in args.data] if args.data else [Path("data") / args.scale / "train"]
    for folder in data:
        if not (folder / "recording.json").exists():
            raise InputError(f"no training recording in {folder}: write one with `inttrajsim "
                             f"generate --scale {args.scale} --out data/{args.scale}` or pass "
                             f"--data")
    for flag, weight in (("--feasibility-weight", args.feasibility_weight),
                         ("--braking-weight", args.braking_weight),
                         ("--stop-line-weight", args.stop_line_weight),
                         ("--yield-weight", args.yield_weight),
                         ("--leader-weight", args.leader_weight)):
        if weight is not None and not 0.0 <= weight <= 100.0:
            raise InputError(f"{flag} {weight}: pass a weight from 0 (none, the paper's) to 100")
    for flag, repeats in (("--permissive-foe-repeats", args.permissive_foe_repeats),
                          ("--braking-leader-repeats", args.braking_leader_repeats)):
        if not 1 <= repeats <= 100:
            raise InputError(f"{flag} {repeats}: pass a count from 1 (each exemplar once, the "
                             f"paper's) to 100")
    if not 0.0 < args.braking_limit <= SUMO_DECEL:
        raise InputError(f"--braking-limit {args.braking_limit} m/s^2: pass a deceleration above "
                         f"0 and at most SUMO's {SUMO_DECEL}")
    penalised = any(w > 0 for w in (args.feasibility_weight, args.stop_line_weight,
                                    args.yield_weight, args.leader_weight))
    penalty_flags = "--feasibility-weight, --stop-line-weight, --yield-weight and --leader-weight"
    if penalised and not args.resume and not args.fine_tune and args.frame != "route":
        raise InputError(f"{penalty_flags} need the route frame: pass --frame route")
    if args.resume and args.fine_tune:
        raise InputError("--resume goes on with a run, --fine-tune starts one: pass one")
    if args.resume and args.foes:
        raise InputError("--foes with --resume: a resumed run keeps its architecture; pass "
                         "--foes to a new run or with --fine-tune")
    if args.resume:
        config = resume_config(args.resume, args.model, args.epochs)
    elif args.fine_tune:
        if args.epochs is None:
            raise InputError("--fine-tune needs --epochs: how many epochs to go on for")
        config = fine_tune_config(args.fine_tune, args.model, args.epochs, args.seed,
                                  args.feasibility_weight, args.braking_weight,
                                  args.braking_limit, add_foes=args.foes,
                                  stop_line_weight=args.stop_line_weight,
                                  yield_weight=args.yield_weight,
                                  permissive_foe_repeats=args.permissive_foe_repeats,
                                  yield_everywhere=args.yield_everywhere,
                                  leader_weight=args.leader_weight,
                                  braking_leader_repeats=args.braking_leader_repeats)
        if penalised and config.model.frame != "route":
            raise InputError(f"{penalty_flags} need the route frame, and {args.fine_tune} works "
                             f"in world axes")
    else:
        overrides = {}
        if args.exemplars_per_epoch is not None:
            if args.exemplars_per_epoch < 1:
                raise InputError(f"--exemplars-per-epoch {args.exemplars_per_epoch} is not "
                                 f"positive")
            overrides["exemplars_per_epoch"] = args.exemplars_per_epoch
        if not 0.0 <= args.perturb <= 1.0:
            raise InputError(f"--perturb {args.perturb} is not a share: pass a number from 0 "
                             f"to 1")
        if args.frame not in FRAMES:
            raise InputError(f"--frame {args.frame!r}: use one of {', '.join(FRAMES)}")
        if not 0.0 < args.sigma_floor < 20.0:
            raise InputError(f"--sigma-floor {args.sigma_floor} m: pass a standard deviation "
                             f"above 0 and below 20 m (the paper's: 0.01)")
        overrides["perturb_share"] = args.perturb
        overrides["drop_forced_stops"] = args.drop_forced_stops
        if args.creep_min_speed is not None:
            if not 0.0 < args.creep_min_speed < CREEP_SPEED:
                raise InputError(f"--creep-min-speed {args.creep_min_speed} m/s: pass a speed "
                                 f"above 0 and below the largest creep, {CREEP_SPEED} m/s")
            if args.perturb == 0.0:
                raise InputError("--creep-min-speed shapes the history perturbation: pass "
                                 "--perturb too (e.g. --perturb 0.3)")
        overrides["creep_min_speed"] = args.creep_min_speed
        overrides["feasibility_weight"] = args.feasibility_weight
        overrides["braking_weight"] = args.braking_weight
        overrides["braking_limit"] = args.braking_limit
        overrides["stop_line_weight"] = args.stop_line_weight
        overrides["yield_weight"] = args.yield_weight
        overrides["permissive_foe_repeats"] = args.permissive_foe_repeats
        overrides["yield_everywhere"] = args.yield_everywhere
        overrides["leader_weight"] = args.leader_weight
        overrides["braking_leader_repeats"] = args.braking_leader_repeats
        overrides["model_config"] = ModelConfig(model=args.model, frame=args.frame,
                                                sigma_floor_m=args.sigma_floor, foes=args.foes)
        config = default_config(args.model, args.scale, seed=args.seed, epochs=args.epochs,
                                **overrides)
    if config.yield_everywhere and config.yield_weight == 0:
        raise InputError("--yield-everywhere widens the yield term: pass --yield-weight too "
                         "(e.g. 30)")
    if config.permissive_foe_repeats > 1 and not config.model.foes:
        raise InputError("--permissive-foe-repeats repeats the exemplars that show foes to a "
                         "model that reads none: pass --foes too")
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
        "train", help="train IntTrajSim or the earlier model on a training recording",
        description="Train one model; writes OUT/best.pt, OUT/last.pt, OUT/metrics.csv and "
                    "OUT/config.json. Features are built once per recording and cached.")
    tr.add_argument("--model", required=True, help="inttrajsim or earlier")
    tr.add_argument("--scale", default="paper", help=f"one of {', '.join(SCALES)}: sets the "
                    "epochs, batch size and exemplars per epoch (default paper)")
    tr.add_argument("--data", action="append", help="training recording folder (default "
                    "data/SCALE/train); repeat it to train on several (e.g. a --random-stops "
                    "recording): the first one validates")
    tr.add_argument("--epochs", type=int, help="epochs (default: the scale's; with --resume, "
                    "the checkpoint's, or more to train longer)")
    tr.add_argument("--seed", type=int, default=0, help="weights, data order, latent noise")
    tr.add_argument("--exemplars-per-epoch", type=int, help="random training exemplars per "
                    "epoch (default: the scale's)")
    tr.add_argument("--frame", default="world", help="world (the paper's) or route: inputs "
                    "and target rotated into each vehicle's route direction")
    tr.add_argument("--perturb", type=float, default=0.0, help="share of each batch whose "
                    "history is perturbed (lateral drift or creep; default 0, the paper's)")
    tr.add_argument("--creep-min-speed", type=float, default=None, metavar="V",
                    help="creep perturbation speeds log-uniform from V m/s to 0.4 m/s "
                    "(default: uniform in +-0.4 m/s)")
    tr.add_argument("--drop-forced-stops", action="store_true", help="leave out the exemplars "
                    "whose future is a forced stop of a --random-stops recording")
    tr.add_argument("--sigma-floor", type=float, default=0.01, metavar="M", help="floor of "
                    "each predicted step's standard deviation in m (default 0.01, the paper's)")
    tr.add_argument("--feasibility-weight", type=float, default=0.0, metavar="W",
                    help="weight of the kinematic penalty on the trained mode (backward travel, "
                    "braking beyond 4.5 m/s^2; route frame; default 0, the paper's)")
    tr.add_argument("--braking-weight", type=float, default=None, metavar="W",
                    help="weight of the penalty's braking term alone (default: the "
                    "--feasibility-weight)")
    tr.add_argument("--braking-limit", type=float, default=SUMO_DECEL, metavar="M/S2",
                    help="deceleration beyond which the braking term counts (default SUMO's "
                    f"{SUMO_DECEL})")
    tr.add_argument("--stop-line-weight", type=float, default=0.0, metavar="W",
                    help="weight of the penalty on the trained mode ending its 2 s unable to "
                    "stop, at the braking limit, by a line that its link's red or yellow holds "
                    "and the logged future stops before (route frame; default 0, the paper's)")
    tr.add_argument("--yield-weight", type=float, default=0.0, metavar="W",
                    help="weight of the penalty on the trained mode ending its 2 s unable to "
                    "stop, at the braking limit, where the logged future comes to rest at a "
                    "permissive green (a left yielding; route frame; default 0, the paper's)")
    tr.add_argument("--yield-everywhere", action="store_true",
                    help="the yield term holds wherever the logged future comes to rest, at "
                    "any signal (behind a standing leader too), not only at a permissive green")
    tr.add_argument("--leader-weight", type=float, default=0.0, metavar="W",
                    help="weight of the penalty on the trained mode ending its 2 s unable to "
                    "stop, at the braking limit, SUMO's 2.5 m behind where the vehicle ahead in "
                    "its lane would stop (unless the logged future does not either; route "
                    "frame; default 0, the paper's)")
    tr.add_argument("--permissive-foe-repeats", type=int, default=1, metavar="K",
                    help="draw the exemplars at a permissive green that show a foe K times as "
                    "often as the others (1.1 %% of the paper recording's; needs --foes; "
                    "default 1, the paper's)")
    tr.add_argument("--braking-leader-repeats", type=int, default=1, metavar="K",
                    help="draw the exemplars whose vehicle follows a braking leader (within "
                    "25 m, braking harder than 1.5 m/s^2; 0.96 %% of the paper recording's) K "
                    "times as often as the others (default 1, the paper's)")
    tr.add_argument("--foes", action="store_true", help="the model also reads the two nearest "
                    "vehicles on crossing or merging links (the oncoming traffic of a "
                    "permissive left); with --fine-tune the branch is added to the checkpoint's "
                    "model, initialised to change nothing (default: not, the paper's)")
    tr.add_argument("--fine-tune", metavar="CHECKPOINT", help="start from the weights of "
                    "CHECKPOINT (its recipe, the learning rate where its decay left it) and "
                    "train --epochs more, e.g. with --feasibility-weight")
    tr.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda")
    tr.add_argument("--threads", type=int, help="torch CPU threads (default: torch's, or with "
                    "--resume the checkpoint's); results depend on it and it is recorded")
    tr.add_argument("--resume", help="OUT/last.pt of an interrupted run: go on from there "
                    "with its configuration")
    tr.add_argument("--out", required=True, help="output folder")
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
    sim.add_argument("--checkpoint", help="model checkpoint (drivers inttrajsim and earlier)")
    sim.add_argument("--sample", action="store_true",
                     help="sample the next position instead of the most likely mode's mean")
    sim.add_argument("--rule", action="append",
                     help="a named rule on a learned driver's output (repeatable): hold_at_red "
                     "holds a car slower than 1 m/s still at a red or yellow, no_reverse drops "
                     "the backward part of a step, decel_limit brakes at most 4.5 m/s^2 (SUMO's "
                     "passenger car); reported in the sidecar")
    sim.add_argument("--replan-steps", type=int, default=1, metavar="N",
                     help="a learned driver drives the first N steps (0.1 s each) of each plan "
                     "before it plans again (default 1: every step, the paper's loop; 1-20)")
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
                    "sampled learned driver (needs --sample; default 1)")
    sw.add_argument("--sample", action="store_true", help="learned drivers sample their steps")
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
