"""nuPlan-style metrics on constructed cases."""
import numpy as np
import pytest

from firmware_sim.world.mapindex import MapIndex
from firmware_sim.world.metrics import OVERSPEED_NORM, score_run, speed_score
from firmware_sim.world.scenario import Track

from .helpers import LIMIT, WIDTH, agent, run_log, scenario, track

T = 101
DT = 0.1


def cruise(v=8.0, y=0.0, x0=10.0):
    x = x0 + v * DT * np.arange(T)
    return x, np.full(T, y), 0.0, np.full(T, v)


def expert_of(x, y, h, v):
    return Track(**track(x, y, h, v))


def test_clean_drive_scores_one():
    x, y, h, v = cruise()
    scn = scenario(T, expert=expert_of(x, y, h, v))
    s = score_run(scn, run_log(x, y, h, v))
    assert s["score"] == pytest.approx(1.0)
    assert s["collision"] == s["drivable"] == s["ttc"] == s["comfort"] == 1.0


def test_rear_end_collision_zeroes_score():
    x, y, h, v = cruise(v=8.0)
    # a stopped car in the ego lane, 40 m ahead: the ego drives into it
    stopped = agent(7, np.full(T, 50.0), np.zeros(T), 0.0, np.zeros(T))
    scn = scenario(T, agents=[stopped], expert=expert_of(x, y, h, v))
    s = score_run(scn, run_log(x, y, h, v, agents=[stopped]))
    assert s["collision"] == 0.0
    assert s["score"] == 0.0
    ev = s["details"]["collisions"][0]
    assert ev["at_fault"] and ev["object"] == 7


def test_hit_from_behind_is_not_at_fault():
    x, y, h, v = cruise(v=5.0)
    # a faster car from behind runs into the ego
    ax = x[0] - 20.0 + 9.0 * DT * np.arange(T)
    chaser = agent(3, ax, np.zeros(T), 0.0, np.full(T, 9.0))
    scn = scenario(T, agents=[chaser], expert=expert_of(x, y, h, v))
    s = score_run(scn, run_log(x, y, h, v, agents=[chaser]))
    assert s["details"]["collisions"], "the cars must touch in this construction"
    assert s["collision"] == 1.0
    assert not s["details"]["collisions"][0]["at_fault"]


@pytest.mark.parametrize("out, expect", [(0.35, 0.0), (0.30, 0.0), (0.20, 1.0)])
def test_corner_off_road(out, expect):
    # right edge of the road is at y = -WIDTH/2; put the ego's right corners `out` metres beyond
    yc = -WIDTH / 2 - out + 1.0  # ego width 2.0: right side at yc - 1.0
    x, _, h, v = cruise()
    y = np.full(T, 0.0)
    y[50:55] = yc
    scn = scenario(T, expert=expert_of(x, np.zeros(T), h, v))
    s = score_run(scn, run_log(x, y, h, v))
    assert s["drivable"] == expect
    if expect == 0.0:
        assert s["score"] == 0.0
        assert s["details"]["worst_offroad_m"] >= 0.3 - 0.02


def test_comfort_violation():
    # constant speed, then a 6 m/s^2 stop: comfort = 0, the rest of the weighted sum stays
    v = np.full(T, 10.0)
    for k in range(40, T):
        v[k] = max(0.0, v[k - 1] - 6.0 * DT)
    x = 10.0 + np.concatenate([[0.0], np.cumsum(v[1:] * DT)])
    y = np.zeros(T)
    scn = scenario(T, expert=expert_of(x, y, 0.0, v))
    s = score_run(scn, run_log(x, y, 0.0, v))
    assert s["comfort"] == 0.0
    assert not s["details"]["comfort_checks"]["lon_accel"]
    assert s["score"] == pytest.approx((5 * s["progress"] + 5 * s["ttc"] + 4 * s["speed"]) / 16)


def test_speeding_follows_formula():
    v = np.full(T, LIMIT)
    v[30:80] = LIMIT + 2.0  # 2 m/s over for 5 s of a 10 s run
    x = 10.0 + np.concatenate([[0.0], np.cumsum(v[1:] * DT)])
    y = np.zeros(T)
    scn = scenario(T, expert=expert_of(x, y, 0.0, v))
    s = score_run(scn, run_log(x, y, 0.0, v))
    expected = 1.0 - (2.0 * 50 * DT) / (OVERSPEED_NORM * (T - 1) * DT)
    assert s["speed"] == pytest.approx(expected, abs=1e-9)
    assert speed_score(v, np.full(T, LIMIT), DT) == pytest.approx(expected)
    assert s["score"] == pytest.approx((5 + 5 + 4 * expected + 2 * s["comfort"]) / 16, abs=1e-6)


