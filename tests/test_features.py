"""Scene features and the exemplar dataset: shapes, invariance, no leak, masks, polylines, cache."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from inttrajsim.dataset import count_exemplars, load_exemplars, recording_exemplars, time_split
from inttrajsim.features import (APPROACH_RANGE, ATTENTION_RADIUS, FUTURE_STEPS, HISTORY_STEPS,
                                 SIGNAL_CLASSES, WINDOW, Approaching, FeatureMap, Features,
                                 Scene, build_features, feature_shapes)
from inttrajsim.geometry import Polyline
from inttrajsim.links import LinkRule, carry_links, observed_links
from inttrajsim.recording import Recording, write_recording
from inttrajsim.constants import STEP_LENGTH

#: A state with every link protected green (only the geometry matters in most tests).
ALL_GREEN = "G" * 11


@pytest.fixture(scope="module")
def fmap(imap):
    return FeatureMap.from_map(imap)


@pytest.fixture(scope="module")
def exemplars(short_recording, imap, fmap):
    return recording_exemplars(short_recording, imap, fmap)


def track(end_xy, velocity, n_valid=WINDOW):
    """Positions at t-21..t of a vehicle moving at ``velocity`` (m/s) to ``end_xy``."""
    k = np.arange(-WINDOW + 1, 1)[:, None] * STEP_LENGTH
    positions = np.asarray(end_xy, float) + np.asarray(velocity, float) * k
    return positions, np.arange(WINDOW) >= WINDOW - n_valid


def scene_of(imap, fmap, vehicles, state=ALL_GREEN):
    """A live scene as the closed loop builds it: map matching, link tracking, one state."""
    positions = np.stack([v[0] for v in vehicles])
    valid = np.stack([v[1] for v in vehicles])
    movement = imap.movement_code([v[2] for v in vehicles], [v[3] for v in vehicles])
    cur = positions[:, -1]
    heading = np.arctan2(*(cur - positions[:, -2]).T[::-1])
    match = imap.match(cur, heading, movement)
    link, on_exit = observed_links(LinkRule.from_map(imap), match.lane_index, match.in_junction,
                                   movement)
    n = len(vehicles)
    link, reached = carry_links(link, on_exit, np.full(n, -1), np.zeros(n, bool))
    return Scene.single(positions, valid, movement, link, reached, state)


def test_shapes_and_dtypes(imap, fmap, exemplars):
    scene = scene_of(imap, fmap, [(*track((-40.0, -8.0), (10.0, 0.0)), "EB", "T"),
                                  (*track((-20.0, -8.0), (8.0, 0.0), 5), "EB", "T")])
    feats = build_features(fmap, scene)
    for name, (shape, dtype) in feature_shapes().items():
        arr = getattr(feats, name)
        assert arr.shape == (2, *shape) and arr.dtype == dtype, name
        assert exemplars.arrays[name].shape[1:] == shape and exemplars.arrays[name].dtype == dtype
        assert np.isfinite(arr).all() if arr.dtype == np.float32 else True
    assert exemplars.arrays["future"].shape[1:] == (FUTURE_STEPS, 2)
    assert exemplars.arrays["future"].dtype == np.float32
    assert set(Features.names()) == set(feature_shapes())


def test_history_is_relative_and_causal_with_masks(imap, fmap):
    positions, valid = track((-40.0, -8.0), (10.0, 0.0), n_valid=5)
    feats = build_features(fmap, scene_of(imap, fmap, [(positions, valid, "EB", "T")]))
    h, m = feats.history[0], feats.history_mask[0]
    assert m.sum() == 5 and m[-5:].all()
    np.testing.assert_allclose(h[-1, :2], 0.0)
    np.testing.assert_allclose(h[-5:, 0], [-4.0, -3.0, -2.0, -1.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(h[-4:, 2], 10.0, atol=1e-3)  # velocity needs one earlier step
    assert h[-5, 2] == 0.0 and (h[-5:-3, 4] == 0.0).all()  # ... acceleration two
    assert (h[~m] == 0).all()


def test_translating_the_whole_scene_changes_no_feature(short_recording, imap, fmap, exemplars):
    frame = short_recording.frame
    d = np.array([1234.5, -678.25])
    moved = frame.copy()
    moved["x"] += d[0]
    moved["y"] += d[1]
    moved_map = dataclasses.replace(
        fmap, routes=tuple(Polyline(r.points + d) for r in fmap.routes),
        stop_lines=fmap.stop_lines + d, origin=fmap.origin + d)
    far = short_recording.approaching.copy()
    far["x"] += d[0]
    far["y"] += d[1]
    other = recording_exemplars(Recording(moved, short_recording.meta, far), imap, moved_map)
    assert len(other) == len(exemplars)
    for name, arr in exemplars.arrays.items():
        if arr.dtype == np.float32:
            np.testing.assert_allclose(other.arrays[name], arr, atol=2e-3, rtol=0, err_msg=name)
        else:
            np.testing.assert_array_equal(other.arrays[name], arr, err_msg=name)
    assert exemplars.arrays["neighbour_mask"][:, 0].mean() > 0.3  # real neighbours were compared
    assert exemplars.arrays["approach_mask"][:, 1].any()  # and approaching streams


def test_no_input_feature_sees_the_future(short_recording, imap, fmap, exemplars):
    frame = short_recording.frame
    t0 = int(np.median(frame["step"]))
    later = frame["step"] > t0
    changed = frame.copy()
    rng = np.random.default_rng(0)
    changed.loc[later, "x"] += rng.normal(0, 5, later.sum())
    changed.loc[later, "y"] += rng.normal(0, 5, later.sum())
    far = short_recording.approaching.copy()
    far_later = far["step"] > t0
    for column in ("x", "y", "speed"):
        far.loc[far_later, column] += rng.normal(0, 5, far_later.sum())
    other = recording_exemplars(Recording(changed, short_recording.meta, far), imap, fmap)
    upto = exemplars.arrays["step"] <= t0
    assert upto.sum() > 1000
    for name in Features.names():
        np.testing.assert_array_equal(other.arrays[name][upto], exemplars.arrays[name][upto],
                                      err_msg=name)
    assert not np.allclose(other.arrays["future"][upto], exemplars.arrays["future"][upto])


def test_neighbours_are_the_nearest_ahead_in_lane_and_absent_ones_masked(imap, fmap):
    actor = (*track((-50.0, -8.0), (10.0, 0.0)), "EB", "T")
    alone = build_features(fmap, scene_of(imap, fmap, [actor]))
    assert not alone.neighbour_mask.any() and not alone.neighbour_step_mask.any()
    assert (alone.neighbours == 0).all()

    others = [
        (*track((-20.0, -8.0), (6.0, 0.0), n_valid=8), "EB", "R"),  # 30 m ahead, same lane
        (*track((-35.0, -8.0), (8.0, 0.0)), "EB", "T"),  # 15 m ahead, same lane
        (*track((-45.0, -8.0), (8.0, 0.0)), "EB", "T"),  # 5 m ahead: the nearest
        (*track((-55.0, -8.0), (8.0, 0.0)), "EB", "T"),  # behind
        (*track((-40.0, -4.8), (8.0, 0.0)), "EB", "T"),  # next lane
        (*track((45.0, 1.6), (-8.0, 0.0)), "WB", "T"),  # oncoming
    ]
    feats = build_features(fmap, scene_of(imap, fmap, [actor, *others]), actors=np.array([0]))
    assert feats.neighbour_mask[0].tolist() == [True, True]
    np.testing.assert_allclose(feats.neighbours[0, :, -1, :2], [[5.0, 0.0], [15.0, 0.0]],
                               atol=1e-4)
    np.testing.assert_allclose(feats.neighbours[0, 0, -1, 2:4], [-2.0, 0.0], atol=1e-3)

    only_far = build_features(fmap, scene_of(imap, fmap, [actor, others[0], others[3]]),
                              actors=np.array([0]))
    assert only_far.neighbour_mask[0].tolist() == [True, False]
    assert only_far.neighbour_step_mask[0, 0].sum() == 8  # its short history is masked too
    assert (only_far.neighbours[0, 1] == 0).all() and not only_far.neighbour_step_mask[0, 1].any()

    beyond = (*track((-50.0 + ATTENTION_RADIUS + 1.0, -8.0), (8.0, 0.0)), "EB", "T")
    assert not build_features(fmap, scene_of(imap, fmap, [actor, beyond]),
                              actors=np.array([0])).neighbour_mask.any()


def test_foes_are_the_nearest_vehicles_on_crossing_links_that_are_not_held_by_a_red(imap, fmap):
    """A WB left turner 2 m past its stop line (x = 10.4) yields to EB through traffic: the
    oncoming cars are its foes, nearest first; a car in its own lane, a car that left on its
    exit lane, a NB car standing behind its red stop line (y = -13.6) and one beyond the
    attention radius are not. The same NB car is a foe once past its line, or at green."""
    state = "G" * 3 + "g" + "r" * 3 + "G" * 4  # WB left permissive, NB red, EB green
    wbl = (*track((8.4, 1.6), (-4.0, 0.0)), "WB", "L")
    near = (*track((-17.2, -4.8), (12.0, 0.0)), "EB", "T")  # 10 m before the EB line
    far = (*track((-37.2, -8.0), (12.0, 0.0)), "EB", "T")  # 30 m before it
    beyond = (*track((8.4 - ATTENTION_RADIUS - 1.0, -4.8), (12.0, 0.0)), "EB", "T")
    leader = (*track((4.4, 1.6), (-4.0, 0.0)), "WB", "L")  # ahead in its own lane
    nb_waiting = (*track((4.8, -15.6), (0.0, 0.0)), "NB", "T")  # 2 m behind its red line
    vehicles = [wbl, far, near, beyond, leader, nb_waiting]
    feats = build_features(fmap, scene_of(imap, fmap, vehicles, state), actors=np.array([0]))
    assert feats.foe_mask[0].tolist() == [True, True]
    np.testing.assert_allclose(feats.foes[0, :, -1, :2], [[-25.6, -6.4], [-45.6, -9.6]],
                               atol=1e-4)
    np.testing.assert_allclose(feats.foes[0, 0, -1, 2:4], [16.0, 0.0], atol=1e-3)  # relative
    assert feats.neighbour_mask[0].tolist() == [True, False]  # the leader, not a foe

    alone = build_features(fmap, scene_of(imap, fmap, [wbl, leader, nb_waiting], state),
                           actors=np.array([0]))
    assert not alone.foe_mask.any() and (alone.foes == 0).all()
    nb_green = build_features(fmap, scene_of(imap, fmap, [wbl, nb_waiting], ALL_GREEN),
                              actors=np.array([0]))
    assert nb_green.foe_mask[0].tolist() == [True, False]
    nb_past = (*track((4.8, -11.6), (0.0, 0.0)), "NB", "T")  # 2 m past its line at red
    assert build_features(fmap, scene_of(imap, fmap, [wbl, nb_past], state),
                          actors=np.array([0])).foe_mask[0].tolist() == [True, False]


def test_the_approach_is_the_stream_a_yielding_vehicle_faces_out_to_its_range(imap, fmap):
    """A WB left turner at its permissive green sees, of the EB through cars on their way to
    the junction, the two nearest their stop line (x = -7.2), as distance along their route and
    speed: those in the scene and those not yet in the study area alike; not a car beyond
    APPROACH_RANGE, not one of its own approach, not a NB car held by its red, none in
    another scene; a vehicle that need not yield (EB through at G) is shown none."""
    state = "G" * 3 + "g" + "r" * 3 + "G" * 4  # WB left permissive, NB red, EB green
    wbl = (*track((8.4, 1.6), (-4.0, 0.0)), "WB", "L")
    near = (*track((-17.2, -4.8), (12.0, 0.0)), "EB", "T")  # in the scene, 10 m out
    xy = np.array([[-107.2, -4.8], [-157.2, -8.0], [-7.2 - APPROACH_RANGE - 5.0, -8.0],
                   [107.2, 4.8], [4.8, -113.6]])
    codes = imap.movement_code(["EB", "EB", "EB", "WB", "NB"], ["T", "T", "T", "T", "T"])
    speed = np.array([13.0, 12.0, 14.0, 13.0, 11.0])
    far = Approaching.single(xy, speed, codes, state)

    def approach(vehicles, approaching, actor=0, at=state):
        scene = dataclasses.replace(scene_of(imap, fmap, vehicles, at), approaching=approaching)
        feats = build_features(fmap, scene, actors=np.array([actor]))
        return feats.approach[0], feats.approach_mask[0]

    values, mask = approach([wbl, near], far)
    assert mask.tolist() == [True, True]
    np.testing.assert_allclose(values, [[10.0, 12.0], [100.0, 13.0]], atol=0.05)
    values, mask = approach([wbl], far)
    np.testing.assert_allclose(values, [[100.0, 13.0], [150.0, 12.0]], atol=0.05)
    values, mask = approach([wbl], dataclasses.replace(far, xy=xy[2:], speed=speed[2:],
                                                       movement=codes[2:], signal=far.signal[2:]))
    assert not mask.any() and (values == 0).all()
    assert not approach([wbl, near], far, actor=1)[1].any()  # EB through at G yields to none
    assert not approach([wbl], None)[1].any()

    stacked = Scene(*(np.concatenate([getattr(one, f) for one in (
        scene_of(imap, fmap, [wbl], state), scene_of(imap, fmap, [wbl], state))])
        for f in ("positions", "valid", "movement", "link", "reached_exit", "signal")),
        scene=np.array([4, 9]),
        approaching=dataclasses.replace(far, xy=xy[:1], speed=speed[:1], movement=codes[:1],
                                        signal=far.signal[:1], scene=np.array([9])))
    feats = build_features(fmap, stacked)
    assert feats.approach_mask.tolist() == [[False, False], [True, False]]
    with pytest.raises(ValueError, match="scene ids too"):
        build_features(fmap, dataclasses.replace(stacked, approaching=far))


def test_only_a_vehicle_that_must_yield_is_shown_foes(imap, fmap):
    """Before its stop line a vehicle sees foes only at a permissive green: at r, y or G the
    signal alone decides; past its line (in the junction) it sees them whatever the signal."""
    before = (*track((20.4, 1.6), (-4.0, 0.0)), "WB", "L")  # 10 m before its line (x = 10.4)
    inside = (*track((8.4, 1.6), (-4.0, 0.0)), "WB", "L")  # 2 m past it
    oncoming = (*track((-17.2, -4.8), (12.0, 0.0)), "EB", "T")
    for wb_left, shown_before in (("g", True), ("G", False), ("y", False), ("r", False)):
        state = "G" * 3 + wb_left + "G" * 7
        for actor, shown in ((before, shown_before), (inside, True)):
            feats = build_features(fmap, scene_of(imap, fmap, [actor, oncoming], state),
                                   actors=np.array([0]))
            assert feats.foe_mask[0, 0] == shown, (wb_left, actor[0][-1])


def test_neighbours_are_looked_for_only_within_each_scene(imap, fmap):
    """Stacked scenes of different sizes (the training path): a vehicle 5 m ahead in another
    scene is no neighbour, one in the actor's own scene is (the actor is that of the vehicle
    behind it); in one scene the vehicle ahead is the actor's neighbour."""
    actor = (*track((-50.0, -8.0), (10.0, 0.0)), "EB", "T")
    ahead = (*track((-45.0, -8.0), (8.0, 0.0)), "EB", "T")
    behind = (*track((-60.0, -8.0), (8.0, 0.0)), "EB", "T")
    one = scene_of(imap, fmap, [actor, behind])
    other = scene_of(imap, fmap, [ahead])
    stacked = Scene(*(np.concatenate([getattr(one, f), getattr(other, f)])
                      for f in ("positions", "valid", "movement", "link", "reached_exit",
                                "signal")), scene=np.array([7, 7, 3]))
    feats = build_features(fmap, stacked)
    assert feats.neighbour_mask.tolist() == [[False, False], [True, False], [False, False]]
    np.testing.assert_allclose(feats.neighbours[1, 0, -1, :2], [10.0, 0.0], atol=1e-4)
    together = dataclasses.replace(stacked, scene=np.array([7, 7, 7]))
    assert build_features(fmap, together, np.array([0])).neighbour_mask[0].tolist() == [True,
                                                                                        False]


