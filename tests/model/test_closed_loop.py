"""The shipped artifacts as closed-loop planners (`lap-sim eval --planner lap|lap-o1s2|dp`) and the
RESULTS.md generator's bookkeeping."""
import math
import os
import shutil

import numpy as np
import pytest
import torch

from firmware_sim.world import planners
from firmware_sim.world.evaluate import evaluate
from firmware_sim.world.scenario import save_scenario
from firmware_sim.world.sets import default_cache, list_set, load_item
from firmware_sim.world.sim import ClosedLoopSim
from lap_vehicle.planner_artifact import ArtifactError, read_metadata
from lap_vehicle.runtime.refine import LANE_PROPOSAL
from model import closed_loop, results

SHIPPED = closed_loop.ARTIFACT_DIR


def test_names_resolve_to_shipped_artifacts():
    assert closed_loop.resolve("lap") == SHIPPED / "lap.pt"
    assert closed_loop.resolve("dp") == SHIPPED / "dp.pt"
    tag = closed_loop.sampler_tag(read_metadata(SHIPPED / "lap.pt"))
    assert closed_loop.resolve(f"lap-{tag}") == SHIPPED / "lap.pt"


def test_missing_sampler_variant_says_how_to_export_it(tmp_path):
    shutil.copy(SHIPPED / "lap.pt", tmp_path / "lap.pt")
    tag = closed_loop.sampler_tag(read_metadata(SHIPPED / "lap.pt"))
    other = "o2s9" if tag != "o2s9" else "o1s9"
    with pytest.raises(ArtifactError, match="lap-model export --only lap"):
        closed_loop.resolve(f"lap-{other}", tmp_path)
    with pytest.raises(ArtifactError, match="expected lap, dp"):
        closed_loop.resolve("lapx", tmp_path)


def test_ego_to_map_rotates_and_translates():
    ego = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, math.pi / 2]])
    out = closed_loop.ego_to_map(ego, 10.0, -5.0, math.pi / 2)
    np.testing.assert_allclose(out, [[10.0, -4.0, math.pi / 2], [8.0, -5.0, math.pi]], atol=1e-12)


def test_registered_for_lap_sim():
    for name in ("lap", "lap-o1s2", "dp", "lap-refine", "dp-refine", "lap-refine-lite", "dp-refine-lite"):
        assert name in planners.names()


def test_the_light_refinement_refines_the_picked_proposal_alone():
    """lap-refine-lite, the runtime's late cycles: the artifact's pick, refined alone, so every
    candidate comes from that one proposal (index 0 of the one given) or the route's lane."""
    assert closed_loop.artifact_name("lap-refine-lite") == "lap" and closed_loop.artifact_name("dp-refine-lite") == "dp"
    scn = load_item(list_set("smoke")[0], default_cache())
    obs = ClosedLoopSim(scn, planner=None).observation()
    lite = planners.make("lap-refine-lite")
    assert lite.refined and lite.lite
    plan = lite(obs)
    assert plan.trajectory.shape == (80, 3) and np.isfinite(plan.trajectory).all()
    assert len(plan.proposals) == 3 and plan.info["refine"]["proposal"] in (0, LANE_PROPOSAL)
    candidates = lite._last_refined
    assert set(candidates.proposal.tolist()) == {0, LANE_PROPOSAL} and len(candidates.scores) == 12  # 3 paths x 4


def test_a_refined_planner_plans_with_the_same_artifact_and_refines():
    assert closed_loop.artifact_name("lap-o1s1-refine") == "lap-o1s1" and closed_loop.artifact_name("dp") == "dp"
    scn = load_item(list_set("smoke")[0], default_cache())
    obs = ClosedLoopSim(scn, planner=None).observation()
    refined, plain = planners.make("lap-refine"), planners.make("lap")
    assert refined.refined and not plain.refined
    plan = refined(obs)
    assert plan.trajectory.shape == (80, 3) and np.isfinite(plan.trajectory).all()
    assert set(plan.info["refine"]) == {"proposal", "kept_on_road", "speed", "score", "stop_lines"}
    assert np.hypot(plan.trajectory[0, 0] - obs.ego_x, plan.trajectory[0, 1] - obs.ego_y) < 5.0


