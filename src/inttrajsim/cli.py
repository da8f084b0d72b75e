"""Command line: ``inttrajsim generate | train | evaluate-open-loop ...``.

Bad input ends with one line on stderr naming the problem and the fix, and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import InputError
from .scales import DEFAULT_SEED, SCALES, eval_seed, get_scale


def _generate(args: argparse.Namespace) -> int:
    from .groundtruth import record_ground_truth
    from .intersection_map import IntersectionMap
    from .recording import read_metadata, write_recording
    from .scenario import Scenario, load_plan

    scale = get_scale(args.scale)
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration {args.duration} is not positive: pass a number of "
                         f"simulated seconds > 0")
    if args.seed < 0:
        raise InputError(f"--seed {args.seed} is negative: pass a seed >= 0")
    imap = IntersectionMap()
    plan = load_plan(args.plan, n_links=imap.n_links)
    out = Path(args.out)
    if args.duration is not None:
        jobs = [(out, Scenario(plan, args.seed, args.duration))]
    else:
        jobs = [(out / "train", Scenario(plan, args.seed, scale.train_duration)),
                (out / "eval", Scenario(plan, eval_seed(args.seed), scale.eval_duration))]

    todo = []
    for folder, scenario in jobs:  # check every target before the first long run
        if (folder / "recording.json").exists() and not args.force:
            meta = read_metadata(folder)
            if meta.get("scenario") == scenario.to_json():
                print(f"{folder}: recording of this scenario already present, kept "
                      f"(--force regenerates it)")
                continue
            old = meta.get("scenario", {})
            raise InputError(
                f"{folder} already holds a recording of another scenario (seed "
                f"{old.get('seed')}, {old.get('duration_s')} s, plan "
                f"{old.get('plan', {}).get('name')}): pass --force to overwrite it or choose "
                f"another --out")
        todo.append((folder, scenario))
    for folder, scenario in todo:
        frame, meta = record_ground_truth(scenario, imap, progress=not args.quiet)
        path = write_recording(frame, {**meta, "scale": scale.name}, folder)
        v = meta["vehicles"]
        print(f"{path}: {len(frame)} rows, {v['recorded']} of {v['inserted']} vehicles, "
              f"seed {scenario.seed}, {scenario.duration:g} s, plan {scenario.plan.name}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from .train import default_config, resume_config, train

    if args.epochs is not None and args.epochs < 1:
        raise InputError(f"--epochs {args.epochs} is not positive: pass at least 1")
    if args.seed < 0:
        raise InputError(f"--seed {args.seed} is negative: pass a seed >= 0")
    get_scale(args.scale)
    data = Path(args.data) if args.data else Path("data") / args.scale / "train"
    if not (data / "recording.json").exists():
        raise InputError(f"no training recording in {data}: write one with `inttrajsim "
                         f"generate --scale {args.scale} --out data/{args.scale}` or pass --data")
    if args.resume:
        config = resume_config(args.resume, args.model, args.epochs)
    else:
        overrides = {}
        if args.exemplars_per_epoch is not None:
            if args.exemplars_per_epoch < 1:
                raise InputError(f"--exemplars-per-epoch {args.exemplars_per_epoch} is not "
                                 f"positive")
            overrides["exemplars_per_epoch"] = args.exemplars_per_epoch
        config = default_config(args.model, args.scale, seed=args.seed, epochs=args.epochs,
                                **overrides)
    last = train(config, data, args.out, device=args.device, resume=args.resume,
                 progress=not args.quiet)
    print(f"{args.out}: {config.model.model} trained for {last.get('epoch', 0)} epochs, "
          f"last validation NLL {last.get('val_nll', float('nan')):.2f}, best checkpoint "
          f"{Path(args.out) / 'best.pt'}")
    return 0


def _evaluate_open_loop(args: argparse.Namespace) -> int:
    from .evaluate import evaluate_open_loop

    if not (Path(args.data) / "recording.json").exists():
        raise InputError(f"no recording in {args.data}: pass a folder written by `inttrajsim "
                         f"generate` (e.g. data/paper/eval)")
    path = evaluate_open_loop(args.checkpoint, args.data, args.out, device=args.device,
                              progress=not args.quiet)
    print(path.read_text(), end="")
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

    tr = sub.add_parser(
        "train", help="train IntTrajSim or the earlier model on a training recording",
        description="Train one model; writes OUT/best.pt, OUT/last.pt, OUT/metrics.csv and "
                    "OUT/config.json. Features are built once per recording and cached.")
    tr.add_argument("--model", required=True, help="inttrajsim or earlier")
    tr.add_argument("--scale", default="paper", help=f"one of {', '.join(SCALES)}: sets the "
                    "epochs, batch size and exemplars per epoch (default paper)")
    tr.add_argument("--data", help="training recording folder (default data/SCALE/train)")
    tr.add_argument("--epochs", type=int, help="epochs (default: the scale's; with --resume, "
                    "the checkpoint's, or more to train longer)")
    tr.add_argument("--seed", type=int, default=0, help="weights, data order, latent noise")
    tr.add_argument("--exemplars-per-epoch", type=int, help="random training exemplars per "
                    "epoch (default: the scale's)")
    tr.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda")
    tr.add_argument("--resume", help="OUT/last.pt of an interrupted run: go on from there "
                    "with its configuration")
    tr.add_argument("--out", required=True, help="output folder")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)

    ev = sub.add_parser(
        "evaluate-open-loop", help="ADE/FDE, minADE_25/minFDE_25 and NLL on a recording",
        description="Predict every exemplar of the recording with each checkpoint and with "
                    "constant velocity; writes OUT/open_loop.csv.")
    ev.add_argument("--checkpoint", required=True, nargs="+", help="checkpoint(s) (best.pt)")
    ev.add_argument("--data", required=True, help="recording folder (e.g. data/paper/eval)")
    ev.add_argument("--out", required=True, help="output folder")
    ev.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=_evaluate_open_loop)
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