def test_an_unknown_signal_state_is_refused(imap, fmap):
    actor = (*track((-50.0, -8.0), (10.0, 0.0)), "EB", "T")
    with pytest.raises(ValueError, match=r"signal states \['o'\] are none of"):
        build_features(fmap, scene_of(imap, fmap, [actor], state="o" * 11))


def test_bad_scene_input_is_refused_with_the_reason(imap, fmap):
    actor = (*track((-50.0, -8.0), (10.0, 0.0)), "EB", "T")
    scene = scene_of(imap, fmap, [actor])
    with pytest.raises(ValueError, match="scene links must be one per vehicle"):
        build_features(fmap, dataclasses.replace(scene, link=np.array([fmap.n_links])))
    broken = scene.positions.copy()
    broken[0, -3] = np.nan
    with pytest.raises(ValueError, match="a position marked valid is not finite"):
        build_features(fmap, dataclasses.replace(scene, positions=broken))
    as_objects = dataclasses.replace(scene, signal=np.asarray(scene.signal, dtype=object))
    assert np.array_equal(build_features(fmap, as_objects).signal,
                          build_features(fmap, scene).signal)


def test_polylines_follow_the_route_through_the_junction(imap, fmap):
    # a westbound left turner 4.6 m before its stop line (x = 10.4) on WB_in_2 (y = 1.6)
    actor = (*track((15.0, 1.6), (-8.0, 0.0)), "WB", "L")
    feats = build_features(fmap, scene_of(imap, fmap, [actor]))
    link = imap.links[imap.movements[("WB", "L")][0]]
    lanes = feats.lanes[0].reshape(-1, 5).astype(np.float64)
    starts = lanes[:, :2] + [15.0, 1.6]
    assert feats.lane_mask[0].all()
    np.testing.assert_allclose(link.centre_line.project(starts).offset, 0.0, atol=1e-4)
    ends = starts + lanes[:, 2:3] * lanes[:, [4, 3]]  # start + length * (cos, sin)
    np.testing.assert_allclose(ends[:-1], starts[1:], atol=1e-4)  # connected vectors
    np.testing.assert_allclose(np.hypot(lanes[:, 3], lanes[:, 4]), 1.0, atol=1e-5)
    assert (lanes[:, 2] <= 4.0 + 1e-5).all() and (lanes[:, 2] > 3.5).all()
    assert imap.in_junction(starts).sum() >= 3  # into the junction...
    angle = np.unwrap(np.arctan2(lanes[:, 3], lanes[:, 4]))
    assert angle[0] == pytest.approx(np.pi, abs=0.05)  # ... starting westward
    assert np.all(np.diff(angle) >= -1e-6) and angle[-1] - angle[0] > np.radians(30)  # left
    # the stop line of its lane, ahead at 4.6 m, and the link's state (permissive green)
    state = "".join("g" if i == link.index else "r" for i in range(imap.n_links))
    feats = build_features(fmap, scene_of(imap, fmap, [actor], state))
    np.testing.assert_allclose(feats.signal[0, :4], [-4.6, -1.6, -4.6, 1.6], atol=1e-4)
    assert feats.signal[0, 4:].tolist() == [0, 0, 1, 0]


