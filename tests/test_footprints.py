"""Footprint contact (footprints.py): boxes with a known answer, the pair search against brute
force, the standing car's lane alignment, the kinds of contact, and SUMO's own ground truth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from inttrajsim.constants import VEHICLE_LENGTH, VEHICLE_WIDTH
from inttrajsim.footprints import (EVENT_COLUMNS, KINDS, _candidate_pairs, centres, classify,
                                   contact_events, contact_summary, corners,
                                   footprint_headings, path_headings, penetration,
                                   step_contacts, vehicle_contact)
from synthetic import link_of, recording, stop_line_s, vehicle

DIAGONAL = np.hypot(VEHICLE_LENGTH, VEHICLE_WIDTH)


def pair_depth(front_a, heading_a, front_b, heading_b, shrink=0.0):
    (xa, ya), (xb, yb) = front_a, front_b
    ca, cb = centres([xa], [ya], [heading_a]), centres([xb], [yb], [heading_b])
    return float(penetration(ca, [heading_a], cb, [heading_b], shrink)[0])


def frame_of(rows):
    """A Recording-like table from (step, id, x, y, heading, speed, approach, lane) tuples."""
    f = pd.DataFrame(rows, columns=["step", "vehicle_id", "x", "y", "heading", "speed",
                                    "approach", "lane_id"])
    return f.assign(in_junction=False)


def _segments_cross(p, q, r, s):
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    return (orient(p, q, r) != orient(p, q, s)) and (orient(r, s, p) != orient(r, s, q))


def _inside(point, poly):
    """Strictly inside a counter-clockwise convex polygon."""
    def cross(u, v):
        return u[0] * v[1] - u[1] * v[0]
    return all(cross(poly[(k + 1) % 4] - poly[k], point - poly[k]) > 0 for k in range(4))


def boxes_intersect(a, b):
    """An independent test: two convex quadrilaterals intersect when edges cross or one holds
    a corner of the other."""
    if any(_segments_cross(a[i], a[(i + 1) % 4], b[j], b[(j + 1) % 4])
           for i in range(4) for j in range(4)):
        return True
    return _inside(a[0], b) or _inside(b[0], a)


# --------------------------------------------------------------------------- geometry


def test_corners_lie_behind_the_front_bumper():
    c = corners([10.0], [0.0], [0.0])[0]
    np.testing.assert_allclose(c, [[10, 0.9], [5, 0.9], [5, -0.9], [10, -0.9]])
    c = corners([0.0], [0.0], [np.pi / 2], shrink=0.1)[0]
    np.testing.assert_allclose(c, [[-0.8, -0.1], [-0.8, -4.9], [0.8, -4.9], [0.8, -0.1]],
                               atol=1e-12)


@pytest.mark.parametrize("gap", [0.03, -0.03])
def test_rotated_boxes_side_by_side_just_miss_and_just_touch(gap):
    """Two 5 m x 1.8 m boxes rotated 30 degrees, side by side a few cm apart or overlapping."""
    h = np.radians(30.0)
    left = np.array([-np.sin(h), np.cos(h)])
    depth = pair_depth((3.0, 2.0), h, tuple(np.array([3.0, 2.0]) + (VEHICLE_WIDTH + gap) * left),
                       h)
    assert depth == pytest.approx(-gap, abs=1e-9)


@pytest.mark.parametrize("gap", [0.03, -0.03])
def test_rotated_boxes_corner_to_side(gap):
    """A box rotated 30 degrees whose front-left corner reaches the side of an unrotated one
    from below: it touches when the corner crosses the side."""
    h = np.radians(30.0)
    corner = corners([0.0], [0.0], [h])[0, 0]  # front left of the tilted box, front at 0
    # an east-facing box whose bottom side is ``gap`` above that corner
    front_b = (corner[0] + 2.0, corner[1] + gap + VEHICLE_WIDTH / 2)
    depth = pair_depth((0.0, 0.0), h, front_b, 0.0)
    assert (depth > 0) == (gap < 0)
    assert depth == pytest.approx(-gap, abs=1e-9)


def test_nose_to_tail_and_head_on():
    assert pair_depth((0, 0), 0.0, (-4.0, 0), 0.0) == pytest.approx(1.0)  # fronts 4 m apart
    assert pair_depth((0, 0), 0.0, (-5.1, 0), 0.0) == pytest.approx(-0.1)
    # facing away, tail to tail: the fronts are two lengths apart when the boxes touch
    assert pair_depth((0, 0), 0.0, (-9.95, 0), np.pi) == pytest.approx(0.05)
    assert pair_depth((0, 0), 0.0, (-10.05, 0), np.pi) < 0
    # the shrink margin comes off both boxes
    assert pair_depth((0, 0), 0.0, (-4.9, 0), 0.0) == pytest.approx(0.1)
    assert pair_depth((0, 0), 0.0, (-4.9, 0), 0.0, shrink=0.1) == pytest.approx(-0.1)


def test_crossing_at_right_angles():
    """A northbound box whose front is 0.5 m into the side of an eastbound one, and 0.1 m off."""
    assert pair_depth((0, 0), 0.0, (-2.5, -0.9 + 0.5), np.pi / 2) == pytest.approx(0.5)
    assert pair_depth((0, 0), 0.0, (-2.5, -0.9 - 0.1), np.pi / 2) == pytest.approx(-0.1)
    # a front corner clipping the other's rear corner
    assert pair_depth((0, 0), 0.0, (-5.0 - 0.8, -0.9 + 0.3), np.pi / 2) == pytest.approx(0.1)


def test_penetration_agrees_with_an_independent_intersection_test():
    rng = np.random.default_rng(3)
    n = 3000
    front_a = rng.uniform(-4, 4, (n, 2))
    front_b = rng.uniform(-4, 4, (n, 2))
    ha, hb = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    depth = penetration(centres(*front_a.T, ha), ha, centres(*front_b.T, hb), hb)
    ca, cb = corners(*front_a.T, ha), corners(*front_b.T, hb)
    decided = np.abs(depth) > 1e-6
    truth = np.array([boxes_intersect(ca[k], cb[k]) for k in range(n)])
    assert 0.2 < truth.mean() < 0.8
    np.testing.assert_array_equal((depth > 0)[decided], truth[decided])


def test_candidate_pairs_find_every_close_pair():
    rng = np.random.default_rng(5)
    n = 600
    step = rng.integers(0, 8, n)
    centre = rng.uniform(-30, 30, (n, 2))
    i, j = _candidate_pairs(step, centre, DIAGONAL)
    found = set(zip(i.tolist(), j.tolist()))
    d = np.linalg.norm(centre[:, None] - centre[None], axis=-1)
    brute = {(a, b) for a in range(n) for b in range(a + 1, n)
             if step[a] == step[b] and d[a, b] <= DIAGONAL}
    assert found == brute and len(brute) > 50


def test_only_vehicles_of_the_same_step_are_compared():
    f = frame_of([(0, "a", 0.0, 0.0, 0.0, 5.0, "EB", ""), (1, "b", -4.0, 0.0, 0.0, 5.0, "EB", ""),
                  (1, "a", 0.5, 0.0, 0.0, 5.0, "EB", "")])
    contacts = step_contacts(f, None)
    assert contacts[["row_a", "row_b", "step"]].values.tolist() == [[1, 2, 1]]
    assert contacts["depth_m"].iloc[0] == pytest.approx(0.5)


# --------------------------------------------------------------------------- events, kinds


def test_rear_end_pair_on_the_map_4_m_overlaps_5_1_m_does_not(imap):
    """Two eastbound cars on one lane, fronts 4 m (then 5.1 m) apart, for 1 s."""
    ebt = link_of(imap, "EB", "T", "EBT")
    stop = stop_line_s(imap, ebt)
    s = stop - 40 + 10.0 * 0.1 * np.arange(10)
    for gap, depth in ((4.0, 1.0), (5.1, None)):
        lead = vehicle(imap, "lead", ebt, s)
        follow = vehicle(imap, "follow", ebt, s - gap)
        frame = recording(imap, [lead, follow]).frame
        events = contact_events(frame, imap)
        assert tuple(events.columns) == EVENT_COLUMNS
        if depth is None:
            assert events.empty
            continue
        event = events.iloc[0]
        assert len(events) == 1
        assert (event["vehicle_a"], event["vehicle_b"], event["kind"]) == (
            "follow", "lead", "rear-end")
        assert (event["first_step"], event["last_step"]) == (0, 9)
        assert event["duration_s"] == pytest.approx(1.0)
        assert event["max_depth_m"] == pytest.approx(depth, abs=1e-6)
        assert vehicle_contact(np.array(["lead", "follow", "other"]), events).tolist() == [
            True, True, False]


def test_events_are_runs_of_consecutive_steps():
    """Contact at steps 0-2, none at 3, contact at 4: two events of one pair."""
    rows = []
    for step, gap in enumerate([4.0, 4.5, 4.9, 5.5, 3.5]):
        rows += [(step, "lead", 0.0, 0.0, 0.0, 5.0, "EB", "EB_in_1"),
                 (step, "follow", -gap, 0.0, 0.0, 5.0, "EB", "EB_in_1")]
    events = contact_events(frame_of(rows), None)
    assert events[["first_step", "last_step"]].values.tolist() == [[0, 2], [4, 4]]
    assert events["max_depth_m"].tolist() == pytest.approx([1.0, 1.5])
    summary = contact_summary(events, 4)
    assert summary["footprint contact vehicles"] == 2
    assert summary["footprint contact share"] == pytest.approx(0.5)
    assert summary["rear-end contacts"] == 2


def test_kinds_from_approach_lane_and_heading():
    h0, h90, h180 = 0.0, np.pi / 2, np.pi
    cases = [  # approach a, b, lane a, b, centre a, heading a, centre b, heading b -> kind
        ("EB", "EB", "EB_in_1", "EB_in_1", (0, 0), h0, (4, 0), h0, "rear-end"),
        ("EB", "EB", "EB_in_1", "EB_in_0", (0, 0), h0, (3, 0.5), h0, "rear-end"),  # drifting
        ("EB", "EB", "EB_in_1", "EB_in_0", (0, 0), h0, (1, -1.5), h0, "merge"),
        ("EB", "EB", ":C_8_0", ":C_10_0", (0, 0), h0, (1, 1.2), 0.4, "merge"),
        ("EB", "NB", ":C_8_0", ":C_5_0", (0, 0), h0, (-1, -2), h90, "crossing"),
        ("WB", "NB", ":C_1_0", ":C_5_0", (0, 0), h180, (-1, -2), h90, "crossing"),
        ("EB", "WB", ":C_8_0", ":C_3_0", (0, 0), h0, (1, 1), 2.5, "head-on"),
        ("WB", "EB", "WB_in_2", "EB_in_2", (0, 0), h180, (-3, -1), h0, "head-on"),
        # a shared exit lane: one behind the other whatever their approaches
        ("NB", "WB", "out_W_0", "out_W_0", (0, 0), h180, (-4, 0), h180, "rear-end"),
    ]
    got = classify(*(np.array([c[k] for c in cases], dtype=object if k < 4 else float)
                     for k in range(8)))
    assert got.tolist() == [c[8] for c in cases]
    assert set(got) == set(KINDS)


def test_crossing_and_head_on_on_the_map(imap):
    """Vehicles placed at the crossing point of two links' centre lines, a through each."""
    def crossing_point(first, second):
        grid = np.linspace(0, 1, 1501)
        la, lb = imap.links[first].centre_line, imap.links[second].centre_line
        pa, pb = la.point_at(grid * la.length), lb.point_at(grid * lb.length)
        d = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
        i, j = np.unravel_index(d.argmin(), d.shape)
        return grid[i] * la.length, grid[j] * lb.length

    ebt, nbt = link_of(imap, "EB", "T", "EBT"), link_of(imap, "NB", "T", "NBTR")
    wbl = link_of(imap, "WB", "L", "WBL")
    for first, second, kind in ((ebt, nbt, "crossing"), (wbl, ebt, "head-on")):
        sa, sb = crossing_point(first, second)
        # both fronts 1 m past the crossing point: the boxes overlap at the crossing
        a = vehicle(imap, "a", first, sa + 1.0 + 0.5 * np.arange(5))
        b = vehicle(imap, "b", second, sb + 1.0 + 0.5 * np.arange(5))
        events = contact_events(recording(imap, [a, b]).frame, imap)
        assert events["kind"].tolist() == [kind]


