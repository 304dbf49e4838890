"""The cut_in scenario type: a faster car from the adjacent lane changes into the ego's lane a few
metres ahead; the expert brakes, without a collision and within the comfort bounds."""
import numpy as np
import pytest

from firmware_sim.world import planners
from firmware_sim.world.generator import SCENARIO_TYPES, generate
from firmware_sim.world.mapindex import MapIndex, map_index
from firmware_sim.world.metrics import COMFORT, comfort_signals
from firmware_sim.world.scenario import load_scenario, save_scenario
from firmware_sim.world.sim import run_scenario
from firmware_sim.world.traffic import EgoObj, IDMParams, ScriptedChange, Traffic

from .helpers import WIDTH, straight_map

SEEDS = (0, 3, 4_000_000)  # 4_000_000: the smoke seed the HIL driving test uses
DURATION = 8.0  # [s] as the smoke set and the HIL tests


@pytest.fixture(scope="module")
def scenarios():
    return {seed: generate("cut_in", seed, duration=DURATION) for seed in SEEDS}


def _along_route(scn, x, y):
    """(s, d) of points along the route's lane path (d > 0 left of it); works on curves."""
    mi = map_index(scn)
    path = mi.path(list(scn.route))
    s, d = path.project(np.stack([np.atleast_1d(x), np.atleast_1d(y)], 1))
    return s, d


def _frame(scn, k, x, y):
    """(longitudinal, lateral) of (x, y) relative to the logged ego at step k, along the route."""
    ex = scn.expert
    s, d = _along_route(scn, [x, ex.x[k]], [y, ex.y[k]])
    return float(s[0] - s[1]), float(d[0] - d[1])


def _lane(mi: MapIndex, x, y, h) -> int:
    lane, _, _, _, _ = mi.project(np.array([[x, y]]), np.array([h]))
    return int(lane[0])


def test_type_is_appended_last():
    assert SCENARIO_TYPES[-1] == "cut_in"
    assert SCENARIO_TYPES.index("unprotected_t_junction") == 13  # existing types keep their index


@pytest.mark.parametrize("seed", SEEDS)
def test_cutter_moves_from_the_adjacent_lane_into_the_ego_lane_ahead(scenarios, seed):
    scn = scenarios[seed]
    mi = map_index(scn)
    (lc,) = scn.metadata["lane_changes"]
    cut = next(a for a in scn.agents if a.id == lc["agent"])
    k0, k_end = scn.start_step, scn.num_steps - 1
    ex = scn.expert
    ego_lane_start = _lane(mi, ex.x[k0], ex.y[k0], ex.heading[k0])
    assert ego_lane_start in lc["to_lanes"]
    # at the start: in the neighbour lane, beside or at most a few metres ahead
    assert cut.valid[k0]
    lane0 = _lane(mi, cut.x[k0], cut.y[k0], cut.heading[k0])
    assert lane0 in (mi.lanes[ego_lane_start].left_neighbor, mi.lanes[ego_lane_start].right_neighbor)
    lon0, lat0 = _frame(scn, k0, cut.x[k0], cut.y[k0])
    assert 2.5 < abs(lat0) < 5.0
    assert -6.0 < lon0 - (scn.ego_length + cut.length) / 2 < 10.0
    assert np.hypot(cut.vx[k0], cut.vy[k0]) > np.hypot(ex.vx[k0], ex.vy[k0]) + 0.5  # a little faster
    # the move: after the planner takes over, 2-3 s long, into a gap of a few metres
    assert k0 < lc["step"] < k0 + 40
    assert 2.0 <= lc["duration_s"] <= 3.0
    assert 3.0 < lc["gap_m"] < 15.0
    # at the end: in the ego's lane, in front of the ego
    assert cut.valid[k_end]
    lane_end = _lane(mi, cut.x[k_end], cut.y[k_end], cut.heading[k_end])
    ego_lane_end = _lane(mi, ex.x[k_end], ex.y[k_end], ex.heading[k_end])
    assert lane_end == ego_lane_end
    lon, _ = _frame(scn, k_end, cut.x[k_end], cut.y[k_end])
    assert abs(_along_route(scn, cut.x[k_end], cut.y[k_end])[1][0]) < 0.3  # on the lane's centreline
    assert 0.0 < lon - (scn.ego_length + cut.length) / 2 < 40.0
    # the logged drive: no overlap with the cutter at any step (centre distance > half lengths
    # along, or a lane apart across)
    for k in range(scn.num_steps):
        lon_k, lat_k = _frame(scn, k, cut.x[k], cut.y[k])
        assert abs(lat_k) > 2.0 or lon_k > (scn.ego_length + cut.length) / 2, k


