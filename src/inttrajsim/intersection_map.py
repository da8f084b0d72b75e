"""The IntersectionMap: everything the features, the closed loop and the metrics know of the road.

Built from the compiled SUMO network with sumolib (DESIGN.md section 2): lane centre lines,
approach-lane labels (EBL, EBT, ...), stop lines, the junction polygon, the exit boundaries of
the study area, the signal link of every lane-to-exit connection and the centre line of every
movement's route. Map matching is pure geometry on these shapes, vectorized, so it works the
same for SUMO's positions and for positions a model invents.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
import sumolib
from matplotlib.path import Path as MplPath

from .scenario import TLS_ID, compile_network

#: Half-width (m) of the study area, the square around the junction centre in which vehicles are
#: recorded and, in the closed loop, driven by a model (DESIGN.md section 3).
STUDY_HALF_WIDTH = 60.0
#: Map matching: a position farther than half a lane width from every lane centre line is off-lane.
#: Headings only break ties between internal (junction) lanes, which overlap where movements cross;
#: this is the cost in metres of one radian of heading difference among them. On the legs lanes
#: never overlap and the nearest centre line decides, so a reversing vehicle (whose heading flips)
#: stays on its lane.
INTERNAL_HEADING_WEIGHT = 2.0
#: Rows per block in vectorized map matching (bounds the point x segment temporaries).
_MATCH_CHUNK = 16384

APPROACHES = ("EB", "WB", "NB", "SB")
MANEUVERS = ("L", "T", "R")
_MANEUVER_OF_DIR = {"l": "L", "s": "T", "r": "R"}


def _direction_name(vector: np.ndarray) -> str:
    """EB/NB/WB/SB for the compass direction nearest to ``vector`` (x east, y north)."""
    angle = np.degrees(np.arctan2(vector[1], vector[0])) % 360.0
    return ("EB", "NB", "WB", "SB")[int(((angle + 45.0) % 360.0) // 90.0)]


@dataclass(frozen=True)
class Projection:
    """Projections of points onto a polyline: arc length, signed offset (left > 0), unit tangent."""

    s: np.ndarray
    offset: np.ndarray
    tangent: np.ndarray


class Polyline:
    """A piecewise-linear centre line with arc-length parametrisation."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float64)
        keep = np.r_[True, np.any(np.diff(pts, axis=0) != 0.0, axis=1)]  # drop repeated points
        self.points = pts[keep]
        self._delta = np.diff(self.points, axis=0)
        self._seg_len = np.hypot(self._delta[:, 0], self._delta[:, 1])
        self.cumulative = np.r_[0.0, np.cumsum(self._seg_len)]

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """Points at arc lengths ``s`` (clamped to the ends)."""
        s = np.asarray(s, dtype=np.float64)
        flat = s.reshape(1, -1)
        return self._as_set.point_at(np.zeros(1, dtype=np.int64), flat)[0].reshape(*s.shape, 2)

    def project(self, xy: np.ndarray) -> Projection:
        """Nearest point on the polyline of each row of ``xy`` (n, 2)."""
        s, offset, tangent = self._as_set.project(xy)
        return Projection(s[:, 0], offset[:, 0], tangent[:, 0])

    @cached_property
    def _as_set(self) -> PolylineSet:
        return PolylineSet((self,))


