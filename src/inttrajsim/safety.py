"""``keep_clear``: a safety layer that keeps a learned driver's cars off the cars ahead of them.

A named driver rule (:data:`.model_driver.RULES`), reported in the rollout's sidecar and always
shown beside the same model without it (issue 26). Every step, after the model (and the other
rules) gave each controlled vehicle its step, the layer shortens a step that would put the
vehicle's footprint (:mod:`.footprints`: the 5 m x 1.8 m rectangle behind the front bumper,
grown by :data:`MARGIN_M` on every side) into the footprint of a vehicle that goes the same
way: a leader in its lane, a car it merges behind or cuts in ahead of. It only ever shortens a step
along its own direction, to the longest of :data:`FRACTIONS` that keeps clear; standing still is
always allowed, and a vehicle already in contact with one ahead may move as long as that contact
does not get deeper. It never steers and never moves a vehicle farther than its plan.

Of two vehicles whose headings differ by less than :data:`SAME_WAY_RAD`, the one behind (its
front behind the other's along the sum of their headings: of any two, exactly one is behind)
keeps clear of the other's footprint where it is now and where its step would take it (a
controlled vehicle's step as planned, before this layer: the layer only shortens a step along
its direction, so the final footprint lies between the two; a vehicle SUMO drives is taken on
at its last step's speed). The one ahead keeps clear of the other's footprint where it is now:
it does not cut in onto a follower's nose, and the follower can always stand.

Crossing and oncoming vehicles are left to the model: an earlier version also held a vehicle
back from every crossing or oncoming footprint, in an order of priority, and on a ci-scale
demand (seed 7) the cars it held inside the junction blocked each other until the lifetime
cap (docs/recipes.md, "A safety layer").

Headings: a footprint lies along the step that reaches it when the step is longer than
:data:`.features.HEADING_MIN_STEP`, else along the vehicle's present heading, as the loop
records it (:meth:`.closed_loop._Loop.place`). The evaluation aligns a standing car with its
lane (:func:`.footprints.footprint_headings`); the margin covers that difference.
"""

from __future__ import annotations

import numpy as np

from .constants import VEHICLE_LENGTH, VEHICLE_WIDTH
from .driver_base import LiveScene
from .features import HEADING_MIN_STEP
from .footprints import centres, penetration

#: The fractions of a step the layer tries, longest first (0: stand still, always allowed).
FRACTIONS = np.array([1.0, 0.8, 0.6, 0.4, 0.2, 0.0])
#: Metres added to every side of every footprint the layer compares.
MARGIN_M = 0.15
#: Two vehicles whose headings differ by less than this go the same way.
SAME_WAY_RAD = np.pi / 4
#: Farthest two footprints' centres can be apart and touch (m), with the margin.
_REACH = 2 * np.hypot(VEHICLE_LENGTH / 2 + MARGIN_M, VEHICLE_WIDTH / 2 + MARGIN_M)


def _headings(step: np.ndarray, heading: np.ndarray) -> np.ndarray:
    moving = np.hypot(step[:, 0], step[:, 1]) > HEADING_MIN_STEP
    return np.where(moving, np.arctan2(step[:, 1], step[:, 0]), heading)


class KeepClear:
    """The layer, counting the steps it shortened over a rollout."""

    def __init__(self) -> None:
        self.interventions = 0

    def __call__(self, scene: LiveScene, step: np.ndarray) -> np.ndarray:
        """The steps (n_controlled, 2) of the controlled vehicles, shortened where they would
        run into a vehicle going the same way; ``step``: the steps as planned, in the scene's order."""
        history = np.asarray(scene.history, dtype=np.float64)
        now, heading = history[:, -1], np.asarray(scene.heading, dtype=np.float64)
        actors = np.flatnonzero(np.asarray(scene.controlled, dtype=bool))
        # Where every vehicle goes: a controlled one by its plan, one SUMO drives at its last
        # step's speed (standing where it has none).
        last = history[:, -1] - history[:, -2]
        move = np.where(np.isfinite(last), last, 0.0)
        move[actors] = step
        moved = now + move
        moved_heading = _headings(move, heading)
        centre = centres(now[:, 0], now[:, 1], heading)
        centre_moved = centres(moved[:, 0], moved[:, 1], moved_heading)
        shift = np.hypot(*(centre_moved - centre).T)
        # Pairs (controlled i, any j) that may touch next step and go the same way.
        i, j = np.nonzero(np.hypot(*(centre[actors, None] - centre[None]).transpose(2, 0, 1))
                          <= _REACH + shift[actors, None] + shift[None])
        a = actors[i]
        keep = a != j
        i, a, j = i[keep], a[keep], j[keep]
        u = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        same_way = np.einsum("ij,ij->i", u[a], u[j]) > np.cos(SAME_WAY_RAD)
        ahead = np.einsum("ij,ij->i", now[j] - now[a], u[a] + u[j]) > 0.0
        i, a, j, ahead = i[same_way], a[same_way], j[same_way], ahead[same_way]
        out = step.copy()
        if not len(i):
            return out
        # The footprints i keeps clear of: one ahead where it is and where it goes, one behind
        # where it is.
        ahead_j = j[ahead]
        other = np.concatenate([centre[j], centre_moved[ahead_j]])
        other_heading = np.concatenate([heading[j], moved_heading[ahead_j]])
        mine_i = np.concatenate([i, i[ahead]])
        trial = FRACTIONS[:, None, None] * step[mine_i][None]  # (fractions, pairs, 2)
        front = now[actors[mine_i]][None] + trial
        n_f, n_p = trial.shape[:2]
        mine_heading = _headings(trial.reshape(-1, 2),
                                 np.tile(heading[actors[mine_i]], n_f))
        mine = centres(front[..., 0].ravel(), front[..., 1].ravel(), mine_heading)
        depth = penetration(mine, mine_heading, np.tile(other, (n_f, 1)),
                            np.tile(other_heading, n_f), shrink=-MARGIN_M).reshape(n_f, n_p)
        # Clear, or no deeper into a footprint it already touches standing where it is.
        clear = depth <= np.maximum(depth[-1], 0.0) + 1e-9
        # Per vehicle, the longest fraction clear of every such footprint (the last: stand).
        shortest = np.zeros(len(actors), np.int64)
        np.maximum.at(shortest, mine_i, np.argmax(clear, axis=0))
        self.interventions += int((shortest > 0).sum())
        return FRACTIONS[shortest, None] * step