def test_wrong_way_driving():
    # the ego drives against lane 2's direction inside lane 2
    v = 8.0
    x = 200.0 - v * DT * np.arange(T)
    y = np.full(T, WIDTH)
    scn = scenario(T, expert=expert_of(x, y, np.pi, np.full(T, v)))
    s = score_run(scn, run_log(x, y, np.pi, np.full(T, v)))
    assert s["direction"] == 0.0


def test_progress_and_making_progress():
    x, y, h, v = cruise(v=8.0)
    scn = scenario(T, expert=expert_of(x, y, h, v))
    xs = 10.0 + 1.0 * DT * np.arange(T)  # ego crawls: 10 m vs expert's 80 m
    s = score_run(scn, run_log(xs, y, h, np.full(T, 1.0)))
    assert s["progress"] == pytest.approx(10.0 / 80.0, rel=0.02)
    assert s["making_progress"] == 0.0 and s["score"] == 0.0


def test_ttc_violation_when_closing_fast():
    # ego at 10 m/s closes in on a 2 m/s car that is 12 m ahead; stops short of contact
    v = np.full(T, 10.0)
    x = 10.0 + np.concatenate([[0.0], np.cumsum(v[1:] * DT)])
    lead_x = x[0] + 12.0 + 2.0 * DT * np.arange(T)
    lead = agent(4, lead_x, np.zeros(T), 0.0, np.full(T, 2.0))
    k = int(np.argmax(lead_x - x < 6.5))
    keep = slice(0, k)
    scn = scenario(k, agents=[agent(4, lead_x[keep], np.zeros(k), 0.0, np.full(k, 2.0))], expert=expert_of(x[keep], np.zeros(k), 0.0, v[keep]))
    s = score_run(scn, run_log(x[keep], np.zeros(k), 0.0, v[keep], agents=scn.agents))
    assert s["collision"] == 1.0
    assert s["ttc"] == 0.0


def test_raster_distance_matches_geometry():
    mi = MapIndex(scenario().map)
    pts = np.array([[50.0, -WIDTH / 2 - d] for d in (0.0, 0.1, 0.3, 0.5, 1.0)])
    got = mi.offroad(pts)
    assert np.allclose(got, [0.0, 0.1, 0.3, 0.5, 1.0], atol=0.06)


def _left_turn_at_a_red():
    """smoke's left_turn: the ego's route connector (lane 22) is red for the whole scenario."""
    from firmware_sim.world.mapindex import map_index
    from firmware_sim.world.sets import scenario_for, set_specs

    scn = scenario_for(set_specs("smoke")[3], None)
    assert scn.type == "left_turn" and scn.route[1] == 22
    assert all(int(v) == 3 for v in next(tl for tl in scn.traffic_lights if tl.lane_id == 22).states)
    return scn, map_index(scn)


def test_running_a_red_is_reported_and_the_experts_stop_is_not():
    from firmware_sim.world.metrics import red_light_entries

    scn, mi = _left_turn_at_a_red()
    path = mi.path(mi.extend(list(scn.route), 1e9, prefer=set(scn.route)))
    s, _ = path.project(np.array([[scn.ego.x, scn.ego.y]]))
    n = scn.num_steps - scn.start_step
    xy, heading, _ = path.at(float(s[0]) + 6.0 * DT * np.arange(n))  # 6 m/s along the route, through the junction
    entries = red_light_entries(scn, run_log(xy[:, 0], xy[:, 1], heading, np.full(n, 6.0)), mi)
    assert [e["lane"] for e in entries] == [22]
    result = score_run(scn, run_log(xy[:, 0], xy[:, 1], heading, np.full(n, 6.0)), mi)
    assert result["red_light_entries"] == 1 and result["details"]["red_lights"] == entries
    k = slice(scn.start_step, scn.num_steps)
    ex = scn.expert
    assert red_light_entries(scn, run_log(ex.x[k], ex.y[k], ex.heading[k], np.hypot(ex.vx[k], ex.vy[k])), mi) == []
