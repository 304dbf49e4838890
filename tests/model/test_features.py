import math

import numpy as np

from lap_vehicle.features import FEATURE_SHAPES, NEIGHBOR_IDS_KEY, TARGET_SHAPES, build_features, build_targets
from lap_vehicle.features.snapshot import AgentHistory, EgoState, LanePolyline, SceneSnapshot, StaticObject
from model.synthetic import random_scene


def _agent(aid, x, y, heading=0.0, valid=None):
    n = 21
    return AgentHistory(
        id=aid, kind=0, length=4.5, width=1.8,
        xy=np.tile([x, y], (n, 1)).astype(float), heading=np.full(n, heading),
        velocity=np.tile([math.cos(heading), math.sin(heading)], (n, 1)) * 5.0,
        valid=np.ones(n, bool) if valid is None else valid,
    )


def test_shapes_dtypes_and_padding():
    rng = np.random.default_rng(0)
    for n_agents in (0, 3, 50):
        snap, _, _ = random_scene(rng, n_agents=n_agents)
        f = build_features(snap)
        for k, (shape, dtype) in FEATURE_SHAPES.items():
            assert f[k].shape == shape and f[k].dtype == np.dtype(dtype), k
        m = f["neighbor_agents_mask"]
        assert np.all(f["neighbor_agents_past"][~m] == 0)
        assert np.all(f["lanes"][~f["lanes_mask"]] == 0)
        assert np.all(f["route_lanes"][~f["route_lanes_mask"]] == 0)
        assert np.all(f["static_objects"][~f["static_objects_mask"]] == 0)
        assert (f[NEIGHBOR_IDS_KEY] >= 0).sum() == m[:, -1].sum() == min(n_agents, 32) or n_agents == 50


