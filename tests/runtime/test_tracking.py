"""Tracker against synthetic ground truth: MOTA, ID switches, clutter, ego motion, coasting."""
import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from lap_vehicle.runtime.tracking import (Detection, MultiObjectTracker, detections_from_ego_frame)

SENSOR_DT = 0.05  # [s] 20 Hz object list
POS_SIGMA = 0.25  # [m]
VEL_SIGMA = 0.4  # [m/s]


def _ground_truth(t):
    """Eight road users in the map frame at time t: straight, turning, crossing, stopped."""
    objs = []
    for lane, (x0, y0, speed) in enumerate([(10, 0, 8), (30, 3.5, 12), (-20, -3.5, 15), (60, 10.5, 5)]):
        objs.append((x0 + speed * t, y0, speed, 0.0))
    objs.append((40 - 10 * t, 7.0, -10.0, 0.0))  # oncoming
    radius, omega = 25.0, 0.3  # a turning car, 7.5 m/s
    objs.append((50 + radius * math.sin(omega * t), 20 - radius * math.cos(omega * t),
                 radius * omega * math.cos(omega * t), radius * omega * math.sin(omega * t)))
    objs.append((45.0, -8.0 + 1.4 * t, 0.0, 1.4))  # pedestrian crossing
    objs.append((25.0, -7.0, 0.0, 0.0))  # parked
    return objs


def _ego(t):
    return 5 * t, 0.0, 0.02 * math.sin(t)  # ego x, y, heading


def _sensor(rng, t, dropout=0.05, clutter_rate=0.5, blind=False):
    ex, ey, eh = _ego(t)
    c, s = math.cos(eh), math.sin(eh)
    objects = []
    if not blind:
        for x, y, vx, vy in _ground_truth(t):
            if rng.random() < dropout:
                continue
            dx, dy = x - ex, y - ey
            objects.append({"X": c * dx + s * dy + rng.normal(0, POS_SIGMA),
                            "Y": -s * dx + c * dy + rng.normal(0, POS_SIGMA),
                            "VX": c * vx + s * vy + rng.normal(0, VEL_SIGMA),
                            "VY": -s * vx + c * vy + rng.normal(0, VEL_SIGMA),
                            "HEADING": math.atan2(vy, vx) - eh if vx or vy else -eh,
                            "LENGTH": 4.5, "WIDTH": 1.9, "CLASS": 1})
        for _ in range(rng.poisson(clutter_rate)):
            objects.append({"X": rng.uniform(-60, 60), "Y": rng.uniform(-30, 30),
                            "VX": rng.normal(0, 3), "VY": rng.normal(0, 3), "HEADING": 0.0,
                            "LENGTH": 1.0, "WIDTH": 1.0, "CLASS": 0})
    return detections_from_ego_frame(objects, ex, ey, eh)


def _mota(frames=400, seed=3, **sensor):
    rng = np.random.default_rng(seed)
    tracker = MultiObjectTracker()
    gt_total = misses = false_pos = switches = 0
    last_match = {}
    for k in range(frames):
        t = k * SENSOR_DT
        tracker.step(t, _sensor(rng, t, **sensor))
        truth = np.array([[x, y] for x, y, _, _ in _ground_truth(t)])
        tracks = tracker.confirmed_tracks()
        est = np.array([t_.state[:2] for t_ in tracks]).reshape(-1, 2)
        dist = np.linalg.norm(truth[:, None, :] - est[None, :, :], axis=2) if len(est) else np.zeros((len(truth), 0))
        rows, cols = linear_sum_assignment(np.where(dist < 2.0, dist, 1e6)) if len(est) else ([], [])
        pairs = [(r, c) for r, c in zip(rows, cols) if dist[r, c] < 2.0]
        gt_total += len(truth)
        misses += len(truth) - len(pairs)
        false_pos += len(tracks) - len(pairs)
        for r, c in pairs:
            if r in last_match and last_match[r] != tracks[c].id:
                switches += 1
            last_match[r] = tracks[c].id
    return 1 - (misses + false_pos + switches) / gt_total, switches, tracker


def test_mota_with_default_sensor_noise_and_clutter():
    mota, switches, _ = _mota()
    assert mota >= 0.95, mota
    assert switches == 0


def test_association_in_heavy_clutter():
    mota, switches, _ = _mota(clutter_rate=4.0, seed=11)
    assert mota >= 0.95, mota
    assert switches == 0


def test_static_object_stays_put_while_ego_moves():
    rng = np.random.default_rng(0)
    tracker = MultiObjectTracker()
    for k in range(100):
        t = k * SENSOR_DT
        tracker.step(t, [d for d in _sensor(rng, t, dropout=0, clutter_rate=0)])
    parked = min(tracker.confirmed_tracks(), key=lambda tr: np.hypot(*(tr.state[:2] - [25, -7])))
    # Without ego-motion compensation it would have drifted by the ego's 25 m.
    assert np.hypot(*(parked.state[:2] - [25.0, -7.0])) < 0.5
    assert np.hypot(*parked.state[2:]) < 0.5


def test_tracks_coast_through_a_one_second_dropout_and_keep_their_ids():
    rng = np.random.default_rng(5)
    tracker = MultiObjectTracker()
    for k in range(60):
        tracker.step(k * SENSOR_DT, _sensor(rng, k * SENSOR_DT, dropout=0, clutter_rate=0))
    before = {tr.id for tr in tracker.confirmed_tracks()}
    assert len(before) == 8
    for k in range(60, 80):  # 1 s blind
        tracker.step(k * SENSOR_DT, _sensor(rng, k * SENSOR_DT, blind=True))
    assert {tr.id for tr in tracker.confirmed_tracks()} == before  # coasting, not deleted
    for k in range(80, 90):
        tracker.step(k * SENSOR_DT, _sensor(rng, k * SENSOR_DT, dropout=0, clutter_rate=0))
    assert {tr.id for tr in tracker.confirmed_tracks()} >= before - {None}
    assert len({tr.id for tr in tracker.confirmed_tracks()} & before) >= 7


def test_history_is_21_steps_at_10hz_with_validity():
    rng = np.random.default_rng(1)
    tracker = MultiObjectTracker()
    for k in range(30):  # 1.5 s of data: the oldest 0.5 s of the 2 s history is invalid
        tracker.step(k * SENSOR_DT, _sensor(rng, k * SENSOR_DT, dropout=0, clutter_rate=0))
    now = 29 * SENSOR_DT
    histories = tracker.agent_histories(now)
    assert len(histories) == 8
    lead = min(histories, key=lambda h: np.hypot(*(h.xy[-1] - [10 + 8 * now, 0])))
    assert lead.xy.shape == (21, 2) and lead.valid.shape == (21,)
    assert not lead.valid[0] and lead.valid[-1]
    assert lead.valid.sum() == 15  # grid points at or after the first measurement
    truth_x = 10 + 8 * (now - 0.1 * np.arange(20, -1, -1))
    assert np.abs(lead.xy[lead.valid, 0] - truth_x[lead.valid]).max() < 0.6
    assert np.all(lead.xy[~lead.valid] == 0)


def test_clutter_alone_never_confirms_a_track():
    rng = np.random.default_rng(2)
    tracker = MultiObjectTracker()
    for k in range(200):
        dets = [Detection(x=rng.uniform(-60, 60), y=rng.uniform(-30, 30), vx=0, vy=0, heading=0,
                          length=1, width=1, object_class=0) for _ in range(rng.poisson(1.0))]
        tracker.step(k * SENSOR_DT, dets)
        assert not tracker.confirmed_tracks()
