"""Why a learned driver's vehicles stall until the loop's lifetime cap removes them.

    python benchmarks/stalls.py [--seeds 101 104 105] [--duration 600] [--plan paper]
        [--checkpoint CKPT] [--data data/paper/train [--movements 'WB L'] [--model-too]]

For each demand (paper scale, seed + 1000; the default seeds are those of benchmarks/sweep.py,
which no table uses): one rollout of the recommended driver (or ``--checkpoint``, driven as its
recipe records), and for each vehicle it lost to the lifetime cap (:data:`inttrajsim.closed_loop.
LIFETIME_CAP_S`): where it stood, the signals it saw, what the study area held while its link
showed green, and what the model predicts there: the features of the vehicle's own exemplars of
the rollout (the one feature builder, :func:`inttrajsim.dataset.recording_exemplars`) at those
green steps, the probabilities of the modes that stay (under 0.5 m in 2 s) and of the mode the
most likely one is. With ``--data``, what SUMO's drivers did in that training recording in the
stalled vehicles' situation: of the exemplars of their movements that stand (under 0.1 m/s over
the last second) with no leader at a permissive green, the share whose logged future starts
(0.5 m or more in 2 s), with a foe shown, with none but a car of the approaching stream
(:mod:`inttrajsim.features`, out to 200 m), and with neither.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from inttrajsim.closed_loop import simulate
from inttrajsim.constants import STEP_LENGTH
from inttrajsim.dataset import load_exemplars, recording_exemplars
from inttrajsim.drivers import make_driver
from inttrajsim.features import PERMISSIVE_CLASS, SIGNAL_CLASSES
from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.open_loop import exemplar_tensors, gather
from inttrajsim.scales import eval_seed
from inttrajsim.scenario import Scenario, generate_demand, load_plan

#: A mode whose 2 s end this close (m) to the current position stays.
STAYS_M = 0.5
#: A history slower than this (m/s) over its last second stands.
STANDING_MPS = 0.1


def start_probability(model: torch.nn.Module, arrays: dict, rows: np.ndarray) -> np.ndarray:
    """The model's probability, per exemplar ``rows``, of the modes that start (their 2 s end
    at least :data:`STAYS_M` from now)."""
    tensors, out = exemplar_tensors(arrays), []
    for lo in range(0, len(rows), 4096):
        with torch.no_grad():
            mixture = model.mixture(gather(tensors, rows[lo:lo + 4096], torch.device("cpu")))
        starts = torch.linalg.vector_norm(mixture.world_mean[:, :, -1], dim=-1) >= STAYS_M
        out.append((mixture.log_pi.exp() * starts).sum(-1).numpy())
    return np.concatenate(out) if out else np.zeros(0)


def what_sumo_did(data: str, movements: set[int], imap: IntersectionMap,
                  model: torch.nn.Module | None = None) -> None:
    """The ``--data`` summary (module docstring) for each of ``movements``; with ``model``, its
    mean probability of starting beside each share."""
    arrays = load_exemplars(data).arrays
    speed = np.linalg.norm(arrays["history"][:, -10:, 2:4], axis=-1).max(-1)
    waiting = ((arrays["signal"][:, 4 + PERMISSIVE_CLASS] > 0) & (speed < STANDING_MPS)
               & ~arrays["neighbour_mask"].any(1))
    starts = np.linalg.norm(arrays["future"][:, -1], axis=-1) >= STAYS_M
    foe = arrays["foe_mask"].any(1)
    stream = arrays["approach_mask"].any(1)  # an approaching car, out to 200 m
    for code in sorted(movements):
        chosen = waiting & (arrays["movement"] == code)
        parts = []
        for label, shown in (("a foe shown", foe), ("no foe, an approaching car", ~foe & stream),
                             ("neither", ~foe & ~stream)):
            rows = np.flatnonzero(chosen & shown)
            if len(rows):
                said = (f" (the model: {start_probability(model, arrays, rows).mean():.0%})"
                        if model is not None else "")
                parts.append(f"{label} {len(rows)}, of which {starts[rows].mean():.0%} start "
                             f"within 2 s{said}")
        print(f"{data}, {' '.join(imap.movement_keys[code])}: {int(chosen.sum())} exemplars "
              f"stand with no leader at a permissive green; " + "; ".join(parts))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="*", default=[101, 104, 105])
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--plan", default="paper")
    parser.add_argument("--checkpoint", help="default: the recommended recipe's")
    parser.add_argument("--data", help="a training recording: what SUMO's drivers did there")
    parser.add_argument("--movements", nargs="*", default=[], help="movements ('WB L') to "
                        "summarise in --data besides the stalled ones")
    parser.add_argument("--model-too", action="store_true", help="with --data, the model's "
                        "probability of starting in the same exemplars")
    args = parser.parse_args()
    torch.set_num_threads(1)
    imap = IntersectionMap()
    plan = load_plan(args.plan, n_links=imap.n_links)
    green = [SIGNAL_CLASSES.index(c) for c in SIGNAL_CLASSES if c in "gG"]
    stalled: set[int] = set()
    for seed in args.seeds:
        scenario = Scenario(plan, eval_seed(seed), args.duration)
        generate_demand(scenario.seed, scenario.duration)
        driver = make_driver("inttrajsim", args.checkpoint, imap=imap)
        rollout = simulate(scenario, driver, imap, progress=False)
        capped = rollout.meta["vehicles"]["removed"].get("lifetime_cap", [])
        print(f"demand {scenario.seed}, plan {args.plan}: "
              f"{rollout.meta['vehicles']['driven_by_driver']} vehicles driven, "
              f"{len(capped)} lost to the lifetime cap")
        if not capped:
            continue
        ex = recording_exemplars(rollout, imap)
        tensors, model = exemplar_tensors(ex.arrays), driver.model.eval()
        names = ex.meta["vehicle_ids"]
        frame = rollout.frame
        for vid in capped:
            own = frame[frame["vehicle_id"] == vid].sort_values("step")
            stalled.add(imap.movement_keys.index((own["approach"].iloc[0],
                                                  own["maneuver"].iloc[0])))
            rows = np.flatnonzero((np.asarray(names)[ex.arrays["vehicle"]] == vid)
                                  & np.isin(ex.arrays["signal"][:, 4:].argmax(1), green)
                                  & (ex.arrays["signal"][:, 4:].max(1) > 0))
            others = frame[frame["step"].isin(own["step"][own["signal"].isin(["g", "G"])])
                           & (frame["vehicle_id"] != vid)]
            print(f"  {vid} ({own['approach'].iloc[0]} {own['maneuver'].iloc[0]}): "
                  f"{len(own) * STEP_LENGTH:.0f} s in the study area, lanes "
                  f"{' '.join(dict.fromkeys(own['lane_id']))}; stood from "
                  f"({own['x'].iloc[-1]:.1f}, {own['y'].iloc[-1]:.1f}) m, speed under "
                  f"{own['speed'].iloc[len(own) // 2:].max():.2f} m/s over its second half; "
                  f"signals seen {''.join(dict.fromkeys(own['signal']))}; green steps "
                  f"{int(own['signal'].isin(['g', 'G']).sum())}, at which the study area held "
                  f"{others['vehicle_id'].nunique()} other vehicles")
            if not len(rows):
                continue
            with torch.no_grad():
                mixture = model.mixture(gather(tensors, rows, torch.device("cpu")))
            p = mixture.log_pi.exp()
            stays = torch.linalg.vector_norm(mixture.world_mean[:, :, -1], dim=-1) < STAYS_M
            best = p.argmax(-1)
            print(f"    its {len(rows)} exemplars at green: p(a mode that stays) "
                  f"{float((p * stays).sum(-1).min()):.2f}-{float((p * stays).sum(-1).max()):.2f};"
                  f" the most likely mode stays at {int(stays[torch.arange(len(rows)), best].sum())}"
                  f" of them")
    if args.data and (stalled or args.movements):
        movements = stalled | {imap.movement_keys.index(tuple(m.split())) for m in args.movements}
        what_sumo_did(args.data, movements, imap, make_driver(
            "inttrajsim", args.checkpoint, imap=imap).model.eval() if args.model_too else None)


if __name__ == "__main__":
    main()