class PolylineSet:
    """Several polylines, onto all of which points are projected at once (vectorized).

    The segments of every polyline are padded to the longest one; padding segments are never
    nearest. Each point-polyline pair is computed with the same arithmetic as one polyline alone;
    :meth:`point_at` interpolates with the arithmetic of ``np.interp`` (the same bits).
    """

    def __init__(self, polylines: tuple[Polyline, ...]) -> None:
        n_seg = max(len(p._seg_len) for p in polylines)
        shape = (len(polylines), n_seg)
        self._start, self._delta = np.zeros((*shape, 2)), np.zeros((*shape, 2))
        self._seg_len, self._cumulative = np.ones(shape), np.zeros(shape)
        self._padding = np.ones(shape, dtype=bool)
        for k, p in enumerate(polylines):
            m = len(p._seg_len)
            self._start[k, :m], self._delta[k, :m] = p.points[:-1], p._delta
            self._seg_len[k, :m], self._cumulative[k, :m] = p._seg_len, p.cumulative[:-1]
            self._padding[k, :m] = False
        self._seg_len2 = self._seg_len**2
        self._padding_cost = np.where(self._padding, np.inf, 0.0)  # padding is never nearest
        self._line_start = np.arange(len(polylines)) * n_seg
        self._tangent = (self._delta / self._seg_len[..., None]).reshape(-1, 2)
        self._flat_cumulative, self._flat_len = self._cumulative.ravel(), self._seg_len.ravel()
        # Knots for point_at: arc lengths padded with +inf (never reached), then per segment
        # the slopes np.interp computes, (next - this) / (next arc - this arc).
        self._knot_s = np.full((len(polylines), n_seg + 1), np.inf)
        self._knot_xy = np.zeros((len(polylines), n_seg + 1, 2))
        self._slope = np.zeros((*shape, 2))
        self._last = np.array([len(p._seg_len) for p in polylines])
        for k, p in enumerate(polylines):
            m = len(p._seg_len)
            self._knot_s[k, :m + 1], self._knot_xy[k, :m + 1] = p.cumulative, p.points
            self._knot_xy[k, m + 1:] = p.points[-1]
            self._slope[k, :m] = np.diff(p.points, axis=0) / np.diff(p.cumulative)[:, None]

    def point_at(self, line: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Points (n, m, 2) at arc lengths ``s`` (n, m) along polyline ``line[i]`` of each row,
        clamped to the polyline's ends."""
        line = np.asarray(line, dtype=np.int64)
        knots = self._knot_s[line][:, None]  # (n, 1, knots)
        j = (knots <= s[..., None]).sum(-1) - 1  # the last knot at or before s; -1 before the first
        row = line[:, None]
        inside = (j >= 0) & (j < self._last[row])
        jc = np.clip(j, 0, self._slope.shape[1] - 1)
        start = self._knot_s[row, jc][..., None]
        interpolated = self._slope[row, jc] * (s[..., None] - start) + self._knot_xy[row, jc]
        end = self._knot_xy[row, np.where(j < 0, 0, self._last[row])]  # clamped to an end
        return np.where(inside[..., None], interpolated, end)

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length, signed offset (left > 0), each (n, L), and unit tangent (n, L, 2) of the
        nearest point on each of the L polylines of every row of ``xy`` (n, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n_lines, n_seg = self._seg_len.shape
        chunk = max(1, _MATCH_CHUNK // n_lines)
        parts = []
        for lo in range(0, len(xy), chunk):
            p = xy[lo:lo + chunk]
            # x and y apart: numpy sums over an axis of length 2 slowly; a + b is the same sum.
            rel_x = p[:, 0, None, None] - self._start[..., 0]  # (n, L, segments)
            rel_y = p[:, 1, None, None] - self._start[..., 1]
            dot = rel_x * self._delta[..., 0] + rel_y * self._delta[..., 1]
            t = np.clip(dot / self._seg_len2, 0.0, 1.0)
            diff_x = rel_x - t * self._delta[..., 0]
            diff_y = rel_y - t * self._delta[..., 1]
            nearest = np.argmin(diff_x**2 + diff_y**2 + self._padding_cost, axis=2)  # (n, L)
            # Index the flattened (line, segment) axes once per array.
            flat = self._line_start + nearest
            rows = np.arange(len(p))[:, None]
            tan = self._tangent[flat]
            dj_x = diff_x.reshape(len(p), -1)[rows, flat]
            dj_y = diff_y.reshape(len(p), -1)[rows, flat]
            s = self._flat_cumulative[flat] + t.reshape(len(p), -1)[rows, flat] * self._flat_len[flat]
            parts.append((s, tan[..., 0] * dj_y - tan[..., 1] * dj_x, tan))
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return np.empty((0, n_lines)), np.empty((0, n_lines)), np.empty((0, n_lines, 2))
        return tuple(np.concatenate(arrays) for arrays in zip(*parts))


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

        lanes: dict[str, Lane] = {}
        links: list[Link] = []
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
        self._leg_allowed = allowed & ~self._seg_internal
        self._junction_allowed = allowed & self._seg_internal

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
        """Map-match positions (n, 2) to lanes, vectorized.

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
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n = len(xy)
        codes = (np.full(n, -1, dtype=np.int64) if movement is None
                 else np.asarray(movement, dtype=np.int64))
        best_seg = np.empty(n, dtype=np.int64)
        best_dist = np.empty(n)
        for lo in range(0, n, _MATCH_CHUNK):
            p = xy[lo:lo + _MATCH_CHUNK]
            rel_x = p[:, 0, None] - self._seg_a[:, 0]  # (n, segments); x and y apart, as above
            rel_y = p[:, 1, None] - self._seg_a[:, 1]
            dx, dy = self._seg_d[:, 0], self._seg_d[:, 1]
            t = np.clip((rel_x * dx + rel_y * dy) / self._seg_len2, 0.0, 1.0)
            dist = np.sqrt((rel_x - t * dx)**2 + (rel_y - t * dy)**2)
            rows = np.arange(len(p))
            block = codes[lo:lo + _MATCH_CHUNK]
            # Nearest leg lane by distance; nearest junction lane by distance plus heading
            # penalty; the junction lane wins only if it is also the nearer of the two, so the
            # penalty never moves a position off the lane it lies on.
            leg_dist = np.where(self._leg_allowed[block], dist, np.inf)
            j_leg = np.argmin(leg_dist, axis=1)
            junction_cost = np.where(self._junction_allowed[block], dist, np.inf)
            if heading is not None:
                h = np.asarray(heading, dtype=np.float64)[lo:lo + _MATCH_CHUNK]
                turn = np.remainder(h[:, None] - self._seg_heading[None] + np.pi, 2.0 * np.pi)
                junction_cost += INTERNAL_HEADING_WEIGHT * np.abs(turn - np.pi)
            j_junction = np.argmin(junction_cost, axis=1)
            j = np.where(dist[rows, j_junction] < leg_dist[rows, j_leg], j_junction, j_leg)
            best_seg[lo:lo + len(p)] = j
            best_dist[lo:lo + len(p)] = dist[rows, j]
        lane_index = self._seg_lane[best_seg]
        off = best_dist > self._lane_half_width[lane_index]
        return np.where(off, -1, lane_index), best_dist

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
