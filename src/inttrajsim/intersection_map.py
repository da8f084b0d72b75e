"""The IntersectionMap: everything the features, the closed loop and the metrics know of the road.

Built from the compiled SUMO network with sumolib (docs/DESIGN.md section 2): lane centre lines,
approach-lane labels (EBL, EBT, ...), stop lines, the junction polygon, the exit boundaries of
the study area, the signal link of every lane-to-exit connection and the centre line of every
movement's route. Map matching is pure geometry on these shapes (compiled loops), so it works the
same for SUMO's positions and for positions a model invents.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numba
import numpy as np
import pandas as pd
import sumolib
from matplotlib.path import Path as MplPath

from .geometry import Polyline, PolylineSet, finite_points, first_crossing, project_point
from .scenario import TLS_ID, compile_network

#: Half-width (m) of the study area, the square around the junction centre in which vehicles are
#: recorded and, in the closed loop, driven by a model (docs/DESIGN.md section 3).
STUDY_HALF_WIDTH = 60.0
#: Map matching: a position farther than half a lane width from every lane centre line is off-lane.
#: Headings only break ties between internal (junction) lanes, which overlap where movements cross;
#: this is the cost in metres of one radian of heading difference among them. On the legs lanes
#: never overlap and the nearest centre line decides, so a reversing vehicle (whose heading flips)
#: stays on its lane.
INTERNAL_HEADING_WEIGHT = 2.0

APPROACHES = ("EB", "WB", "NB", "SB")
MANEUVERS = ("L", "T", "R")
_MANEUVER_OF_DIR = {"l": "L", "s": "T", "r": "R"}


def _direction_name(vector: np.ndarray) -> str:
    """EB/NB/WB/SB for the compass direction nearest to ``vector`` (x east, y north)."""
    angle = np.degrees(np.arctan2(vector[1], vector[0])) % 360.0
    return ("EB", "NB", "WB", "SB")[int(((angle + 45.0) % 360.0) // 90.0)]


@numba.njit
def _nearest_lanes(xy: np.ndarray, heading: np.ndarray, use_heading: bool, codes: np.ndarray,
                   matcher: tuple) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`IntersectionMap.nearest_lane` of every row: numpy's arithmetic, first minima."""
    seg_a, seg_d, seg_len2, seg_lane, seg_heading, leg_allowed, junction_allowed, half = matcher
    lane = np.empty(len(xy), dtype=np.int64)
    distance = np.empty(len(xy))
    for i in range(len(xy)):
        code = codes[i]  # -1 (unknown) is the tables' last row
        # Nearest leg lane by distance; nearest junction lane by distance plus heading
        # penalty; the junction lane wins only if it is also the nearer of the two, so the
        # penalty never moves a position off the lane it lies on.
        leg_best, j_leg, junction_best, j_junction = np.inf, 0, np.inf, 0
        dist_junction = dist_leg = 0.0
        for k in range(len(seg_a)):
            dx, dy = seg_d[k, 0], seg_d[k, 1]
            rel_x, rel_y = xy[i, 0] - seg_a[k, 0], xy[i, 1] - seg_a[k, 1]
            t = min(max((rel_x * dx + rel_y * dy) / seg_len2[k], 0.0), 1.0)
            d = np.sqrt((rel_x - t * dx)**2 + (rel_y - t * dy)**2)
            if k == 0:
                dist_junction = dist_leg = d  # argmin's answer when nothing is allowed
            if leg_allowed[code, k] and d < leg_best:
                leg_best, j_leg, dist_leg = d, k, d
            if not junction_allowed[code, k]:
                continue  # its cost would be infinite (with any heading penalty): never nearest
            cost = d
            if use_heading:  # np.remainder's arithmetic: fmod, then into [0, 2 pi)
                turn = np.fmod(heading[i] - seg_heading[k] + np.pi, 2.0 * np.pi)
                if turn < 0.0:
                    turn += 2.0 * np.pi
                cost += INTERNAL_HEADING_WEIGHT * abs(turn - np.pi)
            if cost < junction_best:
                junction_best, j_junction, dist_junction = cost, k, d
        if dist_junction < leg_best:
            j, distance[i] = j_junction, dist_junction
        else:
            j, distance[i] = j_leg, dist_leg
        lane[i] = -1 if distance[i] > half[seg_lane[j]] else seg_lane[j]
    return lane, distance


