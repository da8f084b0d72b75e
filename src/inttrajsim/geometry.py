"""Polylines: centre lines with arc-length parametrisation, and the compiled kernels that
project points onto them and interpolate along them (the bottom layer: pure geometry, no map).

Every kernel works on :attr:`PolylineSet.arrays`, so that the map matching and the feature
builder run the very same arithmetic. Like all kernels of the package they compile when first
called in a process and are not cached on disk (see :mod:`.features`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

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
        if len(self.points) < 2:
            raise ValueError("a polyline needs at least two distinct points")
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
    """Several polylines, onto all of which points are projected at once (compiled loops).

    The segments of every polyline are padded to the longest one; padding segments are never
    nearest. :meth:`point_at` interpolates with the arithmetic of ``np.interp`` (the same bits).
    The kernels :func:`project_point` and :func:`point_along` work on :attr:`arrays`, so that
    other compiled code (the feature builder) runs the very same arithmetic.
    """

    def __init__(self, polylines: tuple[Polyline, ...]) -> None:
        n_seg = max(len(p._seg_len) for p in polylines)
        shape = (len(polylines), n_seg)
        start, delta = np.zeros((*shape, 2)), np.zeros((*shape, 2))
        seg_len, cumulative = np.ones(shape), np.zeros(shape)
        padding_cost = np.zeros(shape)
        # Knots for point_at: arc lengths padded with +inf (never reached), then per segment
        # the slopes np.interp computes, (next - this) / (next arc - this arc).
        knot_s = np.full((len(polylines), n_seg + 1), np.inf)
        knot_xy = np.zeros((len(polylines), n_seg + 1, 2))
        slope = np.zeros((*shape, 2))
        last = np.array([len(p._seg_len) for p in polylines], dtype=np.int64)
        for k, p in enumerate(polylines):
            m = len(p._seg_len)
            start[k, :m], delta[k, :m] = p.points[:-1], p._delta
            seg_len[k, :m], cumulative[k, :m] = p._seg_len, p.cumulative[:-1]
            padding_cost[k, m:] = np.inf  # padding is never nearest
            knot_s[k, :m + 1], knot_xy[k, :m + 1] = p.cumulative, p.points
            knot_xy[k, m + 1:] = p.points[-1]
            slope[k, :m] = np.diff(p.points, axis=0) / np.diff(p.cumulative)[:, None]
        #: The kernels' view of the polylines (see :func:`project_point`, :func:`point_along`).
        self.arrays = (start, delta, seg_len**2, padding_cost, cumulative, seg_len, knot_s,
                       knot_xy, slope, last)

    def point_at(self, line: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Points (n, m, 2) at arc lengths ``s`` (n, m) along polyline ``line[i]`` of each row,
        clamped to the polyline's ends."""
        line = np.asarray(line, dtype=np.int64)
        s = np.ascontiguousarray(s, dtype=np.float64)
        if ((line < 0) | (line >= len(self.arrays[-1]))).any() or not np.isfinite(s).all():
            raise ValueError("point_at needs polyline indices of this set and finite arc lengths")
        return _points_along(line, s, self.arrays)

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length, signed offset (left > 0), each (n, L), and unit tangent (n, L, 2) of the
        nearest point on each of the L polylines of every row of ``xy`` (n, 2)."""
        return _project_points(finite_points(xy), self.arrays)


def first_crossing(p: Polyline, q: Polyline) -> tuple[float, float] | None:
    """Arc lengths (on ``p``, on ``q``) of the first point along polyline ``p`` where it meets
    polyline ``q`` (segment intersection, shared end points included); None if they never
    meet."""
    a, r = p.points[:-1, None], np.diff(p.points, axis=0)[:, None]
    c, s = q.points[None, :-1], np.diff(q.points, axis=0)[None]
    den = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    ca = c - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ca[..., 0] * s[..., 1] - ca[..., 1] * s[..., 0]) / den
        u = (ca[..., 0] * r[..., 1] - ca[..., 1] * r[..., 0]) / den
    eps = 1e-9
    hit = (den != 0) & (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    if not hit.any():
        return None
    i, j = np.nonzero(hit)
    sp = p.cumulative[i] + np.clip(t[i, j], 0, 1) * np.diff(p.cumulative)[i]
    k = int(np.argmin(sp))
    sq = q.cumulative[j[k]] + np.clip(u[i[k], j[k]], 0, 1) * np.diff(q.cumulative)[j[k]]
    return float(sp[k]), float(sq)


def finite_points(xy: np.ndarray) -> np.ndarray:
    """``xy`` as a contiguous (n, 2) float array; ValueError if any coordinate is not finite
    (the compiled kernels would give a lane or a projection for it, not NaN)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(xy).all():
        raise ValueError("positions must be finite (a NaN or infinite coordinate has no lane)")
    return xy