@pytest.mark.parametrize("reactive", [False, True], ids=["log-replay", "reactive"])
@pytest.mark.parametrize("seed", SEEDS)
def test_expert_brakes_without_collision_and_within_comfort(scenarios, seed, reactive):
    scn = scenarios[seed]
    res = run_scenario(scn, planners.make("expert"), reactive=reactive)
    sc = res.score
    assert sc["collision"] == 1.0 and not sc["details"]["collisions"], sc["details"]["collisions"]
    assert sc["drivable"] == 1.0 and sc["direction"] == 1.0 and sc["making_progress"] == 1.0
    assert sc["comfort"] == 1.0, sc["details"]["comfort_checks"]
    assert sc["score"] > 0.9, sc
    L = res.log
    lon = comfort_signals(L.ego_x, L.ego_y, L.ego_hd, L.ego_v, L.dt)[0]
    assert COMFORT["lon_min"] <= lon.min() < -0.1  # it reacts by braking, not an emergency stop
    # the cutter ends up ahead of the ego in its lane in this run too (reactive: re-enacted)
    (lc,) = scn.metadata["lane_changes"]
    j = list(L.ids).index(lc["agent"])
    k = len(L.ego_x) - 1
    s, d = _along_route(scn, [L.ax[k, j], L.ego_x[k]], [L.ay[k, j], L.ego_y[k]])
    assert abs(d[0]) < 0.3  # the cutter on the ego lane's centreline
    assert s[0] - s[1] > (scn.ego_length + L.al[j]) / 2  # ahead of the ego


def test_metadata_survives_a_file_round_trip(scenarios, tmp_path):
    scn = scenarios[SEEDS[0]]
    back = load_scenario(save_scenario(scn, tmp_path / "cut.json.gz"))
    assert back.metadata["lane_changes"] == scn.metadata["lane_changes"]


def test_scripted_change_waits_while_someone_is_beside():
    """The cutter holds back while the ego is alongside and moves over once the gap opens."""
    mi = MapIndex(straight_map(400.0))
    tr = Traffic(mi, 0.1, {}, [], np.random.default_rng(0))
    veh = tr.add_vehicle([2], 50.0, 12.0, IDMParams(v_factor=1.2, politeness=0.0))
    veh.script = ScriptedChange(t=0.5, lanes=[1], duration=2.5, min_gap=5.0)
    ego_x, ego_v = 50.0, 12.0
    started_at = None
    for k in range(100):
        ego_v = ego_v if k < 30 else max(ego_v - 0.3, 8.0)  # alongside for 3 s, then it falls back
        ego_x += ego_v * 0.1
        tr.step(EgoObj(x=ego_x, y=0.0, hd=0.0, v=ego_v, length=4.8, width=2.0))
        if veh.script.started is not None and started_at is None:
            started_at = tr.t
            gap = veh.x - ego_x - (4.8 + veh.length) / 2
    assert started_at is not None and started_at > 3.0
    assert gap >= 5.0
    assert abs(veh.y) < 0.05 and veh.path.lane_ids[0] == 1  # ended in the ego's lane
    assert veh.x > ego_x
    assert abs(veh.y - 0.0) < WIDTH / 2
