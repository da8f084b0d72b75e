"""Footprint contact: do two vehicles' rectangles overlap at the same step?

The metrics' collision proxy (centres closer than the vehicle width) misses most rear-end
overlaps of 5 m cars, whose centres are up to 5 m apart when their boxes touch. Here every
vehicle is, as in SUMO, a rectangle of :data:`.constants.VEHICLE_LENGTH` x
:data:`.constants.VEHICLE_WIDTH` lying behind its front-bumper point (the Recording's ``x, y``)
along its heading, and two vehicles present at the same step are in contact when their
rectangles overlap (separating-axis test on the four edge normals; the overlap along the best
separating axis is the penetration depth, the distance one box must move to clear the other).

Heading (:func:`footprint_headings`), the same rule for every driver, from positions only:
SUMO's own, the direction from the vehicle's back to its front, the back being the point of the
vehicle's own path one vehicle length of travel behind its front (SUMO puts it on the lanes the
front has driven: ``MSVehicle::computeAngle``). On SUMO's ground truth this gives SUMO's
recorded angle (validation demand 1007: median difference 0.00 degrees, 99th percentile
1.2); a driver's recorded heading, the direction of its last step, is the tangent at the front,
which on a turn swings the box's rear outwards by up to 25 degrees, into the next lane (on the
same rollout of the approach recipe, 79 of the 107 vehicles in contact by the recorded heading
are in none by the path's; docs/recipes.md). Before its first row a vehicle is taken to have
come straight along its first recorded heading; where the path's direction is against the
recorded heading (a vehicle that reversed over its last length) the recorded heading stands.
SUMO's recorded heading of a car that changes lanes while standing (sideways, at its stop line)
stays tilted off its lane until the car drives on, and so does its path's; such a tilted
standing box pokes into the neighbouring lane or into the car ahead. A standing vehicle (speed
below :data:`STANDING_SPEED`) on an approach or exit lane outside the junction polygon is
therefore aligned with the direction of its map-matched lane at its front point (the lane's
direction or its reverse, whichever is nearer the path's).

Pairs are found per step on a grid of cells as large as the box diagonal: two rectangles whose
centres are farther apart than their diagonal cannot touch. (Front points are not a safe
prefilter: two cars nose to tail facing away from each other touch with their fronts two
lengths apart.) Events (:func:`contact_events`) are maximal runs of consecutive steps in which
one pair is in contact, classified by :func:`classify`; :func:`vehicle_contact` says per vehicle
whether it had any. ``shrink`` (m) takes a margin off every side of every box, for a
tolerance to position noise.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .constants import STEP_LENGTH, SUMO_MIN_GAP, VEHICLE_LENGTH, VEHICLE_WIDTH
from .intersection_map import IntersectionMap

#: A vehicle slower than this (m/s) stands, and is aligned with its lane outside the junction.
STANDING_SPEED = 0.1
#: The kinds of contact, in the order of the tables.
KINDS = ("rear-end", "merge", "crossing", "head-on")
#: Opposite approaches: a contact between them is "head-on".
OPPOSITE = {frozenset(("EB", "WB")), frozenset(("NB", "SB"))}
#: Two vehicles whose headings differ by less than this (rad) drive the same way (rear-end on a
#: shared lane, whatever their approaches).
SAME_DIRECTION_RAD = np.pi / 4
#: Columns of :func:`contact_events`.
EVENT_COLUMNS = ("vehicle_a", "vehicle_b", "kind", "first_step", "last_step", "duration_s",
                 "max_depth_m")


def _half_extents(shrink: float) -> tuple[float, float]:
    half_length, half_width = VEHICLE_LENGTH / 2 - shrink, VEHICLE_WIDTH / 2 - shrink
    if half_length <= 0 or half_width <= 0:
        raise ValueError(f"shrink {shrink} m leaves no box of a {VEHICLE_LENGTH} m x "
                         f"{VEHICLE_WIDTH} m vehicle")
    return half_length, half_width


def centres(x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Box centres (n, 2): half a vehicle length behind each front-bumper point."""
    h = np.asarray(heading, dtype=np.float64)
    return np.column_stack([np.asarray(x, dtype=np.float64) - VEHICLE_LENGTH / 2 * np.cos(h),
                            np.asarray(y, dtype=np.float64) - VEHICLE_LENGTH / 2 * np.sin(h)])


def corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, shrink: float = 0.0
            ) -> np.ndarray:
    """The four corners (n, 4, 2) of each footprint, counter-clockwise from the front left."""
    half_length, half_width = _half_extents(shrink)
    c = centres(x, y, heading)
    h = np.asarray(heading, dtype=np.float64)
    u = np.column_stack([np.cos(h), np.sin(h)])
    v = np.column_stack([-u[:, 1], u[:, 0]])
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64)
    return (c[:, None] + signs[None, :, :1] * half_length * u[:, None]
            + signs[None, :, 1:] * half_width * v[:, None])


def penetration(centre_a: np.ndarray, heading_a: np.ndarray, centre_b: np.ndarray,
                heading_b: np.ndarray, shrink: float = 0.0) -> np.ndarray:
    """Penetration depth (m) of each pair of boxes given by centre (n, 2) and heading (n):
    the smallest overlap of their projections over the four edge normals (separating-axis
    test). Positive: the boxes overlap by that much; zero or negative: they do not (a negative
    value is the gap along the best separating axis, a lower bound on their distance)."""
    d = np.asarray(centre_b, dtype=np.float64) - np.asarray(centre_a, dtype=np.float64)
    ha, hb = np.asarray(heading_a, dtype=np.float64), np.asarray(heading_b, dtype=np.float64)
    ua = np.column_stack([np.cos(ha), np.sin(ha)])
    ub = np.column_stack([np.cos(hb), np.sin(hb)])
    return np.minimum.reduce(axis_overlaps(d, ua, ub, *_half_extents(shrink)))


def axis_overlaps(d, ua, ub, half_length: float, half_width: float) -> list:
    """The separating-axis test's four overlaps (:func:`penetration` is their minimum) of boxes
    A and B of the given half extents, ``d`` from A's centre to B's, ``ua``, ``ub`` their unit
    headings (..., 2). Arithmetic on components only, so that numpy arrays and torch tensors
    (:func:`.open_loop.contact_depth`) share it."""
    def dot(p, q):
        return p[..., 0] * q[..., 0] + p[..., 1] * q[..., 1]

    def cross(p, q):  # p's left normal dotted with q
        return p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]

    # |cos| and |sin| of the relative heading: each box's extent projected on the other's axes
    c, s = abs(dot(ua, ub)), abs(cross(ub, ua))
    long_side = half_length + half_length * c + half_width * s
    short_side = half_width + half_length * s + half_width * c
    return [long_side - abs(dot(d, ua)), short_side - abs(cross(ua, d)),
            long_side - abs(dot(d, ub)), short_side - abs(cross(ub, d))]


#: Two foe links whose centre lines meet at less than this angle (rad) merge rather than cross:
#: past the merge the cars follow one another (:mod:`.safety`'s ``keep_clear``).
CROSSING_MIN_RAD = np.pi / 6
#: Arc lengths (m) either side of where two centre lines meet that :func:`conflict_areas`
#: searches, and its steps along the car's own link and the foe's.
_AREA_REACH_M, _AREA_STEP_M, _FOE_STEP_M = 15.0, 0.1, 0.2


