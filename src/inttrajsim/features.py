"""Scene features (docs/DESIGN.md section 5, paper section IV): ONE builder for training and the loop.

:func:`build_features` turns a :class:`Scene` -- N vehicles at one time t, or many such scenes
stacked and told apart by a scene id -- into the model's input arrays for any subset of them
(the *actors*). Training calls it on every step of a Recording at once (:mod:`.dataset`); the
closed loop calls it every step on the live scene. Both paths run this code, so there is no
train/serve skew.

What a scene must hold (the *Recording's view* of the traffic): for every vehicle present at t,
its positions at steps t-21..t as far as the Recording has them (a vehicle that entered the
study area 5 steps ago has 5 valid positions; the closed loop must not add SUMO's positions from
before the study area, since training never saw them), its movement, and its signal link as
tracked by :func:`.links.observed_links` / :func:`.links.carry_links`; plus the signal state
string at t.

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
* ``foes`` (B, 2, 20, 6): the two nearest vehicles (straight-line distance, within
  :data:`ATTENTION_RADIUS`) on links that cross or merge with i's in the junction (netconvert's
  foe matrix, :attr:`FeatureMap.foes`), not yet on their exit lane and not waiting behind their
  own red (a vehicle before its stop line whose link shows ``r``); the same quantities as
  ``neighbours``. ``foe_mask`` (B, 2), ``foe_step_mask`` (B, 2, 20). Only an actor that has to
  yield to them gets any: one whose link shows a permissive green ``g``, or one past its stop
  line and not yet on its exit lane (in the junction); before the line at ``r``, ``y`` or ``G``
  the signal alone decides (a first definition that showed the cross traffic there had its
  cars creep over the line at red: docs/recipes.md). This is what a permissive left turn
  yields to: the neighbours ahead in i's lane never include the oncoming traffic (version 2;
  see :data:`FEATURE_VERSION`).
* ``approach`` (B, 2, 2): the stream i yields to, out to :data:`APPROACH_RANGE` m before the
  stop lines, farther than the foes see: the two vehicles nearest their own stop line among
  those still before it on links that are foes of i's and do not show ``r``, as (distance to
  that stop line along their route, speed), for the same actors as ``foes`` (the scene's
  vehicles, and :attr:`Scene.approaching`: the vehicles not yet in the study area, which SUMO
  drives in the ground truth and in the loop alike). ``approach_mask`` (B, 2). SUMO's
  permissive lefts wait for oncoming cars 50-150 m out (docs/recipes.md, "Permissive lefts
  that never start"); version 3.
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

import numba
import numpy as np

from .constants import STEP_LENGTH
from .geometry import Polyline, PolylineSet, point_along, project_point
from .intersection_map import IntersectionMap

#: Bumped whenever the meaning, order or computation of any feature changes; caches and
#: checkpoints built for another version are refused, with one exception: version 2 added the
#: foe arrays and version 3 the approach arrays, each leaving every earlier array as it was, so
#: a model that reads neither (:attr:`.models.ModelConfig.foes`, ``approach``) trained on
#: version 1, or one that reads no approach trained on version 2, drives unchanged
#: (:data:`READABLE_VERSIONS`).
FEATURE_VERSION = 3
#: Feature versions whose checkpoints this code still drives (see :data:`FEATURE_VERSION`).
READABLE_VERSIONS = (1, 2, 3)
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
#: Foe slots per actor: the nearest vehicles on crossing or merging links (module docstring).
N_FOES = 2
#: Attention radius (m): farther vehicles are never neighbours (docs/DESIGN.md section 5).
ATTENTION_RADIUS = 50.0
#: Slots of the approaching stream (module docstring), and how far before its stop line (m) a
#: vehicle of it may be: SUMO's turners wait for cars 9-12 s away, 125-170 m at 13.9 m/s.
N_APPROACH = 2
APPROACH_RANGE = 200.0
#: Width of one approach slot: distance to the stop line, speed.
APPROACH_FEATURES = 2
#: Route polylines per actor and vectors per polyline (paper section IV).
N_POLYLINES = 2
VECTORS_PER_POLYLINE = 3
#: Length (m) of one polyline vector along the route centre line.
VECTOR_LENGTH = 4.0
#: A step shorter than this (m, i.e. slower than 0.5 m/s) says nothing about the heading; the
#: same rule the closed loop uses for a driven vehicle's heading (docs/DESIGN.md section 4).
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

#: Class index of each ASCII character (-1: not a signal class; the last entry stands for every
#: character beyond ASCII).
_SIGNAL_CLASS_OF_CODE = np.full(129, -1, dtype=np.int64)
_SIGNAL_CLASS_OF_CODE[[ord(c) for c in SIGNAL_CLASSES]] = np.arange(len(SIGNAL_CLASSES))
#: Class index of the permissive green, the one state before the stop line that shows foes.
PERMISSIVE_CLASS = SIGNAL_CLASSES.index("g")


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
    foes: np.ndarray  # (n_links, n_links) bool: the links cross or merge in the junction
    movement_links: np.ndarray  # (n_movements, n_links) bool: the link is one of the movement's
    route_set: PolylineSet = field(init=False, repr=False)  # the routes, projected onto at once
    stop_s: np.ndarray = field(init=False, repr=False)  # (n_links,): stop line along its route

    def __post_init__(self) -> None:
        route_set = PolylineSet(self.routes)
        object.__setattr__(self, "route_set", route_set)
        # Each link's stop line (its centre) as an arc length along the link's own route.
        along = route_set.project(self.stop_lines.mean(axis=1))[0]
        object.__setattr__(self, "stop_s", np.ascontiguousarray(np.diagonal(along)))

    @classmethod
    def from_map(cls, imap: IntersectionMap) -> FeatureMap:
        widths = {lane.width for lane in imap.lanes.values()}
        if len(widths) != 1:
            raise ValueError(f"lanes of several widths {sorted(widths)}: the neighbour corridor "
                             f"assumes one lane width")
        return cls(
            routes=tuple(link.centre_line for link in imap.links),
            stop_lines=np.stack([imap.stop_lines[link.from_lane] for link in imap.links]),
            origin=np.zeros(2),  # the network is built with the junction centre at (0, 0)
            lane_half_width=widths.pop() / 2.0, foes=imap.foes,
            movement_links=np.array([[link.index in imap.movements[key] for link in imap.links]
                                     for key in imap.movement_keys]))

    @property
    def n_links(self) -> int:
        return len(self.routes)


# --------------------------------------------------------------------------- scene and output


@dataclass(frozen=True)
class Approaching:
    """The vehicles of a scene not yet in the study area (the ``approach`` features' far part):
    ``xy`` (M, 2) front-bumper centres at t, ``speed`` (M,) m/s (causal, from positions, as
    the Recording's), ``movement`` (M,) movement codes, ``signal`` (M, n_links) the state
    characters of each one's scene, ``scene`` (M,) scene ids (None: one scene)."""

    xy: np.ndarray
    speed: np.ndarray
    movement: np.ndarray
    signal: np.ndarray
    scene: np.ndarray | None = None

    @classmethod
    def single(cls, xy: np.ndarray, speed: np.ndarray, movement: np.ndarray,
               state: str) -> Approaching:
        """The vehicles approaching one scene whose state string is ``state``."""
        return cls(xy, speed, movement,
                   np.broadcast_to(np.array(list(state)), (len(xy), len(state))))


@dataclass(frozen=True)
class Scene:
    """N vehicles at one time t, or several scenes stacked (``scene`` tells them apart).

    ``positions`` (N, WINDOW, 2) float64: steps t-21..t, oldest first, front-bumper centres;
    ``valid`` (N, WINDOW) bool: the position is known (the last one must be: a vehicle in the
    scene is present at t); ``movement`` (N,) movement codes (``imap.movement_code``);
    ``link``, ``reached_exit`` (N,): the tracked link state (:func:`carry_links`);
    ``signal`` (N, n_links) str: the state characters in force at each vehicle's scene time
    (:meth:`single` broadcasts one state string); ``scene`` (N,) int64 scene ids, or None for
    one scene. Neighbours are only looked for within a vehicle's own scene. ``approaching``:
    the vehicles not yet in the study area (None: none known, the approach features then show
    only the scene's own vehicles).
    """

    positions: np.ndarray
    valid: np.ndarray
    movement: np.ndarray
    link: np.ndarray
    reached_exit: np.ndarray
    signal: np.ndarray
    scene: np.ndarray | None = None
    approaching: Approaching | None = None

    @classmethod
    def single(cls, positions: np.ndarray, valid: np.ndarray, movement: np.ndarray,
               link: np.ndarray, reached_exit: np.ndarray, state: str,
               approaching: Approaching | None = None) -> Scene:
        """One scene whose signal state string at t is ``state`` (the closed loop's case)."""
        n = len(positions)
        return cls(positions, valid, movement, link, reached_exit,
                   np.broadcast_to(np.array(list(state)), (n, len(state))),
                   approaching=approaching)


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
    foes: np.ndarray  # (B, 2, 20, 6) float32
    foe_mask: np.ndarray  # (B, 2) bool
    foe_step_mask: np.ndarray  # (B, 2, 20) bool
    approach: np.ndarray  # (B, 2, 2) float32
    approach_mask: np.ndarray  # (B, 2) bool

    @staticmethod
    def names() -> tuple[str, ...]:
        return _FEATURE_NAMES

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by name."""
        return {name: getattr(self, name) for name in _FEATURE_NAMES}


#: The feature arrays' names, in order (computed once: the loop asks at every plan).
_FEATURE_NAMES = tuple(f.name for f in fields(Features))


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
        "foes": ((N_FOES, HISTORY_STEPS, STEP_FEATURES), f32),
        "foe_mask": ((N_FOES,), b),
        "foe_step_mask": ((N_FOES, HISTORY_STEPS), b),
        "approach": ((N_APPROACH, APPROACH_FEATURES), f32),
        "approach_mask": ((N_APPROACH,), b),
    }


# --------------------------------------------------------------------------- the builder
# The kernels compile when first called in a process (about 2 s for these and the map's). They
# are not cached on disk: numba's cache would not notice a change in the other modules they
# use (the map's projections, STEP_LENGTH) and would run stale code.


#: An empty slot of the stream (:func:`_stream`: scene vehicles are 0.., approaching ones -1..).
_NONE = np.iinfo(np.int64).min


@numba.njit
def _rounded(x: float) -> float:
    """``np.round(x, GEOMETRY_DECIMALS)``, numpy's arithmetic: rint(x * 10^d) / 10^d."""
    scale = 10.0**GEOMETRY_DECIMALS
    return np.rint(x * scale) / scale


@numba.njit
def _kinematics(positions: np.ndarray, valid: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Absolute positions, causal velocities and accelerations over the history steps of every
    vehicle, (N, 20, 2) each: a velocity needs the position one step earlier, an acceleration
    two, else it is 0; a position not known is 0."""
    n = len(positions)
    xy = np.zeros((n, HISTORY_STEPS, 2))
    velocity = np.zeros((n, WINDOW - 1, 2))  # step k: from position k to k + 1
    acceleration = np.zeros((n, WINDOW - 2, 2))  # step k: from velocity k to k + 1
    for i in range(n):
        for k in range(WINDOW - 1):
            if valid[i, k + 1] and valid[i, k]:
                for c in range(2):
                    velocity[i, k, c] = (positions[i, k + 1, c] - positions[i, k, c]) / STEP_LENGTH
        for k in range(WINDOW - 2):
            if valid[i, k + 2] and valid[i, k + 1] and valid[i, k]:
                for c in range(2):
                    change = velocity[i, k + 1, c] - velocity[i, k, c]
                    acceleration[i, k, c] = change / STEP_LENGTH
        for t in range(HISTORY_STEPS):
            if valid[i, t + EXTRA_PAST]:
                xy[i, t, 0] = positions[i, t + EXTRA_PAST, 0]
                xy[i, t, 1] = positions[i, t + EXTRA_PAST, 1]
    return xy, velocity[:, EXTRA_PAST - 1:], acceleration[:, EXTRA_PAST - 2:]


@numba.njit
def _two_smallest(j: int, key: float, first: int, second: int, key_first: float,
                  key_second: float) -> tuple[int, int, float, float]:
    """The two vehicles with the smallest keys so far once j (with ``key``) is offered; ties
    keep the earlier one."""
    if key < key_first:
        return j, first, key, key_first
    if key < key_second:
        return first, j, key_first, key
    return first, second, key_first, key_second


@numba.njit
def _neighbours(a: int, candidates: np.ndarray, link: int, present: np.ndarray,
                current: np.ndarray, s: np.ndarray, offset: np.ndarray,
                half_width: float) -> tuple[int, int]:
    """The two nearest vehicles ahead of actor ``a`` in its lane (-1 for none), among
    ``candidates`` (vehicle indices in order; ties go to the earlier one).

    Vehicle j is ahead of actor i in its lane along its route when, on i's route centre line,
    j's projection lies beyond i's (0 < gap) and j's lateral offset is within half a lane width
    of i's own offset (the corridor of the lane i is in, parallel to its route: a vehicle still
    to change lanes follows the traffic of its current lane), and j is within the attention
    radius. Among those, the smallest gaps along the route win. Vehicles of crossing movements
    count while they are in that corridor: they are in front of i.
    """
    first, second, gap_first, gap_second = -1, -1, np.inf, np.inf
    for j in candidates:
        if j == a or not present[j]:
            continue
        gap = _rounded(s[j, link] - s[a, link])
        lateral = _rounded(abs(offset[j, link] - offset[a, link]))
        dist = _rounded(np.hypot(current[j, 0] - current[a, 0], current[j, 1] - current[a, 1]))
        if gap > 0.0 and lateral <= half_width and dist <= ATTENTION_RADIUS:
            first, second, gap_first, gap_second = _two_smallest(j, gap, first, second,
                                                                 gap_first, gap_second)
    return first, second


@numba.njit
def _foes(a: int, candidates: np.ndarray, link: np.ndarray, eligible: np.ndarray,
          current: np.ndarray, foe_links: np.ndarray) -> tuple[int, int]:
    """The two nearest foes of actor ``a`` (-1 for none) among ``candidates``: ``eligible``
    vehicles (present, on a link, not on their exit lane, not waiting behind their red) whose
    link is a foe of ``a``'s (``foe_links`` row), within the attention radius; ties go to the
    earlier one."""
    first, second, dist_first, dist_second = -1, -1, np.inf, np.inf
    for j in candidates:
        if j == a or not eligible[j] or not foe_links[link[j]]:
            continue
        dist = _rounded(np.hypot(current[j, 0] - current[a, 0], current[j, 1] - current[a, 1]))
        if dist <= ATTENTION_RADIUS:
            first, second, dist_first, dist_second = _two_smallest(j, dist, first, second,
                                                                   dist_first, dist_second)
    return first, second


@numba.njit
def _far_places(xy: np.ndarray, movement: np.ndarray, movement_links: np.ndarray,
                routes: tuple, stop_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The link of each approaching vehicle (the nearest centre line among its movement's
    links, as :meth:`.IntersectionMap.route_projection` picks it; -1 for an unknown movement)
    and its distance to that link's stop line along the link's route."""
    link = np.full(len(xy), -1, dtype=np.int64)
    distance = np.full(len(xy), np.inf)
    for k in range(len(xy)):
        if movement[k] < 0:
            continue
        best = np.inf
        for line in range(len(stop_s)):
            if not movement_links[movement[k], line]:
                continue
            s, offset, _, _ = project_point(xy[k, 0], xy[k, 1], line, routes)
            if _rounded(abs(offset)) < best:
                best, link[k], distance[k] = _rounded(abs(offset)), line, stop_s[line] - s
    return link, distance


@numba.njit
def _stream(a: int, candidates: np.ndarray, link: np.ndarray, approaching: np.ndarray,
            distance: np.ndarray, far: np.ndarray, far_link: np.ndarray,
            far_distance: np.ndarray, far_red: np.ndarray, foe_links: np.ndarray
            ) -> tuple[int, int, float, float]:
    """The two vehicles of actor ``a``'s stream nearest their stop lines (module docstring),
    with those distances: a scene vehicle as its index ``j`` (among ``candidates`` that are
    ``approaching``: eligible and before their line), a vehicle not yet in the study area as
    ``-1 - k`` (``k`` among ``far``), an empty slot as :data:`_NONE`; ties keep the earlier."""
    first, second, d_first, d_second = _NONE, _NONE, np.inf, np.inf
    for j in candidates:
        if j == a or not approaching[j] or not foe_links[link[j]]:
            continue
        d = _rounded(distance[j])
        if d <= APPROACH_RANGE:
            first, second, d_first, d_second = _two_smallest(j, d, first, second, d_first,
                                                             d_second)
    for k in far:
        if far_link[k] < 0 or far_red[k] or not foe_links[far_link[k]]:
            continue
        d = _rounded(far_distance[k])
        if 0.0 < d <= APPROACH_RANGE:
            first, second, d_first, d_second = _two_smallest(-1 - k, d, first, second, d_first,
                                                             d_second)
    return first, second, d_first, d_second


@numba.njit
def _fill_stream(b: int, slot: int, j: int, distance: float, velocity: np.ndarray,
                 far_speed: np.ndarray, approach: np.ndarray, approach_mask: np.ndarray) -> None:
    """Actor b's approach ``slot``: vehicle ``j`` of :func:`_stream` at ``distance`` from its
    stop line, with its speed (a scene vehicle's from its last step); an empty slot stays zero
    and masked."""
    if j == _NONE:
        return
    approach_mask[b, slot] = True
    approach[b, slot, 0] = distance
    if j >= 0:
        approach[b, slot, 1] = np.hypot(velocity[j, HISTORY_STEPS - 1, 0],
                                        velocity[j, HISTORY_STEPS - 1, 1])
    else:
        approach[b, slot, 1] = far_speed[-1 - j]


@numba.njit
def _fill_others(b: int, a: int, chosen: tuple[int, int], cx: float, cy: float,
                 xy: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray,
                 mask: np.ndarray, values: np.ndarray, slot_mask: np.ndarray,
                 step_mask: np.ndarray) -> None:
    """Actor b's (vehicle ``a``'s, at ``cx``, ``cy``) slots of other vehicles (neighbours or
    foes): positions relative to a's current one, velocity and acceleration relative to
    a's at the same step; an absent vehicle (-1) is all zero and masked."""
    for slot in range(len(chosen)):
        j = chosen[slot]
        has = j >= 0
        jj = j if has else 0
        slot_mask[b, slot] = has
        for t in range(HISTORY_STEPS):
            m = mask[jj, t] and has
            f = 1.0 if m else 0.0
            step_mask[b, slot, t] = m
            values[b, slot, t, 0] = (xy[jj, t, 0] - cx) * f
            values[b, slot, t, 1] = (xy[jj, t, 1] - cy) * f
            for c in range(2):
                values[b, slot, t, 2 + c] = (velocity[jj, t, c] - velocity[a, t, c]) * f
                values[b, slot, t, 4 + c] = (acceleration[jj, t, c] - acceleration[a, t, c]) * f


@numba.njit
def _build(positions: np.ndarray, valid: np.ndarray, link: np.ndarray, actors: np.ndarray,
           signal_class: np.ndarray, red: np.ndarray, on_route: np.ndarray,
           candidate_order: np.ndarray, candidate_start: np.ndarray,
           candidate_count: np.ndarray, routes: tuple, stop_lines: np.ndarray,
           origin: np.ndarray, half_width: float, foe_matrix: np.ndarray, stop_s: np.ndarray,
           far_link: np.ndarray, far_distance: np.ndarray, far_speed: np.ndarray,
           far_red: np.ndarray, far_order: np.ndarray, far_start: np.ndarray,
           far_count: np.ndarray, out: tuple) -> None:
    """Fill the feature arrays ``out`` (in :class:`Features` order) of every actor; actor b's
    neighbour and foe candidates are ``candidate_order[candidate_start[b]:][:candidate_count
    [b]]``, ``signal_class[b]`` its link's state class, -1 where none is shown; per vehicle,
    ``red``: its link shows r, ``on_route``: on a known link and not yet on its exit lane;
    ``stop_s``: each link's stop line along its route (:attr:`FeatureMap.stop_s`); the
    vehicles not yet in the study area by their link, distance to its stop line, speed and
    whether that link shows r (:func:`_far_places`), actor b's among them
    ``far_order[far_start[b]:][:far_count[b]]``."""
    (history, history_mask, neighbours, neighbour_mask, neighbour_step_mask, lanes, lane_mask,
     signal, signal_mask, position, foes, foe_mask, foe_step_mask, approach,
     approach_mask) = out
    n_links = len(routes[-1])
    xy, velocity, acceleration = _kinematics(positions, valid)
    mask = valid[:, EXTRA_PAST:]
    present = valid[:, -1]
    current = positions[:, -1]
    s = np.empty((len(positions), n_links))
    offset = np.empty((len(positions), n_links))
    for i in range(len(positions)):
        for line in range(n_links):
            s[i, line], offset[i, line], _, _ = project_point(current[i, 0], current[i, 1], line,
                                                              routes)
    past_line = np.zeros(len(positions), dtype=np.bool_)
    to_line = np.full(len(positions), np.inf)  # distance to the own stop line along the route
    for j in range(len(positions)):
        if on_route[j]:
            past_line[j] = s[j, link[j]] >= stop_s[link[j]]
            to_line[j] = stop_s[link[j]] - s[j, link[j]]
    # A foe still before its stop line at red waits there: it is no foe of anyone yet.
    eligible = present & on_route & ~(red & ~past_line)
    approaching = eligible & ~past_line
    points = np.empty((N_POLYLINES * VECTORS_PER_POLYLINE + 1, 2))
    for b in range(len(actors)):
        a = actors[b]
        la = link[a]
        known = la >= 0
        la0 = la if known else 0  # any link for the arithmetic; masked where unknown
        kf = 1.0 if known else 0.0
        cx, cy = current[a, 0], current[a, 1]
        for t in range(HISTORY_STEPS):
            f = 1.0 if mask[a, t] else 0.0
            history_mask[b, t] = mask[a, t]
            history[b, t, 0] = (xy[a, t, 0] - cx) * f
            history[b, t, 1] = (xy[a, t, 1] - cy) * f
            for c in range(2):
                history[b, t, 2 + c] = velocity[a, t, c] * f
                history[b, t, 4 + c] = acceleration[a, t, c] * f

        nearest, nearest_foes = (-1, -1), (-1, -1)
        if known:
            lo = candidate_start[b]
            candidates = candidate_order[lo:lo + candidate_count[b]]
            nearest = _neighbours(a, candidates, la, present, current, s, offset, half_width)
            if on_route[a] and (signal_class[b] == PERMISSIVE_CLASS or past_line[a]):
                nearest_foes = _foes(a, candidates, link, eligible, current, foe_matrix[la])
                far = far_order[far_start[b]:far_start[b] + far_count[b]]
                first, second, d_first, d_second = _stream(
                    a, candidates, link, approaching, to_line, far, far_link, far_distance,
                    far_red, foe_matrix[la])
                _fill_stream(b, 0, first, d_first, velocity, far_speed, approach, approach_mask)
                _fill_stream(b, 1, second, d_second, velocity, far_speed, approach,
                             approach_mask)
        _fill_others(b, a, nearest, cx, cy, xy, velocity, acceleration, mask, neighbours,
                     neighbour_mask, neighbour_step_mask)
        _fill_others(b, a, nearest_foes, cx, cy, xy, velocity, acceleration, mask, foes, foe_mask,
                     foe_step_mask)

        base = s[a, la0]
        for k in range(len(points)):
            points[k, 0], points[k, 1] = point_along(la0, base + VECTOR_LENGTH * k, routes)
        for k in range(len(points) - 1):
            vx, vy = points[k + 1, 0] - points[k, 0], points[k + 1, 1] - points[k, 1]
            length = np.hypot(vx, vy)
            norm = length if length > 0 else 1.0  # a zero vector stays zero
            row = lanes[b, k // VECTORS_PER_POLYLINE, k % VECTORS_PER_POLYLINE]
            row[0], row[1] = (points[k, 0] - cx) * kf, (points[k, 1] - cy) * kf
            row[2], row[3], row[4] = length * kf, vy / norm * kf, vx / norm * kf
        lane_mask[b, :] = known

        for end in range(2):  # left, right end of the stop line
            signal[b, 2 * end] = (stop_lines[la0, end, 0] - cx) * kf
            signal[b, 2 * end + 1] = (stop_lines[la0, end, 1] - cy) * kf
        for c in range(len(SIGNAL_CLASSES)):
            signal[b, 4 + c] = 1.0 if signal_class[b] == c else 0.0
        signal_mask[b] = known

        # Heading: the last step longer than HEADING_MIN_STEP, else the route's direction.
        dx, dy = 0.0, 0.0
        moved = False
        for k in range(WINDOW - 2, -1, -1):
            if valid[a, k + 1] and valid[a, k]:
                sx = positions[a, k + 1, 0] - positions[a, k, 0]
                sy = positions[a, k + 1, 1] - positions[a, k, 1]
                if _rounded(np.hypot(sx, sy)) > HEADING_MIN_STEP:
                    dx, dy, moved = sx, sy, True
                    break
        if not moved and known:
            dx, dy = points[1, 0] - points[0, 0], points[1, 1] - points[0, 1]
        norm = np.hypot(dx, dy)
        norm = norm if norm > 0 else 1.0
        position[b, 0], position[b, 1] = cx - origin[0], cy - origin[1]
        position[b, 2], position[b, 3] = dx / norm, dy / norm


def _signal_class(chars: np.ndarray) -> np.ndarray:
    """Index into :data:`SIGNAL_CLASSES` of each state character; ValueError for any other."""
    chars = np.asarray(chars)
    if chars.dtype != np.dtype("<U1"):
        text = chars.astype(str)
        if (np.char.str_len(text) != 1).any():
            raise ValueError("signal states must be single characters, one per link")
        chars = text.astype("<U1")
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

    One compiled pass over the actors (numba; the scene's every vehicle is projected onto every
    route first), the same arithmetic for one live scene and for the stacked scenes of a
    Recording. Every vehicle of the scene may be a neighbour; actors must be present at t.
    """
    positions = np.ascontiguousarray(scene.positions, dtype=np.float64)
    valid = np.ascontiguousarray(scene.valid, dtype=bool)
    n = len(positions)
    if positions.shape != (n, WINDOW, 2) or valid.shape != (n, WINDOW):
        raise ValueError(f"scene positions {positions.shape} / valid {valid.shape}: expected "
                         f"({n}, {WINDOW}, 2) / ({n}, {WINDOW})")
    actors = np.arange(n) if actors is None else np.asarray(actors, dtype=np.int64)
    if not valid[actors, -1].all():
        raise ValueError("an actor has no position at t")
    if not np.isfinite(positions[valid]).all():
        raise ValueError("a position marked valid is not finite")
    link = np.ascontiguousarray(scene.link, dtype=np.int64)
    if link.shape != (n,) or ((link < -1) | (link >= fmap.n_links)).any():
        raise ValueError(f"scene links must be one per vehicle, -1 (unknown) or below "
                         f"{fmap.n_links}")
    la = link[actors]
    b = len(actors)
    on_route = (link >= 0) & ~np.asarray(scene.reached_exit, dtype=bool)
    shown = on_route[actors]
    signal_class = np.full(b, -1, dtype=np.int64)
    if shown.any():
        signal_class[shown] = _signal_class(np.asarray(scene.signal)[actors[shown], la[shown]])
    red = np.zeros(n, dtype=bool)
    red[on_route] = np.asarray(scene.signal)[on_route, link[on_route]] == "r"
    if scene.scene is None:  # one scene (the closed loop): every vehicle is a candidate
        order = np.arange(n)
        start, count = np.zeros(b, dtype=np.int64), np.full(b, n, dtype=np.int64)
    else:  # the candidates of each actor are the vehicles of its scene, in index order
        scene_id = np.asarray(scene.scene)
        order = np.argsort(scene_id, kind="stable")
        ids, first, counts = np.unique(scene_id[order], return_index=True, return_counts=True)
        group = np.searchsorted(ids, scene_id[actors])
        start, count = first[group].astype(np.int64), counts[group].astype(np.int64)
    far = _far_arrays(fmap, scene, actors)
    out = Features(**{name: np.zeros((b, *shape), dtype)
                      for name, (shape, dtype) in feature_shapes().items()})
    _build(positions, valid, link, actors, signal_class, red, on_route, order, start, count,
           fmap.route_set.arrays, fmap.stop_lines, fmap.origin, fmap.lane_half_width,
           np.ascontiguousarray(fmap.foes, dtype=bool), fmap.stop_s, *far,
           tuple(out.arrays().values()))
    return out


def _far_arrays(fmap: FeatureMap, scene: Scene, actors: np.ndarray) -> tuple[np.ndarray, ...]:
    """The scene's approaching vehicles as :func:`_build` takes them: link, distance to its
    stop line, speed, whether the link shows r, then each actor's among them (order, start,
    count: those of its own scene)."""
    b = len(actors)
    far = scene.approaching
    if far is None or len(far.xy) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return (empty, np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool), empty,
                np.zeros(b, dtype=np.int64), np.zeros(b, dtype=np.int64))
    xy = np.ascontiguousarray(far.xy, dtype=np.float64)
    m = len(xy)
    speed = np.ascontiguousarray(far.speed, dtype=np.float64)
    movement = np.ascontiguousarray(far.movement, dtype=np.int64)
    n_movements = len(fmap.movement_links)
    if (xy.shape != (m, 2) or speed.shape != (m,) or movement.shape != (m,)
            or ((movement < -1) | (movement >= n_movements)).any()):
        raise ValueError(f"approaching vehicles: positions (M, 2), speeds (M,) and movement "
                         f"codes (M,) from -1 to {n_movements - 1}, one each")
    if not (np.isfinite(xy).all() and np.isfinite(speed).all()):
        raise ValueError("an approaching vehicle's position or speed is not finite")
    link, distance = _far_places(xy, movement, np.ascontiguousarray(fmap.movement_links),
                                 fmap.route_set.arrays, fmap.stop_s)
    red = np.zeros(m, dtype=bool)
    placed = link >= 0
    red[placed] = np.asarray(far.signal)[placed.nonzero()[0], link[placed]] == "r"
    if scene.scene is None or far.scene is None:
        if (scene.scene is None) != (far.scene is None):
            raise ValueError("stacked scenes need their approaching vehicles' scene ids too")
        return (link, distance, speed, red, np.arange(m), np.zeros(b, dtype=np.int64),
                np.full(b, m, dtype=np.int64))
    far_scene = np.asarray(far.scene)
    order = np.argsort(far_scene, kind="stable")
    sorted_ids = far_scene[order]
    own = np.asarray(scene.scene)[actors]
    lo = np.searchsorted(sorted_ids, own, side="left")
    hi = np.searchsorted(sorted_ids, own, side="right")
    return (link, distance, speed, red, order.astype(np.int64), lo.astype(np.int64),
            (hi - lo).astype(np.int64))


def future_targets(current: np.ndarray, future: np.ndarray) -> np.ndarray:
    """Training targets (B, 20, 2) float32: the next 20 positions relative to the current one."""
    return (np.asarray(future) - np.asarray(current)[:, None]).astype(np.float32)
