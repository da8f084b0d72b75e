"""The signal-link rule (docs/DESIGN.md section 4): which signal link each vehicle is bound for,
from its map-matched position, one rule for the Recording's ``signal`` column, the features,
the training set, the closed loop and the metrics.

A position tells the link while the vehicle is on an approach lane (the link its lane leads to
for its maneuver) or on a junction lane; elsewhere the last known link is carried forward, so
after the stop line it is the link the vehicle crossed on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import pandas as pd

from .intersection_map import MANEUVERS, IntersectionMap, _lane_kinds

_KIND_CODES = {"approach": 0, "internal": 1, "exit": 2}
_APPROACH, _INTERNAL, _EXIT = 0, 1, 2
_OFF_LANE = 3


@dataclass(frozen=True)
class LinkRule:
    """The map's lanes and movements as the plain arrays the rule indexes (cheap to build)."""

    lane_kind: np.ndarray  # (n_lanes + 1,) int: approach 0, internal 1, exit 2, off-lane 3
    link_table: np.ndarray  # (n_lanes + 1, n_maneuvers): IntersectionMap.approach_link_table
    movement_maneuver: np.ndarray  # (n_movements + 1,) maneuver index of each movement code

    @classmethod
    def from_map(cls, imap: IntersectionMap) -> LinkRule:
        kind = np.array([*(_KIND_CODES[imap.lanes[i].kind] for i in imap.lane_ids), _OFF_LANE])
        maneuver = np.array([*(MANEUVERS.index(m) for _, m in imap.movement_keys), -1])
        table = np.vstack([imap.approach_link_table[:len(imap.lane_ids)],
                           np.full((1, len(MANEUVERS)), -1)])
        return cls(lane_kind=kind, link_table=table, movement_maneuver=maneuver)


#: The link state code (:func:`track_links`) of a vehicle new to the scene: no link, exit
#: lane not reached.
NO_LINK_CODE = -2


