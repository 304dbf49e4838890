"""Ego state perturbation: the re-expressed scene is what build_features gives at the moved pose."""
import math

import numpy as np
import torch

from lap_vehicle.features import NEIGHBOR_IDS_KEY, build_features, build_targets
from lap_vehicle.features.snapshot import AgentHistory, EgoState, LanePolyline, SceneSnapshot, StaticObject
from model.augment import BLEND_S, PLAN_DT, apply_perturbation, perturb_ego
from model.synthetic import random_sample

from model_test_utils import batch_of

T = np.arange(1, 81) * PLAN_DT  # [s]


def _agent(aid, x, y, heading, speed):
    n = 21
    t = (np.arange(n) - 20) * 0.1
    xy = np.stack([x + speed * t * math.cos(heading), y + speed * t * math.sin(heading)], 1)
    return AgentHistory(id=aid, kind=0, length=4.5, width=1.8, xy=xy, heading=np.full(n, heading),
                        velocity=np.tile([math.cos(heading), math.sin(heading)], (n, 1)) * speed,
                        valid=np.ones(n, bool))


def _scene(ego: EgoState):
    lane = LanePolyline(id=1, centerline=np.array([[0.0, 0.0], [80.0, 0.0]]),
                        left_boundary=np.array([[0.0, 1.75], [80.0, 1.75]]),
                        right_boundary=np.array([[0.0, -1.75], [80.0, -1.75]]), speed_limit=15.0)
    agents = [_agent(7, 30.0, 0.3, 0.05, 8.0), _agent(3, 12.0, 3.5, -0.1, 5.0)]
    statics = [StaticObject(50.0, -3.0, 0.4, 2.0, 1.0, 1)]
    return SceneSnapshot(0.0, ego, agents=agents, lanes=[lane], route_lane_ids=[1], static_objects=statics)


def _sample(ego: EgoState):
    snap = _scene(ego)
    f = build_features(snap)
    ego_future = np.stack([5.0 + 10.0 * T, 0 * T, 0 * T], 1)  # 10 m/s along the lane, map frame
    futures = {7: np.stack([30.0 + 8 * T * math.cos(0.05), 0.3 + 8 * T * math.sin(0.05), np.full(80, 0.05)], 1),
               3: np.stack([12.0 + 5 * T * math.cos(-0.1), 3.5 + 5 * T * math.sin(-0.1), np.full(80, -0.1)], 1)}
    f.update(build_targets((ego.x, ego.y, ego.heading), ego_future, f[NEIGHBOR_IDS_KEY], futures))
    return f, ego_future, futures


def test_scene_is_re_expressed_as_built_at_the_moved_pose():
    ego = EgoState(x=5.0, y=0.0, heading=0.0, vx=10.0)
    dx, dy, yaw, dv = 0.6, -0.8, 0.12, -1.0
    f, ego_future, futures = _sample(ego)
    batch = batch_of([f])
    out = apply_perturbation(batch, torch.tensor([True]), torch.tensor([[dx, dy]]), torch.tensor([yaw]),
                             torch.tensor([dv]))
    moved = EgoState(x=5.0 + dx, y=dy, heading=yaw, vx=9.0)
    ref = build_features(_scene(moved))
    assert list(ref[NEIGHBOR_IDS_KEY][:2]) == list(f[NEIGHBOR_IDS_KEY][:2])  # same slot order
    for key in ("neighbor_agents_past", "static_objects", "lanes", "route_lanes"):
        np.testing.assert_allclose(out[key][0].numpy(), ref[key], atol=2e-4, err_msg=key)
    np.testing.assert_allclose(out["ego_current_state"][0, 4:6].numpy(), [9.0, 0.0], atol=1e-5)
    ref_t = build_targets((moved.x, moved.y, moved.heading), ego_future, ref[NEIGHBOR_IDS_KEY], futures)
    np.testing.assert_allclose(out["target"][0, 1:].numpy(), ref_t["target"][1:], atol=2e-4)  # others: re-expressed
    # The ego's future: the logged one from BLEND_S on, a smooth join from the new pose before.
    n = int(round(BLEND_S / PLAN_DT))
    ego_t = out["target"][0, 0].numpy()
    np.testing.assert_allclose(ego_t[n - 1:], ref_t["target"][0, n - 1:], atol=2e-4)
    np.testing.assert_allclose(ego_t[0, :2], [0.9, 0.0], atol=0.05)  # 0.1 s at 9 m/s straight ahead
    assert abs(ego_t[0, 3]) < 0.05  # starts along its own heading (sin of the first heading)
    steps = np.linalg.norm(np.diff(ego_t[: n + 1, :2], axis=0), axis=1) / PLAN_DT
    assert steps.min() > 8.0 and steps.max() < 11.0  # speed goes from 9 to the log's 10 m/s
    np.testing.assert_allclose(np.hypot(ego_t[:, 2], ego_t[:, 3]), 1.0, atol=1e-5)
    # and it steers back: the start is off the logged path, the join is on it
    start_offset = ref_t["target"][0, 0, 1] - ego_t[0, 1]
    assert abs(start_offset) > 0.5 and abs(ref_t["target"][0, n - 1, 1] - ego_t[n - 1, 1]) < 1e-3


def test_identity_for_the_rest_and_padding_stays_zero():
    rng = np.random.default_rng(3)
    samples = [random_sample(rng, n_agents=int(rng.integers(0, 12))) for _ in range(16)]
    batch = batch_of(samples)
    assert perturb_ego(batch, 0.0) is batch
    out = perturb_ego(batch, 1.0, torch.Generator().manual_seed(0))
    chosen = out["perturbed"]
    speed = batch["ego_current_state"][:, 4:6].norm(dim=-1)
    assert bool(chosen.any()) and not bool(chosen[speed < 2.0].any())  # standing egos are never moved
    for key in ("neighbor_agents_past", "static_objects", "lanes", "route_lanes", "target", "ego_current_state"):
        assert torch.equal(out[key][~chosen], batch[key][~chosen]), key  # the others: bit for bit
        assert not torch.equal(out[key][chosen], batch[key][chosen]) or key == "static_objects", key
    for key, mask in (("neighbor_agents_past", "neighbor_agents_mask"), ("lanes", "lanes_mask"),
                      ("route_lanes", "route_lanes_mask"), ("static_objects", "static_objects_mask")):
        assert torch.all(out[key][~batch[mask]] == 0), key
    assert torch.all(out["target"][~batch["target_valid"]] == 0)
