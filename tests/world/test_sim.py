"""Closed-loop simulator: planner interface, reactive/non-reactive agents, snapshots, registry."""
import numpy as np
import pytest

from firmware_sim.world import planners
from firmware_sim.world.generator import generate
from firmware_sim.world.sim import ClosedLoopSim, Plan, run_scenario


@pytest.fixture(scope="module")
def scn():
    return generate("follow_lead", 21, duration=4.0)


def constant_velocity(obs):
    """Any callable works: 8 s straight ahead at the current speed."""
    t = (np.arange(80) + 1) * 0.1
    d = obs.ego_v * t
    return np.stack([obs.ego_x + d * np.cos(obs.ego_hd), obs.ego_y + d * np.sin(obs.ego_hd), np.full(80, obs.ego_hd)], 1)


def test_any_callable_is_a_planner(scn):
    res = run_scenario(scn, constant_velocity)
    assert len(res.log.ego_x) == scn.num_steps - scn.start_step
    assert 0.0 <= res.score["score"] <= 1.0
    # the tracker follows a straight constant-speed reference closely
    assert abs(res.log.ego_v[-1] - scn.ego.speed) < 0.3


def test_registry_has_expert_and_idm():
    assert {"expert", "idm"} <= set(planners.names())
    with pytest.raises(KeyError, match="unknown planner"):
        planners.factory("no-such-planner")
    assert callable(planners.make("firmware_sim.world.expert:IDMPlanner"))


@pytest.mark.parametrize("reactive", [False, True])
def test_expert_and_idm_drive(scn, reactive):
    for name in ("expert", "idm"):
        res = run_scenario(scn, planners.make(name), reactive=reactive)
        assert res.score["collision"] == 1.0
        assert res.score["drivable"] == 1.0
        assert res.score["score"] > 0.7, (name, reactive, res.score)


def test_expert_replays_its_own_log_in_non_reactive_mode():
    """With the log's own style, the expert reproduces the logged drive (deterministic)."""
    from firmware_sim.world.expert import ExpertPlanner, Style

    s = generate("crowded_low_speed", 2, duration=3.0)
    style = Style(**{k: tuple(v) if isinstance(v, list) else v for k, v in s.metadata["expert_style"].items()})
    res = run_scenario(s, ExpertPlanner(style))
    e = s.expert
    k0 = s.start_step
    err = np.hypot(res.log.ego_x - e.x[k0:], res.log.ego_y - e.y[k0:])
    assert err.max() < 0.5


def test_snapshot_for_the_feature_builder(scn):
    sim = ClosedLoopSim(scn, planners.make("expert"))
    for _ in range(3):
        sim.step()
    snap = sim.observation().snapshot()
    assert snap.ego.vx == pytest.approx(float(sim.ego.v[0]))
    assert snap.lanes and snap.route_lane_ids == list(scn.route)
    for a in snap.agents:
        assert a.xy.shape == (21, 2) and a.valid.shape == (21,) and a.valid[-1]
    # history before start_step comes from the log, so early snapshots are full
    assert any(a.valid.all() for a in snap.agents)
    feats = pytest.importorskip("lap_vehicle.features")
    out = feats.build_features(snap)
    for k, (shape, dtype) in feats.FEATURE_SHAPES.items():
        assert out[k].shape == shape


def test_plan_object_and_bad_trajectory(scn):
    def plan_obj(obs):
        return Plan(trajectory=constant_velocity(obs), proposals=[constant_velocity(obs)])

    sim = ClosedLoopSim(scn, plan_obj, record_plans=True)
    sim.step()
    assert isinstance(sim.plans[0], Plan)
    sim2 = ClosedLoopSim(scn, lambda obs: np.full((80, 3), np.nan))
    with pytest.raises(ValueError, match="invalid trajectory"):
        sim2.step()


def test_cli_eval_on_a_directory(tmp_path, capsys):
    import json

    from firmware_sim.world.cli import main
    from firmware_sim.world.scenario import save_scenario

    d = tmp_path / "set"
    d.mkdir()
    for t, seed in (("lane_drop", 1), ("pedestrian_crossing", 2)):
        save_scenario(generate(t, seed, duration=2.0), d / f"{t}-{seed}.json.gz")
    out = tmp_path / "r.json"
    assert main(["eval", "--planner", "idm", "--set", str(d), "--json", str(out), "--jobs", "1", "--quiet"]) == 0
    rep = json.loads(out.read_text())
    assert set(rep) >= {"cls", "scenarios"} and len(rep["scenarios"]) == 2
    for r in rep["scenarios"]:
        assert set(r) >= {"id", "type", "score", "collision", "drivable", "progress", "ttc", "speed", "comfort"}
    assert "CLS-NR (idm on" in capsys.readouterr().out


def test_a_planner_that_drives_off_the_end_of_its_path_is_scored_not_a_crash():
    """A runaway plan (30 m/s more than the ego, reactive agents need the ego's path position)
    ends with a score; the path projection beyond the route's end finds the last points."""
    from firmware_sim.world.mapindex import map_index

    scn = generate("follow_lead", 21, duration=12.0)

    def runaway(obs):
        t = (np.arange(80) + 1) * 0.1
        d = (obs.ego_v + 30.0) * t
        return np.stack([obs.ego_x + d * np.cos(obs.ego_hd), obs.ego_y + d * np.sin(obs.ego_hd), np.full(80, obs.ego_hd)], 1)

    res = run_scenario(scn, runaway, reactive=True)
    assert 0.0 <= res.score["score"] <= 1.0
    path = map_index(scn).path(list(scn.route))
    end = path.xy[-1] + 50.0 * np.array([np.cos(path.hd[-1]), np.sin(path.hd[-1])])
    s, d = path.project(end[None], s_hint=path.length + 200.0)
    assert s[0] > path.length and abs(d[0]) < 1e-6


@pytest.mark.parametrize("noise_m", [0.0, 0.04, 0.08])
def test_tracker_holds_the_speed_of_a_noisy_reference(noise_m):
    """A learned plan's waypoints carry centimetres of noise. The tracker must follow the speed
    the plan describes: differencing the first points used to turn 4 cm of zero-mean noise into
    net braking (the brake's jerk limit is faster), 7.5 m/s to a stop within 3 s."""
    from firmware_sim.world.vehicle import EgoState, bicycle_step, track

    rng = np.random.default_rng(0)
    state = EgoState.make(0.0, 0.0, 0.0, 7.5)
    t = 0.1 * np.arange(1, 81)
    speeds = []
    for _ in range(50):  # replanned every step, 8 m/s ahead of wherever the ego is
        ref = np.stack([state.x[0] + 8.0 * t + rng.normal(0, noise_m, 80), rng.normal(0, noise_m, 80),
                        np.zeros(80)], 1)
        state = bicycle_step(state, *track(state, ref, 0.1), 0.1)
        speeds.append(float(state.v[0]))
    assert min(speeds[10:]) > 7.4 and max(speeds) < 8.4, speeds