@numba.njit
def _placements(xy: np.ndarray, codes: np.ndarray, matcher: tuple, lines: tuple,
                of_movement: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`IntersectionMap.placements`: the distance of :meth:`IntersectionMap.nearest_lane`
    (no heading, movement unknown) and the arc length of :meth:`IntersectionMap.route_position`
    of every row, the same arithmetic as theirs (the same kernels, first minima)."""
    seg_a, seg_d, seg_len2 = matcher[:3]
    n = len(xy)
    distance, along = np.empty(n), np.empty(n)
    for i in range(n):
        # With no heading and every lane allowed, nearest_lane's distance is the smallest
        # distance to any segment: the square root of the smallest square (sqrt is monotonic
        # and correctly rounded), the squares computed as there.
        nearest = np.inf
        for k in range(len(seg_a)):
            dx, dy = seg_d[k, 0], seg_d[k, 1]
            rel_x, rel_y = xy[i, 0] - seg_a[k, 0], xy[i, 1] - seg_a[k, 1]
            t = min(max((rel_x * dx + rel_y * dy) / seg_len2[k], 0.0), 1.0)
            nearest = min(nearest, (rel_x - t * dx)**2 + (rel_y - t * dy)**2)
        distance[i] = np.sqrt(nearest)
        # The route position: the first of the movement's own links with the smallest
        # offset (the others are infinitely far in route_projection's argmin).
        best, s_best = np.inf, 0.0
        for line in range(of_movement.shape[1]):
            if of_movement[codes[i], line]:
                s, offset, _, _ = project_point(xy[i, 0], xy[i, 1], line, lines)
                if abs(offset) < best:
                    best, s_best = abs(offset), s
        along[i] = s_best
    return distance, along


@numba.njit
def _lane_kinds(xy: np.ndarray, heading: np.ndarray, codes: np.ndarray, matcher: tuple,
                lane_kind: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`IntersectionMap.nearest_lane`'s lane of every row (with headings), and where its
    lane is an approach or exit lane (kinds 0, 2 of ``lane_kind``, by lane index, off-lane
    last) and the position lies in the junction polygon's bounding ``box`` (x0, y0, x1, y1):
    the rows whose junction test can matter."""
    lane, _ = _nearest_lanes(xy, heading, True, codes, matcher)
    maybe = np.zeros(len(xy), dtype=np.bool_)
    for i in range(len(xy)):
        kind = lane_kind[lane[i]]
        maybe[i] = ((kind == 0 or kind == 2) and box[0] <= xy[i, 0] <= box[2]
                    and box[1] <= xy[i, 1] <= box[3])
    return lane, maybe


@dataclass(frozen=True)
class Lane:
    """One SUMO lane. ``kind`` is approach (into the junction), exit (out of it) or internal."""

    id: str
    edge_id: str
    index: int
    kind: str
    width: float
    speed: float
    centre_line: Polyline = field(repr=False)
    label: str = ""  # approach lanes only: EBL, EBT, EBTR, WBL, WBT, WBTR, NBL, NBTR


@dataclass(frozen=True)
class Link:
    """One signal link: a connection from an approach lane through the junction to an exit lane.

    ``lanes`` is the lane sequence a vehicle drives (approach, internal lanes, exit) and
    ``centre_line`` their concatenated centre lines.
    """

    index: int
    approach: str
    maneuver: str
    from_lane: str
    to_lane: str
    via: tuple[str, ...]
    centre_line: Polyline = field(repr=False)

    @property
    def lanes(self) -> tuple[str, ...]:
        return (self.from_lane, *self.via, self.to_lane)


@dataclass(frozen=True)
class LaneMatch:
    """Result of :meth:`IntersectionMap.match`, one entry per position."""

    lane_index: np.ndarray  # index into IntersectionMap.lane_ids, -1 off-lane
    lane_id: np.ndarray  # object array of str, "" off-lane
    distance: np.ndarray  # distance (m) to the matched lane's centre line
    in_junction: np.ndarray  # bool: inside the junction polygon


class IntersectionMap:
    """The digital map of the intersection, derived from the compiled network."""

    def __init__(self, net_file: str | Path | None = None) -> None:
        self.net_file = Path(net_file) if net_file else compile_network()
        net = sumolib.net.readNet(str(self.net_file), withInternal=True)
        node = net.getNode(TLS_ID)
        self.junction_polygon = np.asarray(node.getShape(), dtype=np.float64)
        self._junction_path = MplPath(np.vstack([self.junction_polygon,
                                                 self.junction_polygon[:1]]), closed=True)
        #: The junction polygon's bounding box (x0, y0, x1, y1): no point outside it is in it.
        self._junction_box = np.r_[self.junction_polygon.min(axis=0),
                                   self.junction_polygon.max(axis=0)]

        lanes: dict[str, Lane] = {}
        links: list[Link] = []
        connections: dict[int, object] = {}  # signal link index -> sumolib connection
        turn_speeds: dict[int, float] = {}  # signal link index -> slowest junction lane (m/s)
        for edge in net.getEdges(withInternal=True):
            internal = edge.getFunction() == "internal"
            kind = ("internal" if internal else
                    "approach" if edge.getToNode().getID() == TLS_ID else "exit")
            for lane in edge.getLanes():
                lanes[lane.getID()] = Lane(
                    id=lane.getID(), edge_id=edge.getID(), index=lane.getIndex(), kind=kind,
                    width=lane.getWidth(), speed=lane.getSpeed(),
                    centre_line=Polyline(np.asarray(lane.getShape())))
                if kind != "approach":
                    continue
                for conn in lane.getOutgoing():
                    via: list[str] = []
                    via_id = conn.getViaLaneID()
                    while via_id:  # left turns wait on a second internal lane
                        via.append(via_id)
                        nxt = [c for c in net.getLane(via_id).getOutgoing()
                               if c.getToLane().getID() == conn.getToLane().getID()]
                        via_id = nxt[0].getViaLaneID() if nxt else ""
                    shape = [pt for lid in (lane.getID(), *via, conn.getToLane().getID())
                             for pt in net.getLane(lid).getShape()]
                    connections[conn.getTLLinkIndex()] = conn
                    turn_speeds[conn.getTLLinkIndex()] = min(
                        net.getLane(lid).getSpeed() for lid in (*via, conn.getToLane().getID()))
                    links.append(Link(
                        index=conn.getTLLinkIndex(),
                        approach=self._approach_of(lane),
                        maneuver=_MANEUVER_OF_DIR[conn.getDirection()],
                        from_lane=lane.getID(), to_lane=conn.getToLane().getID(),
                        via=tuple(via), centre_line=Polyline(np.asarray(shape))))
        links.sort(key=lambda link: link.index)
        if [link.index for link in links] != list(range(len(links))):
            raise ValueError(f"{self.net_file}: signal link indices are not 0..n-1")
        self.links: tuple[Link, ...] = tuple(links)

        # Approach-lane labels come from the maneuvers the lane's connections serve.
        for lane_id, lane in list(lanes.items()):
            if lane.kind == "approach":
                served = {link.maneuver for link in links if link.from_lane == lane_id}
                label = self._approach_of_id(lane_id, links) + "".join(
                    m for m in MANEUVERS if m in served)
                lanes[lane_id] = Lane(**{**lane.__dict__, "label": label})
        self.lanes: dict[str, Lane] = lanes
        self.lane_ids: tuple[str, ...] = tuple(lanes)
        self.approach_lanes: dict[str, str] = {
            lane.label: lane.id for lane in lanes.values() if lane.kind == "approach"}

        self.movements: dict[tuple[str, str], tuple[int, ...]] = {}
        self._movement_of_edges: dict[tuple[str, str], tuple[str, str]] = {}
        for link in links:
            key = (link.approach, link.maneuver)
            self.movements[key] = self.movements.get(key, ()) + (link.index,)
            edges = (lanes[link.from_lane].edge_id, lanes[link.to_lane].edge_id)
            self._movement_of_edges[edges] = key
        self.movement_keys: tuple[tuple[str, str], ...] = tuple(sorted(self.movements))

        #: foes[i, j]: links i and j cross or merge in the junction (netconvert's foe matrix).
        self.foes = np.array([[node.areFoes(i, j) for j in range(len(links))]
                              for i in range(len(links))], dtype=bool)
        #: yields_to[i, j]: link i gives way to link j where both may go (netconvert's response
        #: matrix: j prohibits i), e.g. a permissive left to the oncoming through traffic.
        self.yields_to = np.array([[node.forbids(connections[j], connections[i])
                                    for j in range(len(links))] for i in range(len(links))],
                                  dtype=bool)
        #: The speed limit (m/s) of each link's slowest lane beyond the stop line (netconvert's
        #: speed for the turn's radius).
        self.turn_speeds = np.array([turn_speeds[i] for i in range(len(links))])
        self.stop_lines: dict[str, np.ndarray] = {
            lane_id: self._stop_line(lane) for lane_id, lane in lanes.items()
            if lane.kind == "approach"}
        self.exit_boundaries: dict[str, np.ndarray] = self._exit_boundaries()
        self._build_matcher()

    # ------------------------------------------------------------------ construction helpers

    @staticmethod
    def _approach_of(lane) -> str:
        shape = np.asarray(lane.getShape())
        return _direction_name(shape[-1] - shape[-2])

    @staticmethod
    def _approach_of_id(lane_id: str, links: list[Link]) -> str:
        return next(link.approach for link in links if link.from_lane == lane_id)

    @staticmethod
    def _stop_line(lane: Lane) -> np.ndarray:
        """Both ends of the stop line at the end of an approach lane: rows (left end, right end)."""
        pts = lane.centre_line.points
        end, u = pts[-1], (pts[-1] - pts[-2]) / np.linalg.norm(pts[-1] - pts[-2])
        left = np.array([-u[1], u[0]])
        return np.stack([end + left * lane.width / 2, end - left * lane.width / 2])

    def _exit_boundaries(self) -> dict[str, np.ndarray]:
        """Per exit edge, the segment where its lanes leave the study square (rows: two ends)."""
        out: dict[str, np.ndarray] = {}
        for edge_id in sorted({lane.edge_id for lane in self.lanes.values() if lane.kind == "exit"}):
            ends = []
            for lane in (l for l in self.lanes.values() if l.edge_id == edge_id):
                line = lane.centre_line
                outside = np.flatnonzero(~self.in_study_area(line.points))
                if not len(outside) or outside[0] == 0:
                    raise ValueError(f"exit lane {lane.id} does not start inside the study area")
                lo, hi = line.cumulative[outside[0] - 1], line.cumulative[outside[0]]
                for _ in range(60):  # bisection to the crossing of the study square
                    mid = (lo + hi) / 2
                    lo, hi = (mid, hi) if self.in_study_area(line.point_at(mid))[0] else (lo, mid)
                k = outside[0]
                u = line.points[k] - line.points[k - 1]
                u /= np.linalg.norm(u)
                left = np.array([-u[1], u[0]])
                crossing = line.point_at(lo)
                ends += [crossing + left * lane.width / 2, crossing - left * lane.width / 2]
            ends_arr = np.asarray(ends)
            # The boundary spans the outermost lane edges: the two ends farthest apart.
            d = np.linalg.norm(ends_arr[:, None] - ends_arr[None], axis=-1)
            i, j = np.unravel_index(np.argmax(d), d.shape)
            out[edge_id] = ends_arr[[i, j]]
        return out

    def _build_matcher(self) -> None:
        seg_a, seg_d, seg_lane = [], [], []
        for k, lane_id in enumerate(self.lane_ids):
            line = self.lanes[lane_id].centre_line
            seg_a.append(line.points[:-1])
            seg_d.append(np.diff(line.points, axis=0))
            seg_lane.append(np.full(len(line.points) - 1, k))
        self._seg_a = np.concatenate(seg_a)
        self._seg_d = np.concatenate(seg_d)
        self._seg_len2 = (self._seg_d**2).sum(-1)
        self._seg_lane = np.concatenate(seg_lane)
        self._seg_heading = np.arctan2(self._seg_d[:, 1], self._seg_d[:, 0])
        internal = np.array([self.lanes[i].kind == "internal" for i in self.lane_ids])
        self._seg_internal = internal[self._seg_lane]
        self._lane_half_width = np.array([self.lanes[i].width / 2 for i in self.lane_ids])
        # allowed[code, segment]: a vehicle of a known movement only matches its own internal
        # lanes (they overlap those of other movements); the last row is "movement unknown".
        allowed = np.ones((len(self.movement_keys) + 1, len(self._seg_lane)), dtype=bool)
        for code, key in enumerate(self.movement_keys):
            own = {lid for i in self.movements[key] for lid in self.links[i].via}
            own_lane = np.array([lid in own for lid in self.lane_ids])
            allowed[code] = ~self._seg_internal | own_lane[self._seg_lane]
        # Per movement code: the segments that may match as leg lanes and as junction lanes.
        self._matcher = (self._seg_a, self._seg_d, self._seg_len2, self._seg_lane,
                         self._seg_heading, allowed & ~self._seg_internal,
                         allowed & self._seg_internal, self._lane_half_width)

    # ------------------------------------------------------------------ queries

    @property
    def n_links(self) -> int:
        return len(self.links)

    def movement_of_route(self, edges: tuple[str, ...] | list[str]) -> tuple[str, str]:
        """(approach, maneuver) of a route given as its SUMO edges, e.g. ``('EB', 'L')``."""
        key = (edges[0], edges[-1])
        try:
            return self._movement_of_edges[key]
        except KeyError:
            raise ValueError(f"route {edges} is none of the map's nine movements") from None

    def movement_code(self, approach: np.ndarray, maneuver: np.ndarray) -> np.ndarray:
        """Index into :attr:`movement_keys` of each (approach, maneuver); -1 where unknown."""
        keys = pd.Index([f"{a} {m}" for a, m in self.movement_keys])
        rows = pd.Series(approach, dtype=object) + " " + pd.Series(maneuver, dtype=object)
        return keys.get_indexer(rows.to_numpy()).astype(np.int64)

    def lane_index_of(self, lane_ids: np.ndarray) -> np.ndarray:
        """Index into :attr:`lane_ids` of each lane id; -1 for "" (off-lane) or unknown ids."""
        return pd.Index(self.lane_ids).get_indexer(np.asarray(lane_ids, dtype=object)).astype(
            np.int64)

    def in_study_area(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.max(np.abs(xy), axis=1) <= STUDY_HALF_WIDTH

    def in_junction(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return self._junction_path.contains_points(xy)

    def match(self, xy: np.ndarray, heading: np.ndarray | None = None,
              movement: np.ndarray | None = None) -> LaneMatch:
        """Map-match positions (n, 2) to lanes.

        ``heading`` (radians, math convention) breaks ties between overlapping junction lanes;
        ``movement`` (codes from :meth:`movement_code`, -1 unknown) restricts junction lanes to
        those of the vehicle's own movement. Approach and exit lanes are always candidates, so a
        vehicle that drifts into the next lane is matched to that lane.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        lane_index, distance = self.nearest_lane(xy, heading, movement)
        return LaneMatch(lane_index=lane_index, lane_id=self._lane_id_or_off[lane_index],
                         distance=distance, in_junction=self.in_junction(xy))

    def nearest_lane(self, xy: np.ndarray, heading: np.ndarray | None = None,
                     movement: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The lane index (-1 off-lane) and the distance of :meth:`match`, without the lane ids
        and the junction test (the closed loop's placements need no more)."""
        xy = finite_points(xy)
        codes = (np.full(len(xy), -1, dtype=np.int64) if movement is None
                 else np.ascontiguousarray(movement, dtype=np.int64))
        if codes.shape != (len(xy),) or ((codes < -1) | (codes >= len(self.movement_keys))).any():
            raise ValueError(f"movement codes must be one per position, -1 or below "
                             f"{len(self.movement_keys)} (IntersectionMap.movement_code)")
        headings = (np.zeros(len(xy)) if heading is None
                    else np.ascontiguousarray(heading, dtype=np.float64))
        return _nearest_lanes(xy, headings, heading is not None, codes, self._matcher)

    @cached_property
    def _movement_links(self) -> tuple[PolylineSet, np.ndarray]:
        """Every link's centre line (approach lane, junction lanes, exit lane), and
        ``of_movement[code, link]``: the link belongs to movement ``code``."""
        lines = PolylineSet(tuple(link.centre_line for link in self.links))
        of_movement = np.zeros((len(self.movement_keys), len(self.links)), dtype=bool)
        for code, key in enumerate(self.movement_keys):
            of_movement[code, list(self.movements[key])] = True
        return lines, of_movement

    @cached_property
    def conflicts(self) -> np.ndarray:
        """Where the centre lines of two foe links (:attr:`foes`) first meet: rows (link i,
        link j, arc length along i, arc length along j), m from the start of each link's
        approach lane, for every ordered pair of foes whose centre lines meet (a crossing, or
        the start of a merge into one exit lane); sorted by i, then by the arc along i."""
        rows = []
        for i, j in zip(*np.nonzero(self.foes)):
            met = first_crossing(self.links[i].centre_line, self.links[j].centre_line)
            if met is not None:
                rows.append((float(i), float(j), *met))
        table = np.array(rows, dtype=np.float64).reshape(-1, 4)
        return table[np.lexsort((table[:, 2], table[:, 0]))]

    @cached_property
    def link_lines(self) -> PolylineSet:
        """Every link's centre line, in link order (:func:`.geometry.project_point` works on
        its ``arrays``)."""
        return self._movement_links[0]

    def route_projection(self, xy: np.ndarray, movement: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Arc length (m) of each position (n, 2) along its own route, and the route's unit
        direction (n, 2) there: on the nearest centre line of the links of its movement
        (``movement``: known codes of :meth:`movement_code`), the arc length from the start of
        that link's approach lane."""
        xy = finite_points(xy)
        codes = np.asarray(movement, dtype=np.int64)
        if codes.shape != (len(xy),) or ((codes < 0) | (codes >= len(self.movement_keys))).any():
            raise ValueError("route_projection needs one known movement code per position")
        lines, of_movement = self._movement_links
        s, offset, tangent = lines.project(xy)
        nearest = np.where(of_movement[codes], np.abs(offset), np.inf).argmin(axis=1)
        rows = np.arange(len(xy))
        return s[rows, nearest], tangent[rows, nearest]

    def route_position(self, xy: np.ndarray, movement: np.ndarray) -> np.ndarray:
        """The arc length of :meth:`route_projection`."""
        return self.route_projection(xy, movement)[0]


    def placements(self, xy: np.ndarray, movement: np.ndarray, checked: bool = False
                   ) -> tuple[np.ndarray, np.ndarray]:
        """The closed loop's two questions about the positions it places, in one compiled pass:
        the distance to the nearest lane centre line (``nearest_lane(xy)[1]``) and the arc
        length along each vehicle's own route (``route_position(xy, movement)``), the same
        numbers as those two give. ``checked``: the caller vouches for its input (finite
        float64 positions (n, 2), contiguous, one known int64 movement code each), which is then
        not checked again (the loop's every step)."""
        if not checked:
            xy = finite_points(xy)
            movement = np.asarray(movement, dtype=np.int64)
            if movement.shape != (len(xy),) or ((movement < 0)
                                                | (movement >= len(self.movement_keys))).any():
                raise ValueError("placements needs one known movement code per position")
        lines, of_movement = self._movement_links
        return _placements(xy, movement, self._matcher, lines.arrays, of_movement)

    @cached_property
    def _lane_id_or_off(self) -> np.ndarray:
        """The lane ids as an object array, "" (off-lane) at index -1."""
        return np.array([*self.lane_ids, ""], dtype=object)

    @cached_property
    def approach_link_table(self) -> np.ndarray:
        """``table[lane_index, maneuver_index]``: the link a vehicle of that maneuver on that lane
        is bound for; -1 for lanes that lead to no link (exit lanes, off-lane).

        On an approach lane that does not serve the maneuver (a vehicle still to change lanes)
        it is the link of the nearest lane of the approach that does. On an internal lane it is
        the link the lane belongs to, whatever the maneuver.
        """
        table = np.full((len(self.lane_ids) + 1, len(MANEUVERS)), -1, dtype=np.int64)
        for k, lane_id in enumerate(self.lane_ids):
            lane = self.lanes[lane_id]
            if lane.kind == "internal":
                table[k, :] = next(link.index for link in self.links if lane_id in link.via)
            elif lane.kind == "approach":
                for m, maneuver in enumerate(MANEUVERS):
                    candidates = [link for link in self.links if link.maneuver == maneuver
                                  and self.lanes[link.from_lane].edge_id == lane.edge_id]
                    if candidates:
                        best = min(candidates, key=lambda link: (
                            abs(self.lanes[link.from_lane].index - lane.index), link.index))
                        table[k, m] = best.index
        return table