@numba.njit
def project_point(x: float, y: float, line: int, arrays: tuple) -> tuple[float, float, float,
                                                                        float]:
    """Arc length, signed offset (left > 0) and unit tangent (x, y) of the point of polyline
    ``line`` nearest to (x, y): the first nearest segment, the point clamped to its ends."""
    start, delta, seg_len2, padding_cost, cumulative, seg_len = arrays[:6]
    best, nearest, t_best, gap_x, gap_y = np.inf, 0, 0.0, 0.0, 0.0
    for k in range(start.shape[1]):
        dx, dy = delta[line, k, 0], delta[line, k, 1]
        rel_x, rel_y = x - start[line, k, 0], y - start[line, k, 1]
        t = min(max((rel_x * dx + rel_y * dy) / seg_len2[line, k], 0.0), 1.0)
        diff_x, diff_y = rel_x - t * dx, rel_y - t * dy
        d2 = diff_x * diff_x + diff_y * diff_y + padding_cost[line, k]
        if d2 < best:
            best, nearest, t_best, gap_x, gap_y = d2, k, t, diff_x, diff_y
    tan_x = delta[line, nearest, 0] / seg_len[line, nearest]
    tan_y = delta[line, nearest, 1] / seg_len[line, nearest]
    s = cumulative[line, nearest] + t_best * seg_len[line, nearest]
    return s, tan_x * gap_y - tan_y * gap_x, tan_x, tan_y


@numba.njit
def point_along(line: int, s: float, arrays: tuple) -> tuple[float, float]:
    """The point of polyline ``line`` at arc length ``s``, clamped to its ends (np.interp)."""
    knot_s, knot_xy, slope, last = arrays[6:]
    j = -1
    for k in range(knot_s.shape[1]):  # the last knot at or before s (padding knots are +inf)
        if knot_s[line, k] <= s:
            j = k
    if j < 0:
        return knot_xy[line, 0, 0], knot_xy[line, 0, 1]
    if j >= last[line]:
        return knot_xy[line, last[line], 0], knot_xy[line, last[line], 1]
    along = s - knot_s[line, j]
    return (slope[line, j, 0] * along + knot_xy[line, j, 0],
            slope[line, j, 1] * along + knot_xy[line, j, 1])


@numba.njit
def _project_points(xy: np.ndarray, arrays: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n_lines = len(arrays[-1])
    s = np.empty((len(xy), n_lines))
    offset = np.empty((len(xy), n_lines))
    tangent = np.empty((len(xy), n_lines, 2))
    for i in range(len(xy)):
        for line in range(n_lines):
            s[i, line], offset[i, line], tangent[i, line, 0], tangent[i, line, 1] = \
                project_point(xy[i, 0], xy[i, 1], line, arrays)
    return s, offset, tangent


@numba.njit
def _points_along(line: np.ndarray, s: np.ndarray, arrays: tuple) -> np.ndarray:
    out = np.empty((*s.shape, 2))
    for i in range(s.shape[0]):
        for k in range(s.shape[1]):
            out[i, k, 0], out[i, k, 1] = point_along(line[i], s[i, k], arrays)
    return out
