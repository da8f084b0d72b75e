"""Training recipes and driver rules compared in the loop: the ablation table of the realism work.

    python benchmarks/recipes.py --seeds 7 [--plan paper] [--workers 2] [--variants ...]
        [--out results/paper/recipes/validation.csv]

Each variant (a checkpoint of a recipe, with or without named driver rules) takes the driving
exam and drives the paper-scale evaluation demand of every seed (seed + 1000) in the loop, each
rollout through :func:`inttrajsim.pipeline.run_rollout`; SUMO's ground truth of the same demand
is the reference. Choose a recipe on validation seeds (the default 7), then report the
evaluation seeds (42 43 44: the README's tables use 42). Prints and writes one row per variant
and seed: exam passes, how the vehicles left (``inttrajsim.outcomes``), the paper's metrics as
shares of vehicles, mean travel time per movement against SUMO's, and the Jensen-Shannon
divergence of the speed and acceleration distributions to SUMO's.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import pandas as pd  # noqa: E402

from inttrajsim.drivers import make_driver  # noqa: E402
from inttrajsim.evaluation import evaluate  # noqa: E402
from inttrajsim.exam import run_exam  # noqa: E402
from inttrajsim.fileio import atomic_write_text  # noqa: E402
from inttrajsim.intersection_map import IntersectionMap  # noqa: E402
from inttrajsim.macro import compare_distributions  # noqa: E402
from inttrajsim.metrics import METRIC_COLUMNS  # noqa: E402
from inttrajsim.pipeline import run_rollout  # noqa: E402
from inttrajsim.recording import read_recording  # noqa: E402

#: label: (driver, checkpoint, rules, replan steps). "as specified" is the committed recipe;
#: "stop-and-go"
#: adds the --random-stops recording to its training data; "recovery" also trains in the
#: route frame with history perturbation (--frame route --perturb 0.3; README, "Realism");
#: "stop-and-go + route frame" is the recovery recipe without the perturbation (an ablation,
#: trained 4 epochs only).
VARIANTS = {
    "inttrajsim as specified": ("inttrajsim", "results/paper/checkpoints/inttrajsim/best.pt", (), 1),
    "inttrajsim as specified + no_reverse": (
        "inttrajsim", "results/paper/checkpoints/inttrajsim/best.pt", ("no_reverse",), 1),
    "inttrajsim stop-and-go": (
        "inttrajsim", "results/paper/checkpoints_stopgo/inttrajsim/best.pt", (), 1),
    "inttrajsim stop-and-go + no_reverse": (
        "inttrajsim", "results/paper/checkpoints_stopgo/inttrajsim/best.pt", ("no_reverse",), 1),
    "earlier as specified": ("earlier", "results/paper/checkpoints/earlier/best.pt", (), 1),
    "earlier stop-and-go": ("earlier", "results/paper/checkpoints_stopgo/earlier/best.pt", (), 1),
    "inttrajsim recovery": (
        "inttrajsim", "results/paper/checkpoints_recovery/inttrajsim/best.pt", (), 1),
    "inttrajsim recovery + no_reverse": (
        "inttrajsim", "results/paper/checkpoints_recovery/inttrajsim/best.pt", ("no_reverse",), 1),
    "earlier recovery": ("earlier", "results/paper/checkpoints_recovery/earlier/best.pt", (), 1),
    "inttrajsim stop-and-go + route frame (4 epochs)": (
        "inttrajsim", "results/paper/checkpoints_route_only/inttrajsim/best.pt", (), 1),
}
#: The same checkpoints driving plans of 0.5 s and 1 s (``--replan-steps 5 / 10``) instead of
#: one step of each plan (README, "Executing a plan").
_PLANNED = ("inttrajsim as specified", "earlier as specified", "inttrajsim recovery",
            "earlier recovery", "inttrajsim stop-and-go + route frame (4 epochs)")
VARIANTS.update({f"{label} + {n / 10:g} s plans": (*VARIANTS[label][:3], n)
                 for label in _PLANNED for n in (5, 10)})
VARIANTS.update({f"inttrajsim recovery + {n / 10:g} s plans": (
    *VARIANTS["inttrajsim recovery"][:3], n) for n in (3, 20)})
VARIANTS.update({f"inttrajsim recovery + {n / 10:g} s plans + no_reverse": (
    *VARIANTS["inttrajsim recovery + no_reverse"][:3], n) for n in (5, 10)})
#: The recovery recipe trained without the exemplars whose future is a forced stop
#: (--drop-forced-stops), and with a 1 mm floor on each step's standard deviation
#: (--sigma-floor 0.001), each driving first steps and 0.5 s plans.
for _label, _folder in (("inttrajsim recovery, forced stops dropped", "stops_dropped"),
                        ("inttrajsim recovery, forced stops dropped, 1 mm floor",
                         "stops_dropped_floor")):
    for _n in (1, 5):
        VARIANTS[_label + (f" + {_n / 10:g} s plans" if _n > 1 else "")] = (
            "inttrajsim", f"results/paper/checkpoints_{_folder}/inttrajsim/best.pt", (), _n)
#: The earlier model with the same recipe (8 epochs), and IntTrajSim's with named rules on its
#: 0.5 s plans (``no_reverse``; ``decel_limit``: braking at most SUMO's 4.5 m/s^2; both),
#: reported beside the model without them.
VARIANTS.update({f"earlier recovery, forced stops dropped{suffix}": (
    "earlier", "results/paper/checkpoints_stops_dropped/earlier/best.pt", (), n)
    for n, suffix in ((1, ""), (5, " + 0.5 s plans"))})
for _rules in (("no_reverse",), ("decel_limit",), ("decel_limit", "no_reverse")):
    VARIANTS[f"inttrajsim recovery, forced stops dropped + 0.5 s plans + {' + '.join(_rules)}"] = (
        "inttrajsim", "results/paper/checkpoints_stops_dropped/inttrajsim/best.pt", _rules, 5)
#: The forced-stops-dropped checkpoints fine-tuned 2 more epochs (train --fine-tune ...
#: --epochs 2): with the kinematic penalty (--feasibility-weight 1: backward travel and braking
#: beyond 4.5 m/s^2; both models), its backward term alone (--braking-weight 0), and without
#: it (--feasibility-weight 0: the control for the two extra epochs).
for _model in ("inttrajsim", "earlier"):
    VARIANTS[f"{_model} recovery, forced stops dropped, kinematic penalty + 0.5 s plans"] = (
        _model, f"results/paper/checkpoints_feasible/{_model}/best.pt", (), 5)
for _model, _name, _folder in (("inttrajsim", "backward penalty", "backward_penalty"),
                               ("earlier", "backward penalty", "backward_penalty"),
                               ("inttrajsim", "2 more epochs", "finetuned"),
                               # the backward term and a braking term 10 times heavier
                               # (--feasibility-weight 1 --braking-weight 10)
                               ("inttrajsim", "backward + 10x braking penalty",
                                "braking_penalty"),
                               ("earlier", "backward + 10x braking penalty",
                                "braking_penalty"),
                               # ... counting braking beyond 4.0 or 4.25 m/s^2 instead of
                               # SUMO's 4.5 (--braking-limit)
                               ("inttrajsim", "backward + 10x braking penalty beyond 4.0 m/s^2",
                                "braking_penalty_4.0"),
                               ("inttrajsim", "backward + 10x braking penalty beyond 4.25 m/s^2",
                                "braking_penalty_4.25"),
                               # ... or beyond 4.5 m/s^2, 30 or 100 times heavier
                               ("inttrajsim", "backward + 30x braking penalty",
                                "braking_penalty_x30"),
                               ("inttrajsim", "backward + 100x braking penalty",
                                "braking_penalty_x100"),
                               ("earlier", "backward + 30x braking penalty",
                                "braking_penalty_x30")):
    VARIANTS[f"{_model} recovery, forced stops dropped, {_name} + 0.5 s plans"] = (
        _model, f"results/paper/checkpoints_{_folder}/{_model}/best.pt", (), 5)
#: The 30x recipe with the foe branch (the two nearest vehicles on crossing or merging links:
#: the oncoming traffic a permissive left yields to): the forced-stops-dropped checkpoints
#: fine-tuned 2 epochs with the penalty as for 30x, the branch added (train --fine-tune
#: .../checkpoints_stops_dropped/MODEL/best.pt --foes --epochs 2 --feasibility-weight 1
#: --braking-weight 30 --threads 2); and the 30x checkpoint given the branch and fine-tuned 2
#: more epochs the same way (4 epochs of the penalty in all).
for _model in ("inttrajsim", "earlier"):
    VARIANTS[f"{_model} recovery, forced stops dropped, 30x braking penalty, foes "
             f"+ 0.5 s plans"] = (_model, f"results/paper/checkpoints_foes_x30/{_model}/best.pt",
                                  (), 5)
#: The control: the 30x fine-tuning run again exactly as the foe run (2 torch threads), no foes.
VARIANTS["inttrajsim recovery, forced stops dropped, 30x braking penalty, 2 threads + 0.5 s "
         "plans"] = ("inttrajsim", "results/paper/checkpoints_x30_threads2/inttrajsim/best.pt",
                     (), 5)
#: ... and with another seed (batches, perturbations, latent noise) at 1 and at 2 threads.
for _threads, _suffix in ((1, ""), (2, "_threads2")):
    VARIANTS[f"inttrajsim recovery, forced stops dropped, 30x braking penalty, seed 1"
             f"{', 2 threads' if _threads == 2 else ''} + 0.5 s plans"] = (
        "inttrajsim", f"results/paper/checkpoints_x30_seed1{_suffix}/inttrajsim/best.pt", (), 5)
VARIANTS["inttrajsim recovery, forced stops dropped, 30x braking penalty then foes and 2 more "
         "epochs + 0.5 s plans"] = (
    "inttrajsim", "results/paper/checkpoints_x30_then_foes/inttrajsim/best.pt", (), 5)
#: The 30x recipe with the stop-line term of the penalty as heavy (--stop-line-weight 30: the
#: trained mode must end its 2 s able to stop by a line that red or yellow holds and the logged
#: future stops before), IntTrajSim with seeds 0-2, the earlier model with seed 0; 2 threads.
for _model, _seed in (("inttrajsim", 0), ("inttrajsim", 1), ("inttrajsim", 2), ("earlier", 0)):
    VARIANTS[f"{_model} recovery, forced stops dropped, 30x braking + 30x stop-line penalty"
             f"{f', seed {_seed}' if _seed else ''} + 0.5 s plans"] = (
        _model, f"results/paper/checkpoints_stopline_x30{f'_seed{_seed}' if _seed else ''}/"
                f"{_model}/best.pt", (), 5)
#: ... and with the foe branch too (--foes), IntTrajSim, seed 0.
VARIANTS["inttrajsim recovery, forced stops dropped, 30x braking + 30x stop-line penalty, foes "
         "+ 0.5 s plans"] = (
    "inttrajsim", "results/paper/checkpoints_stopline_foes/inttrajsim/best.pt", (), 5)
#: The stop-line recipe with foes and the yield term as heavy (--yield-weight 30: at a permissive
#: green the trained mode must end able to stop where the logged future rests), IntTrajSim,
#: seed 0; then with the exemplars at a permissive green that show a foe drawn 10 times as often
#: (--permissive-foe-repeats 10; best epoch 1 of 2), that run resumed to 4 epochs, and a
#: 4-epoch run with the yield term wherever the logged future rests (--yield-everywhere), that
#: one for the earlier model too and for IntTrajSim again with seeds 1 and 2.
for _model, _label, _folder in (
        ("inttrajsim", "", "checkpoints_yield_foes"),
        ("inttrajsim", ", permissive foes x10", "checkpoints_yield_x10"),
        ("inttrajsim", ", permissive foes x10, 4 epochs", "checkpoints_yield_x10_4epochs"),
        *((_m, ", permissive foes x10, 4 epochs, everywhere", "checkpoints_rest")
          for _m in ("inttrajsim", "earlier")),
        ("inttrajsim", ", permissive foes x10, 4 epochs, everywhere, seed 1",
         "checkpoints_rest_seed1"),
        ("inttrajsim", ", permissive foes x10, 4 epochs, everywhere, seed 2",
         "checkpoints_rest_seed2")):
    VARIANTS[f"{_model} recovery, forced stops dropped, 30x braking + 30x stop-line + 30x "
             f"yield penalty, foes{_label} + 0.5 s plans"] = (
        _model, f"results/paper/{_folder}/{_model}/best.pt", (), 5)
#: The rest recipe (yield term everywhere) with the leader term as heavy (--leader-weight 30:
#: the trained mode must end able to stop SUMO's 2.5 m behind where the vehicle ahead could
#: stop), IntTrajSim seed 1 ("leader"); then with the exemplars behind a braking leader drawn 10
#: times as often too (--braking-leader-repeats 10; "follow"), IntTrajSim with seeds 0 and 1.
_LEADER_RECIPE = ("recovery, forced stops dropped, 30x braking + 30x stop-line + 30x yield + "
                  "30x leader penalty, foes, permissive foes x10")
VARIANTS[f"inttrajsim {_LEADER_RECIPE}, 4 epochs, everywhere, seed 1 + 0.5 s plans"] = (
    "inttrajsim", "results/paper/checkpoints_leader_seed1/inttrajsim/best.pt", (), 5)
for _seed in (0, 1):
    VARIANTS[f"inttrajsim {_LEADER_RECIPE}, braking leaders x10, 4 epochs, everywhere"
             f"{f', seed {_seed}' if _seed else ''} + 0.5 s plans"] = (
        "inttrajsim", f"results/paper/checkpoints_follow{f'_seed{_seed}' if _seed else ''}/"
                      f"inttrajsim/best.pt", (), 5)
#: The same recipe with the creep perturbation down to 1 mm/s (--creep-min-speed 0.001),
#: stopped after 4 of 8 epochs for the session's time: an ablation trained shorter.
_CREEP = "inttrajsim recovery, forced stops dropped, creep from 1 mm/s (4 epochs) + 0.5 s plans"
VARIANTS[_CREEP] = ("inttrajsim", "results/paper/checkpoints_creep/inttrajsim/best.pt", (), 5)
SHARES = METRIC_COLUMNS


def rollout_dir(root: Path, label: str, seed: int, plan: str) -> Path:
    """One folder per variant and demand (a "/" of a label, as in "m/s", becomes "-")."""
    name = label.replace(' ', '_').replace('+', 'with').replace('/', '-')
    return root / f"{name}-seed{seed}-{plan}"


def summarise(recording, truth, imap) -> dict:
    result = evaluate(recording, imap)
    total = result.table.set_index("Trajectory Cluster").loc["Total"]
    outcome = result.outcomes.iloc[0]
    n = int(outcome["vehicles"])
    row = {"vehicles": n, "exit lane %": round(100 * outcome["exit_lane"] / n, 1),
           "back across entry": int(outcome["back_across_entry"]),
           "other boundary": int(outcome["other_boundary"]), "off map": int(outcome["off_map"]),
           "backward > 5 m": int(outcome["backward > 5 m"]),
           **{f"{c} %": round(100 * total[c] / n, 1) for c in SHARES},
           "TTC events": int(total["TTC Events"])}
    mean_tt = result.vehicles.groupby(["approach", "maneuver"])["travel_time_s"].mean()
    ratio = (mean_tt / truth["travel"]).dropna()
    row["worst travel time vs SUMO %"] = round(100 * float((ratio - 1).abs().max()), 1)
    js = compare_distributions(truth["distributions"], result.distributions)
    js = js[js["group"] == "all"].set_index("quantity")["js_bits"]
    row["JS speed (bits)"] = round(float(js.get("speed_mps", float("nan"))), 3)
    row["JS accel (bits)"] = round(float(js.get("accel_mps2", float("nan"))), 3)
    # Rows measured before the bins were centred on 0 (macro.ACCEL_BINS) leave this empty.
    row["JS accel bins"] = "centred on 0"
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[7])
    parser.add_argument("--plan", default="paper")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rollouts", default="data/paper/recipes")
    parser.add_argument("--out", default="results/paper/recipes/validation.csv")
    args = parser.parse_args()
    unknown = sorted(set(args.variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown}: use {list(VARIANTS)}")
    missing = sorted({VARIANTS[label][1] for label in args.variants
                      if not Path(VARIANTS[label][1]).exists()})
    if missing:
        parser.error(f"checkpoints not found: {missing}: train them (docs/recipes.md) or pass "
                     f"--variants without them")
    root, imap = Path(args.rollouts), IntersectionMap()
    jobs = [("sumo", None, (), 1, "SUMO", seed) for seed in args.seeds]
    jobs += [(*VARIANTS[label], label, seed) for label in args.variants for seed in args.seeds]

    def roll(job):
        driver, checkpoint, rules, replan, label, seed = job
        folder = rollout_dir(root, label, seed, args.plan)
        run_rollout(folder, driver, checkpoint, "paper", seed, plan=args.plan, progress=False,
                    rules=rules, replan_steps=replan)
        return folder

    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        folders = list(pool.map(roll, jobs))
    truths, rows = {}, []
    for (driver, checkpoint, rules, replan, label, seed), folder in zip(jobs, folders):
        recording = read_recording(folder)
        if driver == "sumo":
            result = evaluate(recording, imap)
            truths[seed] = {"distributions": result.distributions,
                            "travel": result.vehicles.groupby(["approach", "maneuver"])
                            ["travel_time_s"].mean()}
            continue
        exam = run_exam(make_driver(driver, checkpoint, imap=imap, rules=rules,
                                    replan_steps=replan), imap)
        rows.append({"variant": label, "seed": seed, "plan": args.plan,
                     "exam passed": f"{int(exam['passed'].sum())}/{len(exam)}",
                     **summarise(recording, truths[seed], imap)})
    table = pd.DataFrame.from_records(rows)
    out = Path(args.out)
    if out.exists():  # the other variants' and seeds' rows stay; these are replaced
        earlier = pd.read_csv(out)
        again = earlier.set_index(["variant", "seed", "plan"]).index.isin(
            table.set_index(["variant", "seed", "plan"]).index)
        order = {label: k for k, label in enumerate(VARIANTS)}
        table = pd.concat([earlier[~again], table], ignore_index=True).sort_values(
            ["seed", "variant"], key=lambda c: c.map(order) if c.name == "variant" else c,
            kind="stable")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, table.to_csv(index=False))
    with pd.option_context("display.width", 250, "display.max_columns", 40):
        print(table.to_string(index=False))


if __name__ == "__main__":
    main()
