"""What SUMO's own permissive lefts wait for: the junction foes SUMO's drivers yield to.

    python benchmarks/yield_view.py [--seeds 7 8 9 10] [--duration 4000] [--plan paper]
        [--movement WB L]

For each demand (paper scale, seed + 1000; the default seeds are the validation demands, which
no table uses) one plain SUMO run, and at every step, for every vehicle of the movement that
stands (under 0.1 m/s) while its link shows a permissive green (``g``), either within 3 m of its
stop line or inside the junction (SUMO's turners also wait at an internal stop point past the
stop line): the junction foes SUMO itself lists for it (``vehicle.getJunctionFoes``, the vehicles
whose paths cross or merge with its own beyond the stop line, with whether it has to yield to
each), the straight-line distance from it to the nearest foe it has to yield to, the soonest
such foe's time to its conflict point (SUMO's distance to it over the foe's speed), and whether
it starts (0.5 m or more) within the next 2 s; and, wherever it waits (libsumo lists no
junction foes for a car already in the junction), the soonest car on the oncoming approach that
does not turn left: its distance to the stop line and its time to it at its speed. The learned
drivers see foes only within :data:`inttrajsim.features.ATTENTION_RADIUS` of the vehicle; this
says how often SUMO's wait at a permissive green is for a foe farther away than that, which the
features cannot show (docs/recipes.md, "Permissive lefts that never start"). The default run
takes about 17 s of one core.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import libsumo
import numpy as np

from inttrajsim.constants import STEP_LENGTH
from inttrajsim.features import ATTENTION_RADIUS
from inttrajsim.intersection_map import IntersectionMap
from inttrajsim.scales import eval_seed
from inttrajsim.scenario import TLS_ID, Scenario, generate_demand, load_plan
from inttrajsim.sumo_run import TRACKED_VARIABLES, SumoRun

#: A vehicle slower than this (m/s) stands.
STANDING_MPS = 0.1
#: A standing vehicle this close (m) to its stop line is first in line there.
AT_STOP_LINE_M = 3.0
#: How far past the stop line (m) SUMO is asked for junction foes: the whole junction.
FOE_LOOKAHEAD_M = 60.0
#: A vehicle that moves this far (m) within :data:`START_WITHIN_S` has started.
STARTS_M = 0.5
START_WITHIN_S = 2.0
#: Distance bins (m) of the nearest foe to yield to, and time bins (s) of the soonest one.
BINS_M = (ATTENTION_RADIUS, 100.0, 150.0, np.inf)
BINS_S = (3.0, 6.0, 9.0, 12.0, np.inf)
#: Below this speed (m/s) a foe's time to its conflict point is its distance over this speed.
MIN_FOE_SPEED = 0.1
#: The approach whose cars a left turner of each approach meets head on.
OPPOSITE = {"EB": "WB", "WB": "EB"}


def _waiting(vid: str, link_of: dict[str, int]) -> str | None:
    """Where ``vid`` stands while its link shows a permissive green: "stop line" (within
    :data:`AT_STOP_LINE_M` before it), "junction" (on an internal lane past it), or None.
    ``link_of``: each vehicle's signal link as last seen before its stop line (updated)."""
    signals = libsumo.vehicle.getNextTLS(vid)
    if signals:
        link_of[vid] = signals[0][1]
    if libsumo.vehicle.getSpeed(vid) >= STANDING_MPS:
        return None
    if signals:
        return "stop line" if signals[0][3] == "g" and signals[0][2] <= AT_STOP_LINE_M else None
    if vid in link_of and libsumo.vehicle.getLaneID(vid).startswith(":") and (
            libsumo.trafficlight.getRedYellowGreenState(TLS_ID)[link_of[vid]] == "g"):
        return "junction"
    return None


def _yield_foes(vid: str) -> tuple[float, float]:
    """Straight-line distance (m) to the nearest junction foe that ``vid`` has to yield to, and
    the soonest one's time (s) to its conflict point (inf, inf: none)."""
    x, y = libsumo.vehicle.getPosition(vid)
    # libsumo gives each foe as a tuple: (foe id, ego distance, foe distance, ego exit
    # distance, foe exit distance, ego lane, foe lane, ego has to yield, foe has to yield)
    foes = [foe for foe in libsumo.vehicle.getJunctionFoes(vid, FOE_LOOKAHEAD_M) if foe[7]]
    distance = min((np.hypot(*np.subtract(libsumo.vehicle.getPosition(foe[0]), (x, y)))
                    for foe in foes), default=np.inf)
    time = min((max(foe[2], 0.0) / max(libsumo.vehicle.getSpeed(foe[0]), MIN_FOE_SPEED)
                for foe in foes), default=np.inf)
    return distance, time


def _oncoming(lanes: list[tuple[str, float]], run: SumoRun) -> tuple[float, float]:
    """The soonest car on the oncoming approach's ``lanes`` (id, length) that does not turn
    left (its movement as ``run`` has it): its distance (m) to the stop line and time (s) to it
    at its present speed (inf, inf: none)."""
    best = (np.inf, np.inf)
    for lane, length in lanes:
        for vid in libsumo.lane.getLastStepVehicleIDs(lane):
            if run.movements[run.vehicle_index[vid]][1] == "L":
                continue
            distance = length - libsumo.vehicle.getLanePosition(vid)
            time = distance / max(libsumo.vehicle.getSpeed(vid), MIN_FOE_SPEED)
            best = min(best, (time, distance))
    return best[1], best[0]


