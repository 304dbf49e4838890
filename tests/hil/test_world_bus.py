"""HIL: the world process `lap-sim run` and `lap-ecu` on one bus, without the planner.

The ECU in STANDBY rolls on at the scenario's start speed (docs/ecu.md), the world reads its
EGO_POSE, steps traffic and publishes the sensor object list. Checked from the bus log against
the world's own ground truth: the ego the world scored is the ego the ECU published, the objects
on the bus are the ground-truth agents seen through the sensor model, and no frame was lost.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from firmware_sim.rig.report import object_frames
from firmware_sim.world.cli import resolve_scenario
from firmware_sim.world.scenario import save_scenario

pytestmark = pytest.mark.hil

SCENARIO = "follow_lead-4000000-8"
WORLD_SECONDS = 4.0  # [s] of scenario time (--duration): 40 world steps at 10 Hz
POSE_LSB_M = 0.01  # EGO_POSE X/Y resolution [m] (DBC)
# Sensor model 1-sigma position noise is 0.3 m (runtime tracker config); objects are in 0.1 m steps
# and the world extrapolates every second cycle by one sensor period: 1.5 m is well over 3 sigma.
OBJECT_MATCH_M = 1.5


def test_world_object_list_matches_its_ground_truth(bench, tmp_path):
    scn = resolve_scenario(SCENARIO)
    save_scenario(scn, tmp_path / "scenario.json.gz")
    e = scn.ego
    bench.start_ecu(x=e.x, y=e.y, heading=e.heading, speed=e.speed)
    world = bench.start_node("lap-sim", [
        sys.executable, "-m", "firmware_sim.world.cli", "run", "--can", bench.spec,
        "--scenario", str(tmp_path / "scenario.json.gz"), "--json", str(tmp_path / "world.json"),
        "--log", str(tmp_path / "ground_truth.npz"), "--duration", f"{WORLD_SECONDS}"])
    bench.wait_for(lambda: world.process.poll() is not None, 120, "lap-sim run to finish", world)
    assert world.process.returncode == 0, world.log_path.read_text()
    world.expected_exit = True
    r = bench.finish(world_json=tmp_path / "world.json")
    log, w = r.log, r.world
    assert w["status"] == "completed" and w["steps"] == int(WORLD_SECONDS / scn.dt)
    assert w["bad_ego_pose_frames"] == 0, w.get("bad_ego_pose_status")
    for name in ("OBJECT_LIST_HEADER", "OBJECT_GENERAL", "OBJECT_EXTENDED"):
        assert set(log.e2e_summary()[name]) == {"ok"}, log.e2e_summary()[name]

    gt = np.load(tmp_path / "ground_truth.npz")
    _, px, py, _ = log.ego_path()
    # Every ego position the world scored is one the ECU put on the bus.
    bus_xy = np.stack([px, py], 1)
    for x, y in zip(gt["ego_x"], gt["ego_y"]):
        assert np.hypot(*(bus_xy - (x, y)).T).min() <= POSE_LSB_M, (x, y)

    # Objects on the bus, moved to the map frame, against the ground-truth agents at the same step.
    cycles = object_frames(log)
    assert len(cycles) == w["sensor_cycles"]
    errors = []
    for i, (_, objects) in enumerate(cycles):
        # Cycle i goes out after world step i // 2 (lap-sim run steps traffic every second cycle,
        # then publishes), so it shows the states logged for the step after that one.
        step = min(len(gt["ego_x"]) - 1, i // 2 + 1)
        valid = gt["avalid"][step]
        if not valid.any():
            continue
        agents = np.stack([gt["ax"][step][valid], gt["ay"][step][valid]], 1)
        for _, _, _, _, x, y, _ in objects:
            errors.append(np.hypot(*(agents - (x, y)).T).min())
    assert len(errors) > 20, "the sensor reported (almost) nothing"
    errors = np.array(errors)
    # Most detections sit on a true agent; the sensor's false positives are the rest.
    assert np.median(errors) < 2 * OBJECT_MATCH_M / 3, np.median(errors)
    assert np.mean(errors < OBJECT_MATCH_M) > 0.8, np.mean(errors < OBJECT_MATCH_M)
    print(f"world: {len(cycles)} sensor cycles, {len(errors)} detections, median error {np.median(errors):.2f} m, "
          f"{100 * np.mean(errors < OBJECT_MATCH_M):.0f} % within {OBJECT_MATCH_M} m")
