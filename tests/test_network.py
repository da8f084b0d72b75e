"""The compiled network, the IntersectionMap and the signal plan `paper` (docs/DESIGN.md section 3)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from inttrajsim.geometry import Polyline, PolylineSet
from inttrajsim.intersection_map import STUDY_HALF_WIDTH
from inttrajsim.scenario import compile_network

EXPECTED_LABELS = {
    "EB_in_0": "EBTR", "EB_in_1": "EBT", "EB_in_2": "EBL",
    "WB_in_0": "WBTR", "WB_in_1": "WBT", "WB_in_2": "WBL",
    "NB_in_0": "NBTR", "NB_in_1": "NBL",
}
#: Which approach lanes carry each of the nine movements, and only those.
EXPECTED_MOVEMENT_LANES = {
    ("EB", "L"): {"EBL"}, ("EB", "T"): {"EBT", "EBTR"}, ("EB", "R"): {"EBTR"},
    ("WB", "L"): {"WBL"}, ("WB", "T"): {"WBT", "WBTR"}, ("WB", "R"): {"WBTR"},
    ("NB", "L"): {"NBL"}, ("NB", "T"): {"NBTR"}, ("NB", "R"): {"NBTR"},
}
EXPECTED_EXIT_LANES = {"WB_out": 2, "EB_out": 2, "SB_out": 1, "NB_out": 2}


def test_network_compiles_into_a_cache_keyed_by_its_sources(imap):
    path = compile_network()
    assert path.exists() and path == imap.net_file
    assert compile_network() == path  # second call reuses the cache
    assert "net-" in path.parent.name


def test_lane_counts_labels_and_no_southbound_approach(imap):
    approach = {lid: lane.label for lid, lane in imap.lanes.items() if lane.kind == "approach"}
    assert approach == EXPECTED_LABELS
    exits = {}
    for lane in imap.lanes.values():
        if lane.kind == "exit":
            exits[lane.edge_id] = exits.get(lane.edge_id, 0) + 1
    assert exits == EXPECTED_EXIT_LANES
    assert not any(label.startswith("SB") for label in imap.approach_lanes)
    for lane in imap.lanes.values():
        if lane.kind != "internal":
            assert lane.width == pytest.approx(3.2)
            expected = 13.41 if lane.edge_id[:2] in ("EB", "WB") else 11.18
            assert lane.speed == pytest.approx(expected)


def test_nine_movements_each_only_from_its_lanes(imap):
    served = {key: {imap.lanes[imap.links[i].from_lane].label for i in links}
              for key, links in imap.movements.items()}
    assert served == EXPECTED_MOVEMENT_LANES
    assert imap.movement_of_route(("EB_in", "NB_out")) == ("EB", "L")
    assert imap.movement_of_route(("NB_in", "EB_out")) == ("NB", "R")
    with pytest.raises(ValueError):
        imap.movement_of_route(("EB_in", "WB_out"))  # no U-turns


def test_geometry_centre_stop_lines_and_exit_boundaries(imap):
    assert imap.in_junction(np.zeros((1, 2)))[0]
    for lane_id, ends in imap.stop_lines.items():
        end = imap.lanes[lane_id].centre_line.points[-1]
        np.testing.assert_allclose(ends.mean(axis=0), end, atol=1e-9)
        assert np.linalg.norm(ends[0] - ends[1]) == pytest.approx(3.2)
    for edge_id, seg in imap.exit_boundaries.items():
        np.testing.assert_allclose(np.max(np.abs(seg), axis=1), STUDY_HALF_WIDTH, atol=1e-6)
        assert np.linalg.norm(seg[0] - seg[1]) == pytest.approx(3.2 * EXPECTED_EXIT_LANES[edge_id])


def test_route_centre_lines_run_from_leg_end_through_the_junction(imap):
    for link in imap.links:
        pts = link.centre_line.points
        assert np.max(np.abs(pts[0])) == pytest.approx(250.0)
        assert np.max(np.abs(pts[-1])) == pytest.approx(250.0)
        gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        assert gaps.max() < 250.0
        assert imap.in_junction(link.centre_line.point_at(
            np.linspace(0, link.centre_line.length, 400))).any()
        # each of its lanes' centre lines lies on the route's centre line
        for lane_id in link.lanes:
            proj = link.centre_line.project(imap.lanes[lane_id].centre_line.points)
            assert np.abs(proj.offset).max() < 1e-6


def test_map_matching_of_synthetic_positions(imap):
    leg = [lid for lid, lane in imap.lanes.items() if lane.kind != "internal"]
    mids = np.array([imap.lanes[lid].centre_line.point_at(imap.lanes[lid].centre_line.length / 2)
                     for lid in leg])
    assert list(imap.match(mids).lane_id) == leg
    # 1.5 m to the side of the EBL centre line is still EBL, 1.7 m towards EBT is EBT,
    # and 2 m beyond the road's outer edge is off-lane.
    eb = imap.lanes["EB_in_2"].centre_line.point_at(100.0)
    pts = np.array([eb + [0, 1.5], eb + [0, -1.7], eb + [0, -1.6 - 3.2 * 2 - 2.0]])
    assert list(imap.match(pts).lane_id) == ["EB_in_2", "EB_in_1", ""]
    # a reversing vehicle (heading flipped) stays on its lane
    assert imap.match(eb[None], heading=np.array([np.pi])).lane_id[0] == "EB_in_2"
    # where EB through and WB left cross, the heading (or the movement) picks the lane
    eb_t = imap.links[imap.movements[("EB", "T")][1]]
    wb_l = imap.links[imap.movements[("WB", "L")][0]]
    s = eb_t.centre_line.project(np.zeros((1, 2))).s
    crossing = wb_l.centre_line.project(eb_t.centre_line.point_at(s))
    point = wb_l.centre_line.point_at(crossing.s)
    east = imap.match(point, heading=np.array([0.0]))
    assert east.lane_id[0] in eb_t.via
    code = imap.movement_code(np.array(["WB"]), np.array(["L"]))
    assert imap.match(point, heading=np.array([0.0]), movement=code).lane_id[0] in wb_l.via


def test_projection_onto_a_route(imap):
    link = imap.links[imap.movements[("NB", "T")][0]]
    pts = link.centre_line.point_at(np.array([10.0, 240.0, 400.0])) + [1.0, 0.0]
    proj = link.centre_line.project(pts)
    np.testing.assert_allclose(proj.s, [10.0, 240.0, 400.0], atol=1e-9)
    np.testing.assert_allclose(proj.offset, -1.0, atol=1e-9)  # east of a northbound line = right
    np.testing.assert_allclose(proj.tangent, [[0.0, 1.0]] * 3, atol=1e-9)


def test_projection_onto_several_polylines_at_once():
    """Padding the shorter polylines' segments changes nothing: each column is the projection
    onto that polyline alone (a straight line and an L of two segments, known answers; past an
    end the offset is the lateral part of the gap)."""
    straight = Polyline(np.array([[0.0, 0.0], [10.0, 0.0]]))
    corner = Polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))
    points = np.array([[5.0, 2.0], [12.0, 5.0], [-3.0, -1.0]])
    s, offset, tangent = PolylineSet((straight, corner)).project(points)
    np.testing.assert_allclose(s, [[5.0, 5.0], [10.0, 15.0], [0.0, 0.0]])
    np.testing.assert_allclose(offset, [[2.0, 2.0], [5.0, -2.0], [-1.0, -1.0]])
    np.testing.assert_allclose(tangent[1], [[1.0, 0.0], [0.0, 1.0]])
    for k, line in enumerate((straight, corner)):
        alone = line.project(points)
        assert np.array_equal(alone.s, s[:, k]) and np.array_equal(alone.offset, offset[:, k])


def test_points_along_several_polylines_at_once(imap):
    """PolylineSet.point_at gives np.interp's bits along each row's own polyline: inside, at
    the knots and clamped past both ends (the map's routes, random rows)."""
    routes = tuple(link.centre_line for link in imap.links)
    rng = np.random.default_rng(3)
    line = rng.integers(0, len(routes), 300)
    s = rng.uniform(-20.0, 320.0, (300, 7))
    s[:20, 0] = [routes[k].cumulative[1] for k in line[:20]]  # exactly on a knot
    s[20:40, 1] = [routes[k].length for k in line[20:40]]  # exactly at the end
    points = PolylineSet(routes).point_at(line, s)
    for i in range(len(line)):
        ref = routes[line[i]]
        expected = np.stack([np.interp(s[i], ref.cumulative, ref.points[:, c]) for c in (0, 1)], -1)
        assert np.array_equal(points[i], expected)
    straight = Polyline(np.array([[0.0, 0.0], [10.0, 0.0]]))
    np.testing.assert_array_equal(straight.point_at(np.array([-1.0, 4.0, 11.0])),
                                  [[0.0, 0.0], [4.0, 0.0], [10.0, 0.0]])
    np.testing.assert_array_equal(straight.point_at(2.5), [2.5, 0.0])


def test_map_queries_refuse_what_has_no_answer(imap):
    with pytest.raises(ValueError, match="positions must be finite"):
        imap.match(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match="movement codes"):
        imap.match(np.zeros((1, 2)), movement=np.array([len(imap.movement_keys)]))
    with pytest.raises(ValueError, match="two distinct points"):
        Polyline(np.array([[1.0, 2.0], [1.0, 2.0]]))
    routes = PolylineSet(tuple(link.centre_line for link in imap.links))
    with pytest.raises(ValueError, match="polyline indices"):
        routes.point_at(np.array([len(imap.links)]), np.zeros((1, 3)))


def _requests(net_file):
    logic = ET.parse(net_file).getroot().find("junction[@id='C']")
    return {int(r.get("index")): r.get("response")[::-1] for r in logic.iter("request")}


def test_plan_paper_wb_left_permissive_eb_left_protected(imap, paper_plan):
    assert paper_plan.cycle == pytest.approx(92.0)
    assert imap.n_links == 11
    (wbl,) = imap.movements[("WB", "L")]
    (ebl,) = imap.movements[("EB", "L")]
    eb_through_right = [*imap.movements[("EB", "T")], *imap.movements[("EB", "R")]]
    wb_through = list(imap.movements[("WB", "T")])
    wbl_states = {p.state[wbl] for p in paper_plan.phases}
    assert "g" in wbl_states and "G" not in wbl_states
    for phase in paper_plan.phases:
        if phase.state[wbl] == "g":  # permissive while EB through/right may go
            assert all(phase.state[i] in "Gg" for i in eb_through_right)
        if phase.state[ebl] in "Gg":  # protected: its opposing through traffic is red
            assert phase.state[ebl] == "G"
            assert all(phase.state[i] == "r" for i in wb_through)
    # netconvert's right of way: the WB left yields to EB through and right
    response = _requests(imap.net_file)[wbl]
    assert all(response[i] == "1" for i in eb_through_right)


def test_the_loops_fused_map_queries_give_the_plain_ones_bit_for_bit(imap):
    """``placements`` (the loop's placement of its vehicles) and ``links.track_links`` (the
    learned driver's link tracking) are compiled fusions of plain queries: the same numbers, to
    the bit, on random positions over the study area and beyond (every movement, every heading,
    previous link states of every kind, positions in and around the junction)."""
    from inttrajsim.links import LinkRule, carry_links, observed_links, track_links

    rng = np.random.default_rng(4)
    xy = np.r_[rng.uniform(-80.0, 80.0, (3000, 2)), rng.uniform(-15.0, 15.0, (2000, 2)),
               imap.junction_polygon]  # the polygon's own corners: on its boundary
    n = len(xy)
    movement = rng.integers(0, len(imap.movement_keys), n)
    distance, along = imap.placements(xy, movement)
    assert np.array_equal(distance, imap.nearest_lane(xy)[1])
    assert np.array_equal(along, imap.route_position(xy, movement))

    heading = rng.uniform(-np.pi, np.pi, n)
    movement[::7] = -1
    previous_link = rng.integers(-1, imap.n_links, n)
    previous_exit = rng.random(n) < 0.3
    rule = LinkRule.from_map(imap)
    lane, _ = imap.nearest_lane(xy, heading, movement)
    observed, on_exit = observed_links(rule, lane, imap.in_junction(xy), movement)
    link, reached = carry_links(observed, on_exit, previous_link, previous_exit)
    fused, fused_reached, code = track_links(rule, imap, xy, heading, movement,
                                             2 * previous_link + previous_exit)
    assert np.array_equal(fused, link) and np.array_equal(fused_reached, reached)
    assert np.array_equal(code, 2 * link + reached)
    assert on_exit.any() and (observed >= 0).any() and (observed < 0).any()


def test_link_tracking_over_consecutive_scenes_is_tracking_them_one_by_one(imap):
    """``links.track_links_over`` (the learned driver tracks the scenes between its replanning
    steps in one pass) gives, row for row, what ``track_links`` gives scene after scene, with
    vehicles entering, leaving and coming back (forgotten while away)."""
    from inttrajsim.links import NO_LINK_CODE, LinkRule, track_links, track_links_over

    rng = np.random.default_rng(5)
    rule, names = LinkRule.from_map(imap), [f"v{k}" for k in range(12)]
    movement_of = rng.integers(-1, len(imap.movement_keys), len(names))
    scenes = []
    for _ in range(9):
        ids = [v for v in names if rng.random() < 0.7]
        k = np.array([names.index(v) for v in ids], dtype=np.int64)
        scenes.append((ids, rng.uniform(-25.0, 25.0, (len(ids), 2)),
                       rng.uniform(-np.pi, np.pi, len(ids)), movement_of[k]))
    before = {v: int(c) for v, c in zip(names[:6], rng.integers(-2, 2 * imap.n_links, 6))}
    state, expected = dict(before), []
    for ids, xy, heading, movement in scenes:
        link, reached, code = track_links(rule, imap, xy, heading, movement,
                                          np.array([state.get(v, NO_LINK_CODE) for v in ids]))
        expected.append((link, reached, code))
        state = dict(zip(ids, code.tolist()))
    index = {v: k for k, v in enumerate(names)}
    vehicle = np.array([index[v] for ids, *_ in scenes for v in ids])
    bounds = np.cumsum([0, *(len(ids) for ids, *_ in scenes)])
    link, reached, code = track_links_over(
        rule, imap, np.concatenate([s[1] for s in scenes]), np.concatenate([s[2] for s in scenes]),
        np.concatenate([s[3] for s in scenes]), vehicle, bounds,
        np.array([before.get(v, NO_LINK_CODE) for v in names]), np.ones(len(names), bool))
    for j, (want_link, want_reached, want_code) in enumerate(expected):
        rows = slice(bounds[j], bounds[j + 1])
        assert np.array_equal(link[rows], want_link)
        assert np.array_equal(reached[rows], want_reached)
        assert np.array_equal(code[rows], want_code)
    assert (link >= 0).any() and reached.any()