def test_a_footprint_lies_along_its_own_path_as_sumo_puts_it():
    """On a left turn of radius 12 m driven at 5 m/s, the box runs from the point one length of
    travel back on the path to the front: its heading is the tangent's less half the turn over
    that length (SUMO's angle), not the tangent (the recorded heading, the last step's
    direction); before one length of travel, the path is taken to come straight along the
    first heading; a vehicle that has not moved keeps its recorded heading exactly, and one
    that backed up over its last length keeps its own."""
    radius, speed, steps = 12.0, 5.0, 60
    arc = speed * 0.1 * np.arange(steps)
    angle = arc / radius
    tangent = angle + np.pi / 2  # counter-clockwise round the origin, from (12, 0)
    frame = frame_of([(k, "turner", radius * np.cos(a), radius * np.sin(a), h, speed, "EB",
                       "") for k, (a, h) in enumerate(zip(angle, tangent))])
    heading = path_headings(frame)
    far = arc >= VEHICLE_LENGTH
    off = np.angle(np.exp(1j * (heading - tangent)))
    np.testing.assert_allclose(off[far], -VEHICLE_LENGTH / radius / 2, atol=1e-3)  # 12 deg
    # before one length: the back on the straight line behind the first row
    k = 5  # 2.5 m of travel (along the recorded positions' polyline)
    xy = frame[["x", "y"]].to_numpy()
    travel = np.hypot(*np.diff(xy[:k + 1], axis=0).T).sum()
    back = xy[0] - (VEHICLE_LENGTH - travel) * np.array([0.0, 1.0])
    front = xy[k]
    np.testing.assert_allclose(heading[k], np.arctan2(*(front - back)[::-1]), atol=1e-9)
    standing = frame_of([(k, "still", 3.0, 4.0, 0.7, 0.0, "EB", "") for k in range(5)])
    assert (path_headings(standing) == 0.7).all()
    backing = frame_of([(k, "back", 10.0 - 0.5 * k, 0.0, 0.0, 5.0, "EB", "") for k in range(30)])
    assert (path_headings(backing) == 0.0).all()  # its path runs west, it faces east