def _along(line, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Front points (n, 2) at arc lengths ``s`` of a polyline and the headings along it there."""
    ahead, behind = line.point_at(s + 0.05), line.point_at(s - 0.05)
    return line.point_at(s), np.arctan2(*(ahead - behind).T[::-1])


def conflict_areas(imap: IntersectionMap, margin: float = 0.0) -> np.ndarray:
    """Where two foe links' cars can touch: rows (link i, link j, enter_i, leave_i, enter_j,
    leave_j) for every ordered pair of foes (:attr:`.intersection_map.IntersectionMap.foes`)
    whose centre lines meet (:attr:`.intersection_map.IntersectionMap.conflicts`).
    ``enter_i`` to ``leave_i``: the arc lengths along link i of a car's front while its
    footprint, heading along its centre line, overlaps (by more than ``-margin``) the footprint
    of a car anywhere near the meeting point on link j; likewise along j. Where the lines merge
    (meet at less than :data:`CROSSING_MIN_RAD`) the cars share the lane beyond, and the area
    ends a car length and SUMO's minimum gap past where it begins. Sorted by i, then by
    ``enter_i``."""
    rows = []
    span = np.arange(-_AREA_REACH_M, _AREA_REACH_M + 1e-9, _AREA_STEP_M)
    foe_span = np.arange(-_AREA_REACH_M, _AREA_REACH_M + 1e-9, _FOE_STEP_M)
    for i, j, s_i, s_j in imap.conflicts:
        li, lj = imap.links[int(i)].centre_line, imap.links[int(j)].centre_line
        front_i, head_i = _along(li, s_i + span)
        front_j, head_j = _along(lj, s_j + foe_span)
        merge = abs(np.cos(head_i[len(span) // 2] - head_j[len(foe_span) // 2])) > np.cos(
            CROSSING_MIN_RAD)
        a = np.repeat(np.arange(len(span)), len(foe_span))
        b = np.tile(np.arange(len(foe_span)), len(span))
        depth = penetration(centres(*front_i[a].T, head_i[a]), head_i[a],
                            centres(*front_j[b].T, head_j[b]), head_j[b]).reshape(
            len(span), len(foe_span))
        touch = depth > -margin
        on_i, on_j = np.flatnonzero(touch.any(axis=1)), np.flatnonzero(touch.any(axis=0))
        enter_i, enter_j = s_i + span[on_i[0]], s_j + foe_span[on_j[0]]
        if merge:
            rows.append((i, j, enter_i, enter_i + VEHICLE_LENGTH + SUMO_MIN_GAP,
                         enter_j, enter_j + VEHICLE_LENGTH + SUMO_MIN_GAP))
        else:
            rows.append((i, j, enter_i, s_i + span[on_i[-1]], enter_j,
                         s_j + foe_span[on_j[-1]]))
    table = np.array(rows, dtype=np.float64).reshape(-1, 6)
    return table[np.lexsort((table[:, 2], table[:, 0]))]


def path_headings(frame: pd.DataFrame) -> np.ndarray:
    """Each row's heading (rad) from its vehicle's path (module docstring): from the point one
    vehicle length of travel behind its front, along the vehicle's rows in step order (before
    its first row: straight back along its first recorded heading), to its front; the recorded
    heading where that direction is against it."""
    recorded = frame["heading"].to_numpy(dtype=np.float64)
    if not len(frame):
        return recorded.copy()
    vehicle = pd.factorize(frame["vehicle_id"])[0]
    order = np.lexsort((frame["step"].to_numpy(), vehicle))
    xy = frame[["x", "y"]].to_numpy(dtype=np.float64)[order]
    v = vehicle[order]
    first = np.r_[True, v[1:] != v[:-1]]
    step = np.hypot(*np.diff(xy, axis=0).T)
    travel = np.cumsum(np.r_[0.0, np.where(first[1:], 0.0, step)])
    start = np.maximum.accumulate(np.where(first, np.arange(len(v)), 0))
    travel -= travel[start]  # travel since the vehicle's first row
    # One increasing key over all vehicles (each vehicle's travel shifted past the previous
    # ones'), so that one search finds each row's back point within its own vehicle.
    key = travel + v * (2.0 * travel.max() + 2.0 * VEHICLE_LENGTH + 1.0)
    target = key - VEHICLE_LENGTH
    j = np.maximum(np.searchsorted(key, target, side="left"), start)
    lo = np.maximum(j - 1, start)
    span = travel[j] - travel[lo]  # the search on keys, the arithmetic on travel (exact)
    t = np.divide(travel - VEHICLE_LENGTH - travel[lo], span, out=np.ones(len(v)),
                  where=span > 0)
    back = xy[lo] + t[:, None] * (xy[j] - xy[lo])
    own = recorded[order]
    h0 = own[start]
    short = travel - VEHICLE_LENGTH  # negative: the back lies before the first row
    behind = short < 0
    back[behind] = xy[start[behind]] + short[behind, None] * np.column_stack(
        [np.cos(h0[behind]), np.sin(h0[behind])])
    chord = np.arctan2(xy[:, 1] - back[:, 1], xy[:, 0] - back[:, 0])
    chord = np.where(travel == 0.0, h0, chord)  # not yet moved: its first heading exactly
    chord = np.where(np.cos(chord - own) < 0.0, own, chord)
    out = np.empty(len(frame))
    out[order] = chord
    return out


def footprint_headings(frame: pd.DataFrame, imap: IntersectionMap | None,
                       standing_speed: float = STANDING_SPEED) -> np.ndarray:
    """Each row's footprint heading (rad): its path's (:func:`path_headings`), except for a
    vehicle standing (``speed`` below ``standing_speed``) outside the junction on an approach
    or exit lane (``lane_id``), which is aligned with that lane at its front point (the lane's
    direction or its reverse, whichever is nearer the path's). ``imap`` None: the path's
    headings."""
    heading = path_headings(frame)
    if imap is None or not len(frame):
        return heading
    lane = frame["lane_id"].to_numpy()
    aligned = ((frame["speed"].to_numpy(dtype=np.float64) < standing_speed)
               & ~frame["in_junction"].to_numpy(dtype=bool) & (lane != ""))
    xy = frame[["x", "y"]].to_numpy(dtype=np.float64)
    for lane_id in pd.unique(lane[aligned]):
        info = imap.lanes.get(lane_id)
        if info is None or info.kind == "internal":
            continue
        rows = np.flatnonzero(aligned & (lane == lane_id))
        tangent = info.centre_line.project(xy[rows]).tangent
        direction = np.arctan2(tangent[:, 1], tangent[:, 0])
        flip = np.cos(heading[rows] - direction) < 0.0
        heading[rows] = np.angle(np.exp(1j * (direction + np.pi * flip)))
    return heading


def _candidate_pairs(step: np.ndarray, centre: np.ndarray, reach: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Row pairs (i < j) at the same step whose centres are at most ``reach`` apart, from a
    grid of cells ``reach`` wide (each pair is in the same or a neighbouring cell)."""
    n = len(step)
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    span, mid = 1 << 12, 1 << 11
    cell = np.clip(np.floor(centre / reach).astype(np.int64), -mid + 2, mid - 2) + mid
    key = (step.astype(np.int64) * span + cell[:, 0]) * span + cell[:, 1]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    first, second = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            target = key + dx * span + dy
            lo = np.searchsorted(sorted_key, target, side="left")
            hi = np.searchsorted(sorted_key, target, side="right")
            count = hi - lo
            i = np.repeat(np.arange(n), count)
            offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
            j = order[np.repeat(lo, count) + offset]
            keep = i < j
            first.append(i[keep])
            second.append(j[keep])
    i, j = np.concatenate(first), np.concatenate(second)
    close = np.hypot(*(centre[i] - centre[j]).T) <= reach
    return i[close], j[close]


def step_contacts(frame: pd.DataFrame, imap: IntersectionMap | None, shrink: float = 0.0,
                  standing_speed: float = STANDING_SPEED) -> pd.DataFrame:
    """Every pair of vehicles whose footprints overlap at a step: ``row_a, row_b`` (positions
    in ``frame``, row_a < row_b), ``step`` and ``depth_m`` (the penetration depth), for a
    Recording table ``frame`` (any row order; only rows of the same step are compared).
    Headings from :func:`footprint_headings`."""
    return _contacts(frame, footprint_headings(frame, imap, standing_speed), shrink)


def _contacts(frame: pd.DataFrame, heading: np.ndarray, shrink: float) -> pd.DataFrame:
    centre = centres(frame["x"].to_numpy(), frame["y"].to_numpy(), heading)
    step = frame["step"].to_numpy(dtype=np.int64)
    finite = np.flatnonzero(np.isfinite(centre).all(axis=1) & np.isfinite(heading))
    half_length, half_width = _half_extents(shrink)
    i, j = _candidate_pairs(step[finite], centre[finite], 2 * np.hypot(half_length, half_width))
    i, j = finite[i], finite[j]
    depth = penetration(centre[i], heading[i], centre[j], heading[j], shrink)
    hit = depth > 0.0
    return pd.DataFrame({"row_a": i[hit], "row_b": j[hit], "step": step[i[hit]],
                         "depth_m": depth[hit]})


def classify(approach_a: np.ndarray, approach_b: np.ndarray, lane_a: np.ndarray,
             lane_b: np.ndarray, centre_a: np.ndarray, heading_a: np.ndarray,
             centre_b: np.ndarray, heading_b: np.ndarray) -> np.ndarray:
    """The kind of each contact (:data:`KINDS`) from both vehicles' approach, lane, box centre
    and heading at its first step: ``rear-end`` when both are on one lane heading the same way
    (:data:`SAME_DIRECTION_RAD`), or of one approach with one behind the other (the other's
    centre less than half a vehicle width off its axis); ``merge`` for the other contacts
    within one approach (side by side, adjacent lanes); ``head-on`` between opposite
    approaches (:data:`OPPOSITE`: EB and WB, NB and SB; a permissive left turn against the
    oncoming traffic is one); ``crossing`` between any other approaches."""
    approach_a, approach_b = np.asarray(approach_a, dtype=object), np.asarray(approach_b,
                                                                               dtype=object)
    lane_a, lane_b = np.asarray(lane_a, dtype=object), np.asarray(lane_b, dtype=object)
    ha, hb = np.asarray(heading_a, dtype=np.float64), np.asarray(heading_b, dtype=np.float64)
    same_way = np.cos(ha - hb) > np.cos(SAME_DIRECTION_RAD)
    d = np.asarray(centre_b, dtype=np.float64) - np.asarray(centre_a, dtype=np.float64)
    lateral = np.abs(-np.sin(ha) * d[:, 0] + np.cos(ha) * d[:, 1])
    same_approach = approach_a == approach_b
    shared_lane = (lane_a == lane_b) & (lane_a != "") & same_way
    opposite = np.array([frozenset((a, b)) in OPPOSITE for a, b in zip(approach_a, approach_b)],
                        dtype=bool)
    return np.select(
        [shared_lane | (same_approach & (lateral < VEHICLE_WIDTH / 2)), same_approach, opposite],
        ["rear-end", "merge", "head-on"], "crossing").astype(object)


def contact_events(frame: pd.DataFrame, imap: IntersectionMap | None, shrink: float = 0.0,
                   standing_speed: float = STANDING_SPEED,
                   contacts: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per contact event (:data:`EVENT_COLUMNS`): a maximal run of consecutive steps in
    which the footprints of ``vehicle_a`` and ``vehicle_b`` overlap, its first and last step,
    duration (s, steps x 0.1 s), largest penetration depth (m) and :func:`classify`'s kind at
    its first step. For a rear-end contact ``vehicle_a`` is the one behind, otherwise the
    smaller id. ``contacts``: :func:`step_contacts` of ``frame`` if already computed."""
    heading = footprint_headings(frame, imap, standing_speed)
    if contacts is None:
        contacts = _contacts(frame, heading, shrink)
    if not len(contacts):
        return pd.DataFrame({c: pd.Series(dtype=t) for c, t in zip(
            EVENT_COLUMNS, (object, object, object, np.int64, np.int64, float, float))})
    vid = frame["vehicle_id"].to_numpy().astype(str)
    ra, rb = contacts["row_a"].to_numpy(), contacts["row_b"].to_numpy()
    swap = vid[ra] > vid[rb]
    ra, rb = np.where(swap, rb, ra), np.where(swap, ra, rb)
    table = pd.DataFrame({"a": vid[ra], "b": vid[rb], "step": contacts["step"].to_numpy(),
                          "depth": contacts["depth_m"].to_numpy(), "ra": ra, "rb": rb})
    table = table.sort_values(["a", "b", "step"], kind="stable").reset_index(drop=True)
    a, b, step = table["a"].to_numpy(), table["b"].to_numpy(), table["step"].to_numpy()
    new = np.r_[True, (a[1:] != a[:-1]) | (b[1:] != b[:-1]) | (np.diff(step) != 1)]
    event = np.cumsum(new) - 1
    groups = table.groupby(event)
    first = table[new].reset_index(drop=True)
    centre = centres(frame["x"].to_numpy(), frame["y"].to_numpy(), heading)
    approach, lane = frame["approach"].to_numpy(), frame["lane_id"].to_numpy()
    fa, fb = first["ra"].to_numpy(), first["rb"].to_numpy()
    kind = classify(approach[fa], approach[fb], lane[fa], lane[fb], centre[fa], heading[fa],
                    centre[fb], heading[fb])
    # the one behind first: the other's centre lies ahead along its heading
    ahead = ((centre[fb] - centre[fa]) * np.column_stack([np.cos(heading[fa]),
                                                          np.sin(heading[fa])])).sum(axis=1)
    behind_first = (kind == "rear-end") & (ahead < 0.0)
    last = groups["step"].max().to_numpy()
    return pd.DataFrame({
        "vehicle_a": np.where(behind_first, first["b"], first["a"]),
        "vehicle_b": np.where(behind_first, first["a"], first["b"]),
        "kind": kind, "first_step": first["step"].to_numpy(), "last_step": last,
        "duration_s": (last - first["step"].to_numpy() + 1) * STEP_LENGTH,
        "max_depth_m": groups["depth"].max().to_numpy()})


def vehicle_contact(vehicle_ids: np.ndarray, events: pd.DataFrame) -> np.ndarray:
    """Per vehicle of ``vehicle_ids``: whether it is in any of :func:`contact_events`' events."""
    involved = set(events["vehicle_a"]) | set(events["vehicle_b"])
    return np.array([v in involved for v in np.asarray(vehicle_ids)], dtype=bool)


def contact_summary(events: pd.DataFrame, n_vehicles: int) -> dict:
    """Counts for a table row: vehicles with a footprint contact and their share, events of
    each kind."""
    involved = len(set(events["vehicle_a"]) | set(events["vehicle_b"]))
    counts = events["kind"].value_counts()
    return {"footprint contact vehicles": involved,
            "footprint contact share": involved / n_vehicles if n_vehicles else 0.0,
            **{f"{kind} contacts": int(counts.get(kind, 0)) for kind in KINDS}}
