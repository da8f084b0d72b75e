"""How SUMO's permissive lefts yield, and how closely checkpoints' most likely modes do, open loop.

    python benchmarks/yielding.py [--data data/paper/train] [CHECKPOINT.pt ...]

From the exemplars of a recording (the feature cache of `inttrajsim train`), those whose link
shows a permissive green (`g`: the WB left in the paper plan), grouped by where the actor is
(before its stop line 5-25 m at 4-9 m/s, or 0-12 m past it at 3-8 m/s) and how far away the
nearest foe that approaches it is: the share of SUMO's logged futures that come to rest (below
1 m/s) within the 2 s. Then, for each checkpoint, on the same exemplars past the line with a foe
approaching 20-50 m away, the share of exemplars whose most likely mode ends below 1 m/s, and,
on every exemplar at `g` whose logged future brakes from above 2 m/s to rest, how far beyond the
logged rest the most likely mode ends (median, m). The exemplars are the recording's, training
period included: the figures compare recipes, they do not measure generalisation.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from inttrajsim.checkpoint import load_checkpoint
from inttrajsim.constants import STEP_LENGTH
from inttrajsim.dataset import load_exemplars
from inttrajsim.features import PERMISSIVE_CLASS
from inttrajsim.models import REST_SPEED
from inttrajsim.open_loop import exemplar_tensors, gather

#: A future whose slowest step is below this speed (m/s) has come (nearly) to rest.
HALT_SPEED = 1.0
#: Distance bins (m) of the nearest approaching foe; inf: none approaches.
FOE_BINS = ((0.0, 20.0), (20.0, 35.0), (35.0, 50.0), (np.inf, np.inf))


def _approaching_foe_distance(foes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Distance (m) of the nearest foe whose relative position shrinks, inf where none."""
    now = foes[:, :, -1]
    distance = np.hypot(now[..., 0], now[..., 1])
    closing = (now[..., 0] * now[..., 2] + now[..., 1] * now[..., 3]) < 0
    return np.where(mask & closing, distance, np.inf).min(axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default="data/paper/train")
    parser.add_argument("checkpoints", nargs="*")
    args = parser.parse_args()
    if not (Path(args.data) / "recording.json").exists():
        parser.error(f"no recording in {args.data}: pass --data a folder `inttrajsim generate` "
                     f"wrote (data/paper/train)")
    missing = [path for path in args.checkpoints if not Path(path).is_file()]
    if missing:
        parser.error(f"no checkpoint {missing[0]}: pass the best.pt of a training run")
    torch.set_num_threads(2)
    arrays = load_exemplars(args.data, progress=False).arrays
    rows = np.flatnonzero(arrays["signal"][:, 4 + PERMISSIVE_CLASS] > 0)
    signal, future = arrays["signal"][rows], arrays["future"][rows]
    velocity = arrays["history"][rows, -1, 2:4]
    speed = np.hypot(*velocity.T)
    heading = velocity / np.maximum(speed, 1e-6)[:, None]
    line_ahead = (((signal[:, :2] + signal[:, 2:4]) / 2) * heading).sum(axis=1)
    foe = _approaching_foe_distance(arrays["foes"][rows], arrays["foe_mask"][rows])
    step_speed = np.hypot(*np.diff(future, axis=1).transpose(2, 0, 1)) / STEP_LENGTH
    rests = step_speed.min(axis=1) < HALT_SPEED
    places = {"before the line 5-25 m, 4-9 m/s": (speed > 4) & (speed < 9) & (line_ahead > 5)
              & (line_ahead < 25),
              "past the line 0-12 m, 3-8 m/s": (speed > 3) & (speed < 8) & (line_ahead < 0)
              & (line_ahead > -12)}
    print(f"{args.data}: {len(rows)} exemplars at a permissive green")
    for place, where in places.items():
        for low, high in FOE_BINS:
            chosen = where & (~np.isfinite(foe) if low == np.inf else (foe >= low) & (foe < high))
            label = "no foe approaching" if low == np.inf else f"foe approaching {low:g}-{high:g} m"
            print(f"  SUMO, {place}, {label}: {int(chosen.sum())} exemplars, "
                  f"{100 * rests[chosen].mean():.1f} % come to rest within 2 s")
    yielding = rows[places["past the line 0-12 m, 3-8 m/s"] & (foe >= 20) & (foe < 50)]
    brakes_to_rest = (speed > 2) & (step_speed[:, -1] < REST_SPEED)
    braking = rows[brakes_to_rest]
    tensors = exemplar_tensors(arrays)
    for path in args.checkpoints:
        model, _ = load_checkpoint(path)
        model.eval()
        with torch.no_grad():
            plan_yielding = model.most_likely(gather(tensors, yielding, torch.device("cpu")))
            plan_braking = model.most_likely(gather(tensors, braking, torch.device("cpu")))
        end_speed = torch.linalg.vector_norm(plan_yielding[:, -1] - plan_yielding[:, -2],
                                             dim=-1).numpy() / STEP_LENGTH
        beyond = ((plan_braking[:, -1].numpy() - future[brakes_to_rest, -1])
                  * heading[brakes_to_rest]).sum(1)
        print(f"{path}: past the line with a foe approaching 20-50 m ({len(yielding)}): most "
              f"likely mode ends at rest in {100 * (end_speed < HALT_SPEED).mean():.0f} %; "
              f"braking to rest at g ({len(braking)}): ends {np.median(beyond):.2f} m beyond "
              f"the logged rest (median)")


if __name__ == "__main__":
    main()