def test_sumo_s_own_angle_is_its_path_s_heading(short_recording):
    """SUMO computes a vehicle's angle from its back to its front on the lanes it drove: the
    path's heading gives SUMO's recorded heading on its ground truth."""
    frame = short_recording.frame
    moving = frame["speed"].to_numpy() > 1.0
    off = np.abs(np.angle(np.exp(1j * (path_headings(frame) - frame["heading"].to_numpy()))))
    assert np.median(off[moving]) < np.radians(0.05)
    assert np.quantile(off[moving], 0.99) < np.radians(3.0)


def test_a_standing_car_is_aligned_with_its_lane_outside_the_junction(imap):
    """A car standing on EBTR with SUMO's heading of a lane change from EBT that ended at a
    stop (30 degrees off its lane, pointing away from EBT) swings its rear into the car standing
    beside it on EBT: aligned with its lane, it touches nothing; moving, or inside the
    junction, it keeps its heading."""
    tilt = np.radians(-30.0)
    beside = vehicle(imap, "beside", link_of(imap, "EB", "T", "EBT"), np.full(10, 200.0))
    tilted = vehicle(imap, "tilted", link_of(imap, "EB", "T", "EBTR"), np.full(10, 200.0))
    tilted["heading"] = tilt
    frame = recording(imap, [beside, tilted]).frame
    assert (frame["speed"] == 0).all() and not frame["in_junction"].any()
    assert set(frame["lane_id"]) == {"EB_in_0", "EB_in_1"}
    headings = footprint_headings(frame, imap)
    np.testing.assert_allclose(headings, 0.0, atol=1e-9)
    assert contact_events(frame, imap).empty
    unaligned = contact_events(frame, None)
    assert unaligned["kind"].tolist() == ["merge"] and unaligned["duration_s"].iloc[0] == 1.0
    # moving slowly with the same tilt: the recorded heading stands
    moving = frame.assign(speed=1.0)
    assert len(contact_events(moving, imap)) == 1
    # in the junction: the recorded heading stands
    inside = frame.assign(in_junction=True)
    np.testing.assert_allclose(footprint_headings(inside, imap)[frame["vehicle_id"] == "tilted"],
                               tilt)
    # a standing car facing backwards is aligned with its lane's reverse
    backwards = frame.assign(heading=np.pi - 0.3)
    np.testing.assert_allclose(np.cos(footprint_headings(backwards, imap)), -1.0)


