"""Sensor model: frames, limits, occlusion, noise, determinism."""
import math

import numpy as np

from firmware_sim.world.scenario import StaticObject
from firmware_sim.world.sensors import CLASS_PEDESTRIAN, CLASS_VEHICLE, SensorConfig, SensorModel

CLEAN = SensorConfig(pos_sigma=0.0, pos_sigma_per_m=0.0, vel_sigma=0.0, heading_sigma=0.0, dropout=0.0, false_positive_rate=0.0)


def row(i, x, y, h=0.0, vx=0.0, vy=0.0, kind="vehicle", l=4.5, w=1.9):
    return (i, kind, l, w, x, y, h, vx, vy)


def test_ego_frame_and_velocity_over_ground():
    m = SensorModel(CLEAN, seed=1)
    # ego at (10, 5) heading north; a car 20 m north moving east at 3 m/s
    objs = m.measure(0, 10.0, 5.0, math.pi / 2, [row(7, 10.0, 25.0, 0.0, 3.0, 0.0)])
    assert len(objs) == 1
    o = objs[0]
    assert abs(o.x - 20.0) < 1e-9 and abs(o.y) < 1e-9  # ahead
    assert abs(o.vx) < 1e-9 and abs(o.vy + 3.0) < 1e-9  # east = to the ego's right
    assert abs(o.heading + math.pi / 2) < 1e-9 and o.cls == CLASS_VEHICLE and o.truth_id == 7


def test_range_fov_and_occlusion():
    m = SensorModel(SensorConfig(**{**CLEAN.__dict__, "fov_deg": 180.0, "range_m": 80.0}))
    agents = [row(1, 30, 0), row(2, 60, 0), row(3, -30, 0), row(4, 120, 40), row(5, 20, 10, kind="pedestrian", l=0.6, w=0.6)]
    ids = {o.truth_id for o in m.measure(0, 0.0, 0.0, 0.0, agents)}
    assert 1 in ids and 5 in ids
    assert 2 not in ids  # hidden behind car 1
    assert 3 not in ids  # behind the ego, outside a 180 deg field of view
    assert 4 not in ids  # out of range


def test_noise_dropouts_false_positives_deterministic():
    cfg = SensorConfig(dropout=0.2, false_positive_rate=1.0)
    agents = [row(i, 10.0 + 8 * i, 3.5 * (i % 3 - 1)) for i in range(1, 12)]
    statics = [StaticObject(id=1, kind="cone", x=15.0, y=-6.0, heading=0.0, length=0.5, width=0.5)]
    a = [SensorModel(cfg, seed=3).measure(k, 0, 0, 0, agents, statics) for k in range(50)]
    b = [SensorModel(cfg, seed=3).measure(k, 0, 0, 0, agents, statics) for k in range(50)]
    assert [[(o.obj_id, o.x, o.y) for o in f] for f in a] == [[(o.obj_id, o.x, o.y) for o in f] for f in b]
    c = SensorModel(cfg, seed=4).measure(0, 0, 0, 0, agents, statics)
    assert [(o.x, o.y) for o in c] != [(o.x, o.y) for o in a[0]]
    fps = sum(1 for f in a for o in f if o.truth_id is None and o.cls == 0)
    assert 20 < fps < 90
    errs = [abs(o.x - (10.0 + 8 * o.truth_id)) for f in a for o in f if o.truth_id]
    assert 0.02 < float(np.mean(errs)) < 0.5
    # ids stay with their object across cycles while it is seen
    m = SensorModel(cfg, seed=5)
    seen = {}
    for k in range(20):
        for o in m.measure(k, 0, 0, 0, agents):
            if o.truth_id is not None:
                assert seen.setdefault(o.truth_id, o.obj_id) == o.obj_id
    assert all(0 <= o.obj_id < 256 for f in a for o in f)


def test_at_most_32_objects_nearest_first():
    m = SensorModel(CLEAN)
    agents = [row(i, 5.0 + 3.0 * (i % 10), -30 + 6.0 * (i // 10), kind="pedestrian", l=0.5, w=0.5) for i in range(60)]
    objs = m.measure(0, 0, 0, 0, agents)
    assert len(objs) == 32
    r = [math.hypot(o.x, o.y) for o in objs]
    assert r == sorted(r) and all(o.cls == CLASS_PEDESTRIAN for o in objs)