def test_signal_one_hot_and_kinematics_agree_with_the_recording(short_recording, exemplars):
    frame = short_recording.frame
    rows = frame.set_index(["vehicle_id", "step"])
    ids = np.asarray(exemplars.meta["vehicle_ids"])[exemplars.arrays["vehicle"]]
    recorded = rows.loc[list(zip(ids, exemplars.arrays["step"]))]
    onehot = exemplars.arrays["signal"][:, 4:]
    expected = np.array([[c == k for k in SIGNAL_CLASSES] for c in recorded["signal"]])
    np.testing.assert_array_equal(onehot.astype(bool), expected)
    assert (recorded["signal"] == "").any() and (recorded["signal"] == "r").any()
    speed = np.hypot(*exemplars.arrays["history"][:, -1, 2:4].T)
    np.testing.assert_allclose(speed, recorded["speed"], atol=1e-3)


def test_dataset_count_cache_and_time_split(short_recording, imap, tmp_path, monkeypatch):
    frame = short_recording.frame
    per_vehicle = frame.groupby("vehicle_id").size()
    expected = int(np.clip(per_vehicle - (HISTORY_STEPS - 1) - FUTURE_STEPS, 0, None).sum())
    assert count_exemplars(frame) == expected
    rec = tmp_path / "rec"
    write_recording(short_recording, rec)
    monkeypatch.setenv("INTTRAJSIM_CACHE", str(tmp_path / "cache"))
    first = load_exemplars(rec, imap, progress=False)
    assert len(first) == expected
    (folder,) = (tmp_path / "cache").glob("features-*")
    again = load_exemplars(rec, imap, progress=False)  # from the cache
    np.testing.assert_array_equal(again.arrays["neighbours"], first.arrays["neighbours"])
    (folder / "history.npy").write_bytes(b"truncated")  # a damaged cache is rebuilt
    rebuilt = load_exemplars(rec, imap, progress=False)
    np.testing.assert_array_equal(rebuilt.arrays["history"], first.arrays["history"])

    steps = first.arrays["step"]
    train, val = time_split(steps, 0.1)
    assert len(val) > 0 and len(train) > 0.8 * len(steps)
    assert steps[train].max() + FUTURE_STEPS < steps[val].min()  # no training target in val
    assert np.all(np.diff(steps) >= 0)  # exemplars are stored in time order