@numba.njit
def _observe_and_carry(lane_index: np.ndarray, in_junction: np.ndarray, movement: np.ndarray,
                       lane_kind: np.ndarray, link_table: np.ndarray,
                       movement_maneuver: np.ndarray, vehicle: np.ndarray, bounds: np.ndarray,
                       state: np.ndarray, known: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`observed_links` then :func:`carry_links` of every row, element by element, over
    consecutive scenes: the rows of scene j are ``bounds[j]:bounds[j + 1]``, row r is vehicle
    ``vehicle[r]``, whose state before the first scene is ``state[vehicle]`` where ``known``
    (else :data:`NO_LINK_CODE`); a vehicle missing from a scene is forgotten (it starts anew).
    States are one code per vehicle, ``2 * link + reached_exit``; returns the link, whether the
    exit lane is reached and the code of every row."""
    n = len(lane_index)
    link = np.empty(n, dtype=np.int64)
    reached = np.empty(n, dtype=np.bool_)
    code = np.empty(n, dtype=np.int64)
    state = state.copy()
    last = np.where(known, -1, -2)  # the scene each vehicle was last in (-1: before the first)
    for j in range(len(bounds) - 1):
        for i in range(bounds[j], bounds[j + 1]):
            v = vehicle[i]
            previous = state[v] if last[v] == j - 1 else NO_LINK_CODE
            kind = lane_kind[lane_index[i]]  # off-lane (-1): the last row
            maneuver = movement_maneuver[movement[i]]  # unknown (-1): the last row
            told = (kind == _INTERNAL or (kind == _APPROACH and not in_junction[i])) \
                and maneuver >= 0
            observed = link_table[lane_index[i], max(maneuver, 0)] if told else -1
            link[i] = observed if observed >= 0 else previous >> 1
            reached[i] = (previous & 1) == 1 or (kind == _EXIT and not in_junction[i])
            code[i] = 2 * link[i] + (1 if reached[i] else 0)
            state[v], last[v] = code[i], j
    return link, reached, code


def track_links(rule: LinkRule, imap: IntersectionMap, current: np.ndarray, heading: np.ndarray,
                movement: np.ndarray, previous: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of the closed loop's link tracking in two compiled passes: the map match of
    ``imap.nearest_lane(current, heading, movement)``, :func:`observed_links` and
    :func:`carry_links`, the same results as those three. Each vehicle's state is one code
    ``2 * link + reached_exit`` (``previous``; :data:`NO_LINK_CODE` for a vehicle new to the
    scene). Returns the link, whether the exit lane is reached, and the new codes. The
    junction test runs only where it can change the answer: positions on approach or exit
    lanes within the junction polygon's bounding box."""
    n = len(current)
    return track_links_over(rule, imap, current, heading, movement, np.arange(n),
                            np.array([0, n]), np.asarray(previous, dtype=np.int64),
                            np.ones(n, dtype=bool))


def track_links_over(rule: LinkRule, imap: IntersectionMap, current: np.ndarray,
                     heading: np.ndarray, movement: np.ndarray, vehicle: np.ndarray,
                     bounds: np.ndarray, state: np.ndarray, known: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`track_links` over consecutive scenes at once (the rows of scene j are
    ``bounds[j]:bounds[j + 1]``, row r is vehicle ``vehicle[r]``, an index into ``state``, its
    link state code before the first scene where ``known``), with one map match for all of
    them; a vehicle missing from a scene is forgotten, as a scene of its own forgets it. The
    same results, row by row, as :func:`track_links` scene after scene."""
    current = np.ascontiguousarray(current, dtype=np.float64).reshape(-1, 2)
    movement = np.ascontiguousarray(movement, dtype=np.int64)
    lane, maybe = _lane_kinds(current, np.ascontiguousarray(heading, dtype=np.float64),
                              movement, imap._matcher, rule.lane_kind, imap._junction_box)
    in_junction = np.zeros(len(current), dtype=bool)
    if maybe.any():
        in_junction[maybe] = imap.in_junction(current[maybe])
    return _observe_and_carry(lane, in_junction, movement, rule.lane_kind, rule.link_table,
                              rule.movement_maneuver, np.asarray(vehicle, dtype=np.int64),
                              np.asarray(bounds, dtype=np.int64),
                              np.asarray(state, dtype=np.int64), np.asarray(known, dtype=bool))


def observed_links(rule: LinkRule, lane_index: np.ndarray, in_junction: np.ndarray,
                   movement: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the current position alone says of each vehicle's signal link.

    Returns ``(link, on_exit)``: the link its lane leads to for its maneuver (the nearest lane
    that serves it while it still has to change lanes), or the link of the junction lane it is
    on; -1 where the position does not tell (inside the junction off the junction lanes,
    off-lane, on the exit lane). ``on_exit``: on an exit lane outside the junction. The same
    rule as the Recording's ``signal`` column. ``lane_index`` indexes ``imap.lane_ids`` (-1
    off-lane); ``movement`` is a code from ``imap.movement_code`` (-1 unknown).
    """
    lane_index = np.asarray(lane_index, dtype=np.int64)
    movement = np.asarray(movement, dtype=np.int64)
    in_junction = np.asarray(in_junction, dtype=bool)
    kind = rule.lane_kind[lane_index]
    maneuver = rule.movement_maneuver[movement]
    link = rule.link_table[lane_index, np.clip(maneuver, 0, None)]
    known = ((kind == _KIND_CODES["internal"])
             | ((kind == _KIND_CODES["approach"]) & ~in_junction)) & (maneuver >= 0)
    on_exit = (kind == _KIND_CODES["exit"]) & ~in_junction
    return np.where(known, link, -1), on_exit


def carry_links(observed: np.ndarray, on_exit: np.ndarray, previous_link: np.ndarray,
                previous_exit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of link tracking for the closed loop: ``(link, reached_exit)`` per vehicle.

    The last known link is carried where the position does not tell (so after the stop line
    it is the link the vehicle crossed on), and reaching the exit lane is for good. A vehicle
    new to the scene starts with ``previous_link = -1``, ``previous_exit = False``. The
    training set applies the same rule along each recorded track (:mod:`.dataset`).
    """
    return (np.where(observed >= 0, observed, previous_link),
            np.asarray(previous_exit, dtype=bool) | on_exit)


def vehicle_links(frame: pd.DataFrame, imap: IntersectionMap) -> tuple[np.ndarray, np.ndarray]:
    """The signal link of each row's vehicle and whether it has reached its exit lane.

    ``frame`` holds ``vehicle_id, lane_id, in_junction, approach, maneuver`` with steps
    increasing within each vehicle; the rule per position is :func:`observed_links`, carried
    forward along each vehicle's rows. -1 where the vehicle never showed a link.
    """
    observed, on_exit = observed_links(
        LinkRule.from_map(imap), imap.lane_index_of(frame["lane_id"].to_numpy()),
        frame["in_junction"].to_numpy(bool),
        imap.movement_code(frame["approach"].to_numpy(), frame["maneuver"].to_numpy()))
    by_vehicle = frame["vehicle_id"].to_numpy()
    # the features carry links forward only (causal); here a vehicle's first rows before any
    # telling position also take its first known link, for the metrics' route direction
    link = (pd.Series(np.where(observed >= 0, observed, np.nan), index=frame.index)
            .groupby(by_vehicle, sort=False).ffill().groupby(by_vehicle, sort=False).bfill())
    on_exit = pd.Series(on_exit, index=frame.index)
    reached_exit = on_exit.groupby(by_vehicle, sort=False).cummax().to_numpy()
    return link.fillna(-1).to_numpy().astype(np.int64), reached_exit
