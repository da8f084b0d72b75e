"""Scene features (DESIGN.md section 5, paper section IV): ONE builder for training and the loop.

:func:`build_features` turns a :class:`Scene` -- N vehicles at one time t, or many such scenes
stacked and told apart by a scene id -- into the model's input arrays for any subset of them
(the *actors*). Training calls it on every step of a Recording at once (:mod:`.dataset`); the
closed loop calls it every step on the live scene. Both paths run this code, so there is no
train/serve skew.

What a scene must hold (the *Recording's view* of the traffic): for every vehicle present at t,
its positions at steps t-21..t as far as the Recording has them (a vehicle that entered the
study area 5 steps ago has 5 valid positions; the closed loop must not add SUMO's positions from
before the study area, since training never saw them), its movement, and its signal link as
tracked by :func:`observed_links` / :func:`carry_links`; plus the signal state string at t.

Features of actor i at time t (all float32, SI units, translation invariant):

* ``history`` (B, 20, 6): x, y, vx, vy, ax, ay at steps t-19..t. Positions relative to i's
  current position; velocity and acceleration are CAUSAL differences of positions (the two
  extra past positions t-20, t-21 feed the first steps), 0 where the earlier positions are
  missing, as in the Recording's own kinematics. ``history_mask`` (B, 20): position known.
* ``neighbours`` (B, 2, 20, 6): the two nearest vehicles ahead of i in its lane along its
  route (see :func:`_neighbours`) within :data:`ATTENTION_RADIUS`: positions relative to i's
  current position, velocity and acceleration relative to i's at the same step.
  ``neighbour_mask`` (B, 2): the slot holds a vehicle; ``neighbour_step_mask`` (B, 2, 20).
  Absent neighbours are all-zero AND masked: the models never see them as vehicles.
* ``lanes`` (B, 2, 3, 5): the next two polylines of i's route, each 3 connected vectors of
  :data:`VECTOR_LENGTH` m starting at i's projection on the route centre line; a vector is
  (start x, start y relative to i, length, sin, cos of its direction). ``lane_mask`` (B, 2).
* ``signal`` (B, 8): both ends (left, right) of the stop line of the lane i crosses on (its
  link's approach lane) relative to i, then the one-hot state (r, y, g, G) of i's link; the
  one-hot is all zero once i has reached its exit lane (no signal ahead, the Recording's ""),
  ``signal_mask`` (B,) false where i's link is still unknown.
* ``position`` (B, 4): x, y in the intersection frame (junction centre at the origin) and cos,
  sin of i's heading: the earlier model's "intersection position encoder" input. The heading
  is the direction of i's last step longer than :data:`HEADING_MIN_STEP` in the window, else
  the route's direction at i (a vehicle standing for more than 2 s); 0, 0 if neither is known.

Training targets (:func:`future_targets`): the next 20 positions relative to the current one.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from .intersection_map import MANEUVERS, IntersectionMap, Polyline, PolylineSet
from .scenario import STEP_LENGTH

#: Bumped whenever the meaning, order or computation of any feature changes; caches and
#: checkpoints built for another version are refused.
FEATURE_VERSION = 1
#: Steps of history per vehicle (2 s), the current step included.
HISTORY_STEPS = 20
#: Steps predicted (2 s).
FUTURE_STEPS = 20
#: Positions before the history needed by causal velocity (1) and acceleration (2).
EXTRA_PAST = 2
#: Positions per vehicle in a :class:`Scene`: t-21..t.
WINDOW = HISTORY_STEPS + EXTRA_PAST
#: Neighbour slots per actor (paper: the two nearest vehicles ahead in the lane).
N_NEIGHBOURS = 2
#: Attention radius (m): farther vehicles are never neighbours (DESIGN.md section 5).
ATTENTION_RADIUS = 50.0
#: Route polylines per actor and vectors per polyline (paper section IV).
N_POLYLINES = 2
VECTORS_PER_POLYLINE = 3
#: Length (m) of one polyline vector along the route centre line.
VECTOR_LENGTH = 4.0
#: A step shorter than this (m, i.e. slower than 0.5 m/s) says nothing about the heading; the
#: same rule the closed loop uses for a driven vehicle's heading (DESIGN.md section 4).
HEADING_MIN_STEP = 0.05
#: Geometric decisions (ahead or not, in the corridor or not, within the radius, moved or not,
#: which neighbour is nearer) are taken on values rounded to micrometres, so that the float
#: noise of a rigid motion of the whole scene cannot flip them: SUMO puts lane-changing
#: vehicles exactly on lane boundaries, i.e. exactly at the corridor's edge.
GEOMETRY_DECIMALS = 6
#: Signal-state characters of the one-hot, in order; other SUMO states are refused.
SIGNAL_CLASSES = ("r", "y", "g", "G")
#: Feature width of one history step: x, y, vx, vy, ax, ay.
STEP_FEATURES = 6
#: Feature width of one polyline vector: start x, start y, length, sin, cos.
VECTOR_FEATURES = 5
#: Width of the signal feature: stop-line left end x, y, right end x, y, then the one-hot.
SIGNAL_FEATURES = 4 + len(SIGNAL_CLASSES)
#: Width of the absolute-position feature: x, y, cos, sin.
POSITION_FEATURES = 4

_KIND_CODES = {"approach": 0, "internal": 1, "exit": 2}
#: Class index of each ASCII character (-1: not a signal class; the last entry stands for every
#: character beyond ASCII).
_SIGNAL_CLASS_OF_CODE = np.full(129, -1, dtype=np.int64)
_SIGNAL_CLASS_OF_CODE[[ord(c) for c in SIGNAL_CLASSES]] = np.arange(len(SIGNAL_CLASSES))
_OFF_LANE = 3


@dataclass(frozen=True)
class FeatureMap:
    """The map geometry the features use, as plain arrays (built once from the IntersectionMap).

    Kept apart from :class:`IntersectionMap` so that the whole scene, map included, can be
    moved rigidly (the translation-invariance test) and so that the builder touches nothing
    but arrays.
    """

    routes: tuple[Polyline, ...]  # centre line of each signal link's route (approach..exit)
    stop_lines: np.ndarray  # (n_links, 2, 2): ends (left, right) of each link's stop line
    origin: np.ndarray  # (2,): the intersection frame's origin, the junction centre
    lane_half_width: float  # half the lane width: the neighbour corridor around the actor
    lane_kind: np.ndarray  # (n_lanes + 1,) int: approach 0, internal 1, exit 2, off-lane 3
    link_table: np.ndarray  # (n_lanes + 1, n_maneuvers): IntersectionMap.approach_link_table
    movement_maneuver: np.ndarray  # (n_movements + 1,) maneuver index of each movement code
    route_set: PolylineSet = field(init=False, repr=False)  # the routes, projected onto at once

    def __post_init__(self) -> None:
        object.__setattr__(self, "route_set", PolylineSet(self.routes))

    @classmethod
    def from_map(cls, imap: IntersectionMap) -> FeatureMap:
        widths = {lane.width for lane in imap.lanes.values()}
        if len(widths) != 1:
            raise ValueError(f"lanes of several widths {sorted(widths)}: the neighbour corridor "
                             f"assumes one lane width")
        kind = np.array([*(_KIND_CODES[imap.lanes[i].kind] for i in imap.lane_ids), _OFF_LANE])
        maneuver = np.array([*(MANEUVERS.index(m) for _, m in imap.movement_keys), -1])
        table = np.vstack([imap.approach_link_table[:len(imap.lane_ids)],
                           np.full((1, len(MANEUVERS)), -1)])
        return cls(
            routes=tuple(link.centre_line for link in imap.links),
            stop_lines=np.stack([imap.stop_lines[link.from_lane] for link in imap.links]),
            origin=np.zeros(2),  # the network is built with the junction centre at (0, 0)
            lane_half_width=widths.pop() / 2.0,
            lane_kind=kind, link_table=table, movement_maneuver=maneuver)

    @property
    def n_links(self) -> int:
        return len(self.routes)


# --------------------------------------------------------------------------- signal links


def observed_links(fmap: FeatureMap, lane_index: np.ndarray, in_junction: np.ndarray,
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
    kind = fmap.lane_kind[lane_index]
    maneuver = fmap.movement_maneuver[movement]
    link = fmap.link_table[lane_index, np.clip(maneuver, 0, None)]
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


# --------------------------------------------------------------------------- scene and output


@dataclass(frozen=True)
class Scene:
    """N vehicles at one time t, or several scenes stacked (``scene`` tells them apart).

    ``positions`` (N, WINDOW, 2) float64: steps t-21..t, oldest first, front-bumper centres;
    ``valid`` (N, WINDOW) bool: the position is known (the last one must be: a vehicle in the
    scene is present at t); ``movement`` (N,) movement codes (``imap.movement_code``);
    ``link``, ``reached_exit`` (N,): the tracked link state (:func:`carry_links`);
    ``signal`` (N, n_links) str: the state characters in force at each vehicle's scene time
    (:meth:`single` broadcasts one state string); ``scene`` (N,) int64 scene ids, or None for
    one scene. Neighbours are only looked for within a vehicle's own scene.
    """

    positions: np.ndarray
    valid: np.ndarray
    movement: np.ndarray
    link: np.ndarray
    reached_exit: np.ndarray
    signal: np.ndarray
    scene: np.ndarray | None = None

    @classmethod
    def single(cls, positions: np.ndarray, valid: np.ndarray, movement: np.ndarray,
               link: np.ndarray, reached_exit: np.ndarray, state: str) -> Scene:
        """One scene whose signal state string at t is ``state`` (the closed loop's case)."""
        n = len(positions)
        return cls(positions, valid, movement, link, reached_exit,
                   np.broadcast_to(np.array(list(state)), (n, len(state))))


@dataclass(frozen=True)
class Features:
    """Model inputs of B actors (see the module docstring for each array's meaning)."""

    history: np.ndarray  # (B, 20, 6) float32
    history_mask: np.ndarray  # (B, 20) bool
    neighbours: np.ndarray  # (B, 2, 20, 6) float32
    neighbour_mask: np.ndarray  # (B, 2) bool
    neighbour_step_mask: np.ndarray  # (B, 2, 20) bool
    lanes: np.ndarray  # (B, 2, 3, 5) float32
    lane_mask: np.ndarray  # (B, 2) bool
    signal: np.ndarray  # (B, 8) float32
    signal_mask: np.ndarray  # (B,) bool
    position: np.ndarray  # (B, 4) float32

    @staticmethod
    def names() -> tuple[str, ...]:
        return tuple(f.name for f in fields(Features))

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by name."""
        return {name: getattr(self, name) for name in self.names()}


def feature_shapes() -> dict[str, tuple[tuple[int, ...], type]]:
    """Per-actor shape and dtype of every feature array (the cache and the tests check them)."""
    f32, b = np.float32, np.bool_
    return {
        "history": ((HISTORY_STEPS, STEP_FEATURES), f32),
        "history_mask": ((HISTORY_STEPS,), b),
        "neighbours": ((N_NEIGHBOURS, HISTORY_STEPS, STEP_FEATURES), f32),
        "neighbour_mask": ((N_NEIGHBOURS,), b),
        "neighbour_step_mask": ((N_NEIGHBOURS, HISTORY_STEPS), b),
        "lanes": ((N_POLYLINES, VECTORS_PER_POLYLINE, VECTOR_FEATURES), f32),
        "lane_mask": ((N_POLYLINES,), b),
        "signal": ((SIGNAL_FEATURES,), f32),
        "signal_mask": ((), b),
        "position": ((POSITION_FEATURES,), f32),
    }


# --------------------------------------------------------------------------- the builder


def _kinematics(positions: np.ndarray, valid: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Absolute positions, causal velocities and accelerations over the history steps.

    Returns ``(xy, velocity, acceleration, mask)`` of shapes (N, 20, 2) x 3 and (N, 20); a
    velocity needs the position one step earlier, an acceleration two, else it is 0. Then the
    displacements of every step of the window (N, WINDOW-1, 2) and whether both its ends are
    known (N, WINDOW-1).
    """
    step = np.diff(positions, axis=1)  # (N, WINDOW-1, 2), step k = k+1 minus k
    step_ok = valid[:, 1:] & valid[:, :-1]
    v_all = np.where(step_ok[..., None], step / STEP_LENGTH, 0.0)
    a_all = np.diff(v_all, axis=1) / STEP_LENGTH  # (N, WINDOW-2, 2)
    a_ok = step_ok[:, 1:] & step_ok[:, :-1]
    a_all = np.where(a_ok[..., None], a_all, 0.0)
    mask = valid[:, EXTRA_PAST:]
    xy = np.where(mask[..., None], positions[:, EXTRA_PAST:], 0.0)
    return xy, v_all[:, EXTRA_PAST - 1:], a_all, mask, step, step_ok


def _neighbours(fmap: FeatureMap, scene_id: np.ndarray | None, actors: np.ndarray,
                link: np.ndarray, present: np.ndarray, xy: np.ndarray, s: np.ndarray,
                offset: np.ndarray) -> np.ndarray:
    """Indices (B, 2) of each actor's two nearest vehicles ahead in its lane; -1 for none.
    ``scene_id`` None: all vehicles are of one scene.

    Vehicle j is ahead of actor i in its lane along its route when, on i's route centre line,
    j's projection lies beyond i's (0 < gap) and j's lateral offset is within half a lane width
    of i's own offset (the corridor of the lane i is in, parallel to its route: a vehicle still
    to change lanes follows the traffic of its current lane), and j is within the attention
    radius. Among those, the smallest gaps along the route win. Vehicles of crossing movements
    count while they are in that corridor: they are in front of i.
    """
    b = len(actors)
    rows = np.arange(b)[:, None]
    if scene_id is None:  # one scene (the closed loop): every vehicle is a candidate
        j = np.arange(len(xy))[None]  # (1, N): candidate k of every actor is vehicle k
        candidate = True
    else:  # the candidates of each actor are the vehicles of its scene, in index order
        order = np.argsort(scene_id, kind="stable")
        ids, start, count = np.unique(scene_id[order], return_index=True, return_counts=True)
        group = np.searchsorted(ids, scene_id[actors])
        ramp = np.arange(count[group].max(initial=0))
        at = np.minimum(start[group][:, None] + ramp, len(order) - 1)
        candidate = ramp < count[group][:, None]  # (B, M): False for padding
        j = order[at]
    a = actors[:, None]
    la = link[actors][:, None]
    gap = np.round(s[j, la] - s[a, la], GEOMETRY_DECIMALS)
    lateral = np.round(np.abs(offset[j, la] - offset[a, la]), GEOMETRY_DECIMALS)
    dist = np.round(np.hypot(xy[j, 0] - xy[a, 0], xy[j, 1] - xy[a, 1]), GEOMETRY_DECIMALS)
    ok = (candidate & (j != a) & (la >= 0) & present[j] & (gap > 0.0)
          & (lateral <= fmap.lane_half_width) & (dist <= ATTENTION_RADIUS))
    # The smallest gaps win; a stable sort keeps index order among equal gaps.
    gap = np.where(ok, gap, np.inf)
    nearest = np.argsort(gap, axis=1, kind="stable")[:, :N_NEIGHBOURS]
    picked = nearest if scene_id is None else j[rows, nearest]
    out = np.full((b, N_NEIGHBOURS), -1, dtype=np.int64)
    out[:, :nearest.shape[1]] = np.where(np.isfinite(gap[rows, nearest]), picked, -1)
    return out


def _signal_class(chars: np.ndarray) -> np.ndarray:
    """Index into :data:`SIGNAL_CLASSES` of each state character; ValueError for any other."""
    chars = np.asarray(chars)
    if chars.dtype != np.dtype("<U1"):
        raise ValueError(f"signal states of dtype {chars.dtype}: expected single characters")
    code = chars.view(np.uint32)  # the characters' code points
    cls = _SIGNAL_CLASS_OF_CODE[np.minimum(code, len(_SIGNAL_CLASS_OF_CODE) - 1)]
    if (cls < 0).any():
        bad = sorted(set(chars[cls < 0].tolist()))
        raise ValueError(f"signal states {bad} are none of {SIGNAL_CLASSES}: the features know "
                         f"only red, yellow, permissive and protected green")
    return cls


def build_features(fmap: FeatureMap, scene: Scene, actors: np.ndarray | None = None
                   ) -> Features:
    """The model inputs of ``actors`` (indices into the scene; default: every vehicle).

    Vectorized over vehicles and scenes: no Python loop runs over vehicles or links.
    Every vehicle of the scene may be a neighbour; actors must be present at t.
    """
    positions = np.asarray(scene.positions, dtype=np.float64)
    valid = np.asarray(scene.valid, dtype=bool)
    n = len(positions)
    if positions.shape != (n, WINDOW, 2) or valid.shape != (n, WINDOW):
        raise ValueError(f"scene positions {positions.shape} / valid {valid.shape}: expected "
                         f"({n}, {WINDOW}, 2) / ({n}, {WINDOW})")
    actors = np.arange(n) if actors is None else np.asarray(actors, dtype=np.int64)
    present = valid[:, -1]
    if not present[actors].all():
        raise ValueError("an actor has no position at t")
    link = np.asarray(scene.link, dtype=np.int64)
    scene_id = None if scene.scene is None else np.asarray(scene.scene)

    xy_hist, vel, acc, mask, steps, step_ok = _kinematics(positions, valid)
    cur = positions[:, -1]
    s, offset, _ = fmap.route_set.project(cur)  # (N, n_links) each
    la = link[actors]
    known = la >= 0
    la0 = np.where(known, la, 0)  # any link for the arithmetic; masked where unknown
    ca = cur[actors]
    b = len(actors)

    history = np.concatenate([xy_hist[actors] - ca[:, None], vel[actors], acc[actors]], axis=-1)
    history *= mask[actors][..., None]

    nbr = _neighbours(fmap, scene_id, actors, link, present, cur, s, offset)
    has_nbr = nbr >= 0
    j = np.where(has_nbr, nbr, 0)
    nbr_mask = mask[j] & has_nbr[..., None]
    neighbours = np.concatenate([
        xy_hist[j] - ca[:, None, None],
        vel[j] - vel[actors][:, None],
        acc[j] - acc[actors][:, None]], axis=-1) * nbr_mask[..., None]

    n_vec = N_POLYLINES * VECTORS_PER_POLYLINE
    arcs = s[actors, la0][:, None] + VECTOR_LENGTH * np.arange(n_vec + 1)
    points = fmap.route_set.point_at(la0, arcs)
    vec = np.diff(points, axis=1)
    length = np.hypot(vec[..., 0], vec[..., 1])
    unit = vec / np.where(length > 0, length, 1.0)[..., None]  # a zero vector stays zero
    lanes = np.concatenate([points[:, :-1] - ca[:, None], length[..., None],
                            unit[..., 1:2], unit[..., 0:1]], axis=-1)
    lanes = lanes.reshape(b, N_POLYLINES, VECTORS_PER_POLYLINE, VECTOR_FEATURES)
    lanes *= known[:, None, None, None]

    stop = (fmap.stop_lines[la0] - ca[:, None]).reshape(b, 4)
    shown = known & ~np.asarray(scene.reached_exit, dtype=bool)[actors]
    onehot = np.zeros((b, len(SIGNAL_CLASSES)))
    if shown.any():
        chars = np.asarray(scene.signal)[actors[shown], la[shown]]
        onehot[np.flatnonzero(shown), _signal_class(chars)] = 1.0
    signal = np.concatenate([stop * known[:, None], onehot], axis=-1)

    step = steps[actors]
    moved = step_ok[actors] & (np.round(np.hypot(step[..., 0], step[..., 1]), GEOMETRY_DECIMALS)
                               > HEADING_MIN_STEP)
    last = WINDOW - 2 - np.argmax(moved[:, ::-1], axis=1)
    direction = step[np.arange(b), last]
    route_dir = (points[:, 1] - points[:, 0])  # the route's direction at the actor
    direction = np.where(moved.any(axis=1)[:, None], direction,
                         np.where(known[:, None], route_dir, 0.0))
    norm = np.hypot(direction[:, 0], direction[:, 1])
    heading = direction / np.where(norm > 0, norm, 1.0)[:, None]
    position = np.concatenate([ca - fmap.origin, heading], axis=-1)

    f32 = np.float32
    return Features(
        history=history.astype(f32), history_mask=mask[actors].copy(),
        neighbours=neighbours.astype(f32), neighbour_mask=has_nbr,
        neighbour_step_mask=nbr_mask,
        lanes=lanes.astype(f32), lane_mask=np.repeat(known[:, None], N_POLYLINES, axis=1),
        signal=signal.astype(f32), signal_mask=known,
        position=position.astype(f32))


def future_targets(current: np.ndarray, future: np.ndarray) -> np.ndarray:
    """Training targets (B, 20, 2) float32: the next 20 positions relative to the current one."""
    return (np.asarray(future) - np.asarray(current)[:, None]).astype(np.float32)