@pytest.mark.parametrize("name", ["lap", "dp"])
def test_artifact_planner_returns_a_map_frame_plan_from_its_proposals(name):
    scn = load_item(list_set("smoke")[0], default_cache())
    sim = ClosedLoopSim(scn, planner=None)
    obs = sim.observation()
    plan = planners.make(name)(obs)
    assert plan.trajectory.shape == (80, 3) and np.isfinite(plan.trajectory).all()
    assert len(plan.proposals) == read_metadata(closed_loop.resolve(name))["num_proposals"]
    assert any(np.array_equal(plan.trajectory, p) for p in plan.proposals)
    # The plan is expressed around the ego: its first waypoint lies within a few metres of it.
    assert np.hypot(plan.trajectory[0, 0] - obs.ego_x, plan.trajectory[0, 1] - obs.ego_y) < 15.0


def test_same_seed_same_closed_loop_run(tmp_path):
    scn = load_item(list_set("smoke")[0], default_cache())
    save_scenario(scn, tmp_path / "one.json.gz")
    a = evaluate(str(tmp_path), "lap")
    b = evaluate(str(tmp_path), "lap")
    assert a["num_scenarios"] == 1 and 0.0 <= a["cls"] <= 1.0 and a["noise_seed"] == 0
    assert a["scenarios"][0]["score"] == b["scenarios"][0]["score"]


def test_the_noise_seed_reaches_the_learned_planner_and_only_for_that_run(monkeypatch):
    monkeypatch.delenv(planners.NOISE_SEED_ENV, raising=False)
    default, seeded = planners.make("lap"), planners.make("lap", noise_seed=3)
    assert planners.NOISE_SEED_ENV not in os.environ  # set around the construction only
    shape = [1, *read_metadata(closed_loop.resolve("lap"))["noise"]["shape"][1:]]
    assert torch.equal(default._noise(), torch.randn(shape, generator=torch.Generator().manual_seed(0)))
    assert torch.equal(seeded._noise(), torch.randn(shape, generator=torch.Generator().manual_seed(3)))
    monkeypatch.setenv(planners.NOISE_SEED_ENV, "5")  # lap-sim eval's workers inherit it
    assert torch.equal(planners.make("lap")._noise(), torch.randn(shape, generator=torch.Generator().manual_seed(5)))


def test_targets_compare_the_measured_values():
    res = {"table": {"lap": {"CLS-NR": {"cls": 0.8}}, "dp": {"CLS-NR": {"cls": 0.7}}, "expert": {"CLS-NR": {"cls": 1.0}}},
           "multimodality": {"lap": {"apd_m": 2.0}, "dp": {"apd_m": 1.0}}, "vae_val_ade_m": 0.3}
    met = {t["target"].split()[0] + t["goal"]: t["met"] for t in results.targets(res)}
    assert met == {"LAP>= 1.0x": True, "LAP>= 0.85 x": False, "LAP>= 1.5 x": True, "VAE<= 0.2 m": False}


def test_markdown_names_its_command_and_every_planner():
    summary = {"cls": 0.5, "collision_rate": 0.0, "drivable": 1.0, "progress": 0.9, "comfort": 1.0}
    res = {"set": "test4", "date": "d", "commit": "c", "machine": "m",
           "table": {"idm": {"CLS-NR": summary, "CLS-R": summary}, "lap": {"CLS-NR": summary, "CLS-R": summary}},
           "latency_ms": {"lap": {"p50": 10.0, "p90": 11.0, "p99": 12.0}, "dp": {"p50": 50.0, "p90": 51.0, "p99": 52.0}},
           "targets": []}
    md = results.markdown(res, "lap-model results --set test4")
    assert "`lap-model results --set test4`" in md and "| idm |" in md and "| lap |" in md
    assert "lap 5.00x" in md  # speed-up over the baseline from the p50s


def test_latency_reports_every_artifact():
    scn = load_item(list_set("smoke")[0], default_cache())
    from firmware_sim.world.sim import build_snapshot
    from lap_vehicle.features import build_features

    scene = build_features(build_snapshot(ClosedLoopSim(scn, planner=None).observation()))
    lat = results.latency({"lap": SHIPPED / "lap.pt", "dp": SHIPPED / "dp.pt"}, [scene], runs=2, warmup=1)
    assert set(lat) == {"lap", "dp"}
    assert all(v["runs"] == 2 and 0 < v["p50"] <= v["p99"] for v in lat.values())