def test_ego_frame_and_nearest_first():
    # ego at (100, 50) facing north: a car 10 m north is 10 m ahead, one 5 m east is 5 m to the right
    ego = EgoState(x=100.0, y=50.0, heading=math.pi / 2, vx=3.0)
    lane = LanePolyline(id=1, centerline=np.array([[100.0, 0.0], [100.0, 200.0]]),
                        left_boundary=np.array([[98.0, 0.0], [98.0, 200.0]]),
                        right_boundary=np.array([[102.0, 0.0], [102.0, 200.0]]), speed_limit=10.0)
    snap = SceneSnapshot(0.0, ego, agents=[_agent(7, 100.0, 60.0, math.pi / 2), _agent(3, 105.0, 50.0, math.pi)],
                         lanes=[lane], route_lane_ids=[1], static_objects=[StaticObject(100.0, 40.0, 0.0, 1.0, 1.0, 0)])
    f = build_features(snap)
    assert list(f[NEIGHBOR_IDS_KEY][:3]) == [3, 7, -1]
    a3, a7 = f["neighbor_agents_past"][0, -1], f["neighbor_agents_past"][1, -1]
    np.testing.assert_allclose(a3[:4], [0.0, -5.0, 0.0, 1.0], atol=1e-5)  # heading west = +90 deg rel.
    np.testing.assert_allclose(a7[:6], [10.0, 0.0, 1.0, 0.0, 5.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(f["static_objects"][0, :4], [-10.0, 0.0, 0.0, -1.0], atol=1e-5)
    lanes = f["lanes"][f["lanes_mask"]]
    assert len(lanes) == 6  # 200 m lane -> 7 pieces of <= 30 m; the last starts > 100 m away
    np.testing.assert_allclose(lanes[:, :, 1], 0.0, atol=1e-4)  # centre line straight ahead
    np.testing.assert_allclose(lanes[:, :, 4:8], np.tile([0, 2, 0, -2], (6, 20, 1)), atol=1e-4)
    assert f["lanes_has_speed_limit"][:6].all() and f["lanes_speed_limit"][0, 0] == 10.0
    assert f["route_lanes_mask"].sum() == 6


def test_invalid_history_is_zero_and_agent_not_valid_now_is_dropped():
    ego = EgoState(0.0, 0.0, 0.0, 0.0)
    v = np.ones(21, bool)
    v[:5] = False
    gone = np.ones(21, bool)
    gone[-1] = False
    snap = SceneSnapshot(0.0, ego, agents=[_agent(1, 5.0, 0.0, valid=v), _agent(2, 3.0, 0.0, valid=gone)])
    f = build_features(snap)
    assert list(f[NEIGHBOR_IDS_KEY][:2]) == [1, -1]
    assert np.all(f["neighbor_agents_past"][0, :5] == 0) and f["neighbor_agents_mask"][0].sum() == 16


def test_targets_frame_and_validity():
    ego_pose = (10.0, 0.0, math.pi)  # facing -x
    t = np.arange(1, 81) * 0.1
    ego_future = np.stack([10.0 - 2.0 * t, np.zeros(80), np.full(80, math.pi)], -1)
    fut = np.stack([np.full(80, 0.0), np.zeros(80), np.zeros(80)], -1)
    fut[50:] = np.nan
    out = build_targets(ego_pose, ego_future, np.array([5, 9, -1]), {5: fut})
    for k, (shape, dtype) in TARGET_SHAPES.items():
        assert out[k].shape == shape and out[k].dtype == np.dtype(dtype)
    np.testing.assert_allclose(out["target"][0, :, 0], 2.0 * t, atol=1e-5)
    np.testing.assert_allclose(out["target"][0, :, 2:], np.tile([1.0, 0.0], (80, 1)), atol=1e-6)
    np.testing.assert_allclose(out["target"][1, :50, :3], np.tile([10.0, 0.0, -1.0], (50, 1)), atol=1e-5)
    assert out["target_valid"][0].all() and out["target_valid"][1].sum() == 50
    assert not out["target_valid"][2:].any() and np.all(out["target"][1, 50:] == 0)


def _same_features(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


def test_lane_cache_gives_the_same_tensors_at_every_ego_position():
    """Cut once and reused, the lanes give bit-identical features to cutting them every call."""
    import dataclasses

    from lap_vehicle.features import LaneCache

    rng = np.random.default_rng(7)
    for _ in range(6):
        snap, _, _ = random_scene(rng)
        cache = LaneCache()
        for dx in (0.0, 35.0, -60.0, 140.0, 0.0):  # the last revisits a position: served from the cache
            ego = dataclasses.replace(snap.ego, x=snap.ego.x + dx, y=snap.ego.y + 0.3 * dx)
            moved = dataclasses.replace(snap, ego=ego)
            _same_features(build_features(moved), build_features(moved, cache))


def test_lane_cache_recuts_a_changed_lane_and_keeps_the_light_state_of_the_snapshot():
    from lap_vehicle.features import LaneCache
    from lap_vehicle.features.snapshot import LIGHT_RED

    x = np.linspace(0.0, 60.0, 13)

    def lane(y, light=0, arrays=None):
        c, l_, r = arrays or (np.stack([x, 0 * x + y], 1), np.stack([x, 0 * x + y + 1.75], 1),
                               np.stack([x, 0 * x + y - 1.75], 1))
        return LanePolyline(id=1, centerline=c, left_boundary=l_, right_boundary=r, speed_limit=10.0, traffic_light=light)

    ego = EgoState(x=5.0, y=0.0, heading=0.0, vx=5.0)
    cache = LaneCache()
    first = lane(0.0)
    f0 = build_features(SceneSnapshot(0.0, ego, lanes=[first], route_lane_ids=[1]), cache)
    # the same arrays in a new lane object (a simulator rebuilds its snapshot every step), light red
    same = lane(0.0, LIGHT_RED, (first.centerline, first.left_boundary, first.right_boundary))
    f1 = build_features(SceneSnapshot(0.0, ego, lanes=[same], route_lane_ids=[1]), cache)
    np.testing.assert_array_equal(f1["lanes"][..., :8], f0["lanes"][..., :8])
    assert f1["lanes"][0, 0, 8 + LIGHT_RED] == 1.0 and f0["lanes"][0, 0, 8 + LIGHT_RED] == 0.0
    # new geometry under the same id: re-cut, not served stale
    moved = lane(3.0)
    f2 = build_features(SceneSnapshot(0.0, ego, lanes=[moved], route_lane_ids=[1]), cache)
    _same_features(f2, build_features(SceneSnapshot(0.0, ego, lanes=[moved], route_lane_ids=[1])))
    np.testing.assert_allclose(f2["lanes"][0, :, 1], 3.0, atol=1e-6)

def test_cut_trailing_padding_keeps_up_to_the_last_occupied_slot_of_each_group():
    from lap_vehicle.features import NUM_PREDICTED, cut_trailing_padding, occupied_slots

    f = build_features(random_scene(np.random.default_rng(3), n_agents=14, n_static=2)[0])
    nb_occupied = f["neighbor_agents_mask"].any(axis=1)
    expect = {"neighbors": max(NUM_PREDICTED, int(np.flatnonzero(nb_occupied)[-1]) + 1),
              "static_objects": int(np.flatnonzero(f["static_objects_mask"])[-1]) + 1,
              "lanes": int(np.flatnonzero(f["lanes_mask"])[-1]) + 1,
              "route_lanes": int(np.flatnonzero(f["route_lanes_mask"])[-1]) + 1}
    assert occupied_slots(f) == expect
    assert expect["neighbors"] > NUM_PREDICTED and expect["lanes"] < f["lanes_mask"].shape[0]
    cut = cut_trailing_padding(f)
    assert cut["neighbor_agents_past"].shape == (expect["neighbors"],) + f["neighbor_agents_past"].shape[1:]
    assert cut["lanes_speed_limit"].shape == (expect["lanes"], 1)
    assert cut["route_lanes"].shape[0] == expect["route_lanes"]
    for key in FEATURE_SHAPES:  # a prefix of the same memory, nothing copied or reordered
        assert np.shares_memory(cut[key], f[key])
        np.testing.assert_array_equal(cut[key], f[key][: cut[key].shape[0]])
        assert not f[key][cut[key].shape[0]:].any()  # only padding went (padded slots are exactly zero)
    assert cut[NEIGHBOR_IDS_KEY] is f[NEIGHBOR_IDS_KEY]


def test_cut_trailing_padding_floors_and_gaps():
    from lap_vehicle.features import cut_trailing_padding, occupied_slots

    f = {k: np.zeros(shape, dtype=dtype) for k, (shape, dtype) in FEATURE_SHAPES.items()}
    # empty scene: the predicted neighbour slots stay, every other group keeps one slot
    assert occupied_slots(f, min_neighbors=10) == {"neighbors": 10, "static_objects": 1, "lanes": 1, "route_lanes": 1}
    # a neighbour seen only in its oldest history step is occupied; a padded slot between
    # occupied lanes stays (only the tail is cut)
    f["neighbor_agents_mask"][15, 0] = True
    f["lanes_mask"][[0, 4]] = True
    assert occupied_slots(f, min_neighbors=10) == {"neighbors": 16, "static_objects": 1, "lanes": 5, "route_lanes": 1}
    assert occupied_slots(f, min_neighbors=0)["neighbors"] == 16
    full = {k: np.ones(shape, dtype=dtype) for k, (shape, dtype) in FEATURE_SHAPES.items()}
    assert {k: v.shape for k, v in cut_trailing_padding(full).items()} == {k: s for k, (s, _) in FEATURE_SHAPES.items()}