def one_demand(scenario: Scenario, imap: IntersectionMap, movement: tuple[str, str]
               ) -> list[tuple]:
    """(where it waits, nearest foe to yield to, soonest one's time to its conflict, started
    within 2 s, soonest oncoming car's distance and time to the stop line) for every waiting
    step of the movement's vehicles in one SUMO run of ``scenario``."""
    run = SumoRun(scenario, imap, TRACKED_VARIABLES, progress=False, label="yield view")
    ahead = int(round(START_WITHIN_S / STEP_LENGTH))
    waiting: dict[str, list[tuple[int, tuple[float, float], str, tuple[float, ...]]]] = (
        defaultdict(list))
    link_of: dict[str, int] = {}
    opposite = OPPOSITE.get(movement[0])
    lanes = [(lane.id, lane.centre_line.length) for lane in imap.lanes.values()
             if opposite and lane.edge_id == f"{opposite}_in"]
    travelled: dict[str, dict[int, tuple[float, float]]] = defaultdict(dict)
    for step, results in run.steps():
        for vid in results:
            if run.movements[run.vehicle_index[vid]] != movement:
                continue
            xy = results[vid][libsumo.constants.VAR_POSITION]
            travelled[vid][step] = xy
            where = _waiting(vid, link_of)
            if where:
                waiting[vid].append((step, xy, where, (*_yield_foes(vid),
                                                       *_oncoming(lanes, run))))
    cases = []
    for vid, steps in waiting.items():
        for step, xy, where, (nearest, soonest, far, far_time) in steps:
            later = travelled[vid].get(step + ahead)
            if later is None:  # left the network within 2 s: it went
                started = True
            else:
                started = bool(np.hypot(*np.subtract(later, xy)) >= STARTS_M)
            cases.append((where, nearest, soonest, started, far, far_time))
    return cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[7, 8, 9, 10])
    parser.add_argument("--duration", type=float, default=4000.0)
    parser.add_argument("--plan", default="paper")
    parser.add_argument("--movement", nargs=2, default=["WB", "L"], metavar=("APPROACH", "TURN"))
    args = parser.parse_args()
    imap = IntersectionMap()
    movement = tuple(args.movement)
    if movement not in imap.movements:
        parser.error(f"movement {' '.join(movement)} is not one of the map's: "
                     f"{', '.join(' '.join(m) for m in sorted(imap.movements))}")
    plan = load_plan(args.plan, n_links=imap.n_links)
    cases = []
    for seed in args.seeds:
        scenario = Scenario(plan, eval_seed(seed), args.duration)
        generate_demand(scenario.seed, scenario.duration)
        found = one_demand(scenario, imap, movement)
        print(f"demand {scenario.seed}, plan {args.plan}: {len(found)} steps of a "
              f"{' '.join(movement)} standing at a permissive green ("
              f"{sum(c[0] == 'junction' for c in found)} of them in the junction)", flush=True)
        cases += found
    if not cases:
        print("no such steps: nothing to show")
        return
    where, nearest, soonest, started, far, far_time = (np.array(column)
                                                       for column in zip(*cases))
    if OPPOSITE.get(movement[0]):
        print(f"\nall {len(cases)} waiting steps, and the share that starts within "
              f"{START_WITHIN_S:g} s, by the soonest oncoming car (not turning left) on "
              f"{OPPOSITE[movement[0]]}_in: its distance to the stop line,")
        _table(far, started, BINS_M, "m", "no car")
        print("and its time to the stop line at its speed:")
        _table(far_time, started, BINS_S, "s", "no car")
    inside = where == "junction"
    if inside.any():  # libsumo lists no junction foes for a car already on an internal lane
        print(f"waiting inside the junction: {int(inside.sum())} steps, "
              f"{started[inside].mean():.0%} start within {START_WITHIN_S:g} s (SUMO lists no "
              f"junction foes for a car already in the junction: not in the tables below)")
    if inside.all():
        return
    nearest, soonest, started = nearest[~inside], soonest[~inside], started[~inside]
    print(f"\n{len(started)} steps waiting at the stop line, and the share of them that starts within "
          f"{START_WITHIN_S:g} s, by the nearest junction foe SUMO's driver yields to (straight "
          f"line from the waiting car):")
    _table(nearest, started, BINS_M, "m")
    beyond = np.isfinite(nearest) & (nearest > ATTENTION_RADIUS)
    unseen = beyond | ~np.isfinite(nearest)
    if unseen.any():
        print(f"of the {int(unseen.sum())} steps with no foe to yield to within the features' "
              f"{ATTENTION_RADIUS:g} m, {beyond[unseen].mean():.0%} have one farther away")
    print("by the soonest such foe's time to its conflict point:")
    _table(soonest, started, BINS_S, "s")


def _table(value: np.ndarray, started: np.ndarray, bins: tuple[float, ...], unit: str,
           none_label: str = "no foe") -> None:
    """Waiting steps and the share that starts, per bin of ``value`` (the first bin from 0
    inclusive: a foe at or past its conflict point has time 0; inf: no foe)."""
    low = 0.0
    for high in bins:
        inside = np.isfinite(value) & ((value > low) | (low == 0.0)) & (value <= high)
        label = f"{low:g}-{high:g} {unit}" if np.isfinite(high) else f"over {low:g} {unit}"
        print(f"  {label:>12s}: {int(inside.sum()):6d} steps ({inside.mean():6.1%}), "
              + (f"{started[inside].mean():.0%} start" if inside.any() else "-"))
        low = high
    none = ~np.isfinite(value)
    print(f"  {none_label:>12s}: {int(none.sum()):6d} steps ({none.mean():6.1%}), "
          + (f"{started[none].mean():.0%} start" if none.any() else "-"))

if __name__ == "__main__":
    main()