def test_no_contact_in_sumo_ground_truth(short_recording, imap):
    """SUMO's Krauss drivers never overlap on 400 s of the paper plan (its lane changes at the
    stop line tilt standing cars, which the lane alignment straightens); docs/metrics.md gives
    the few short start-up overlaps of the 4000 s paper-scale run."""
    frame = short_recording.frame
    assert frame["speed"].lt(0.1).mean() > 0.1  # queues at red: the standing case is exercised
    events = contact_events(frame, imap)
    assert events.empty, events.to_string()
    summary = contact_summary(events, frame["vehicle_id"].nunique())
    assert summary["footprint contact share"] == 0.0


# --------------------------------------------------------------------------- the replay


def test_replay_writes_a_gif_and_an_mp4_of_the_same_frames(imap, tmp_path):
    """1.5 s of a synthetic recording at 10 frames/s: a follower 4 m behind its leader (their
    footprints overlap: red outlines) and a SUMO-driven car far behind."""
    import imageio_ffmpeg
    from PIL import Image

    from inttrajsim.figures import animate_replay

    ebt = link_of(imap, "EB", "T", "EBT")
    s = stop_line_s(imap, ebt) - 40 + 10.0 * 0.1 * np.arange(30)
    sumo = vehicle(imap, "sumo-car", ebt, s - 25.0).assign(controller="sumo")
    rec = recording(imap, [vehicle(imap, "lead", ebt, s), vehicle(imap, "follow", ebt, s - 4.0),
                           sumo])
    gif = animate_replay(imap, {"synthetic": rec}, tmp_path / "replay.gif", start_s=0.5,
                         duration_s=1.5)
    mp4 = tmp_path / "replay.mp4"
    assert gif == tmp_path / "replay.gif" and mp4.is_file()
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".tmp"]
    with Image.open(gif) as image:
        assert image.n_frames == 15
        pixels = np.asarray(image.convert("RGB"))
    red = (pixels[..., 0] > 230) & (pixels[..., 1] < 40) & (pixels[..., 2] < 40)
    grey = (np.abs(pixels.astype(int) - [0x63, 0x63, 0x63]).max(axis=-1) < 8)
    assert red.sum() > 20 and grey.sum() > 20
    data = mp4.read_bytes()
    assert len(data) > 1000 and data[4:8] == b"ftyp"
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(mp4))
    assert frames == 15
