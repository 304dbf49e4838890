"""`lap-sim run --lockstep` against a fake ECU on the loopback hub."""
import argparse
import json
import math
import threading
import time

import numpy as np
import pytest

pytest.importorskip("lap_vehicle.bus")
from lap_vehicle.bus import Decoder, Encoder, open_bus  # noqa: E402
from lap_vehicle.bus.hub import HubThread  # noqa: E402

from firmware_sim.world.cli import resolve_scenario  # noqa: E402
from firmware_sim.world.hil import run_hil  # noqa: E402

pytestmark = pytest.mark.hil
SCENARIO = "follow_lead-4000000-3"


def test_lockstep_world_process(tmp_path):
    scn = resolve_scenario(SCENARIO)
    ex = scn.expert
    k0 = scn.start_step
    with HubThread() as hub:
        spec = hub.spec()
        out = tmp_path / "res.json"
        args = argparse.Namespace(can=spec, scenario=SCENARIO, lockstep=True, json=str(out), log=str(tmp_path / "gt.npz"),
                                  seed=1, duration=None, timeout=5.0)
        world = threading.Thread(target=run_hil, args=(args,), daemon=True)
        world.start()
        ecu = open_bus(spec)
        t_wait = time.time() + 60
        while sum(len(m) for m in hub.hub.channels.values()) < 2 and time.time() < t_wait:
            time.sleep(0.05)  # the world process builds its scenario, then joins the hub
        time.sleep(0.3)
        enc, dec = Encoder(), Decoder()
        headers, objects, bad = [], 0, 0
        # replay the expert drive as the ECU would report it: 50 Hz poses
        n_poses = (scn.num_steps - 1 - k0) * 5 + 5
        for i in range(n_poses):
            t = i * 0.02
            f = k0 + t / scn.dt
            k = min(int(f), scn.num_steps - 2)
            u = f - k
            x = ex.x[k] * (1 - u) + ex.x[k + 1] * u
            y = ex.y[k] * (1 - u) + ex.y[k + 1] * u
            h = math.atan2(math.sin(ex.heading[k]), math.cos(ex.heading[k]))
            v = float(np.hypot(ex.vx[k], ex.vy[k]))
            ecu.send(enc.message("VEHICLE_STATE", {"ENGAGED": 1, "STANDSTILL": 0, "FAULT": 0, "SPEED": v, "ACCEL": 0.0, "CURVATURE": 0.0}))
            ecu.send(enc.message("EGO_POSE", {"X": x, "Y": y, "HEADING": h}))
            time.sleep(0.003)
            while True:
                m = ecu.recv(timeout=0.0)
                if m is None:
                    break
                d = dec.decode_message(m)
                if not d.usable:
                    bad += 1
                elif d.name == "OBJECT_LIST_HEADER":
                    headers.append(int(d.values["NUM_OBJECTS"]))
                elif d.name == "OBJECT_GENERAL":
                    objects += 1
        world.join(30)
        t_end = time.time() + 2
        while time.time() < t_end:
            m = ecu.recv(timeout=0.1)
            if m is None:
                continue
            d = dec.decode_message(m)
            if d.usable and d.name == "OBJECT_LIST_HEADER":
                headers.append(int(d.values["NUM_OBJECTS"]))
            elif d.usable and d.name == "OBJECT_GENERAL":
                objects += 1
        ecu.shutdown()
    assert not world.is_alive()
    res = json.loads(out.read_text())
    assert res["status"] == "completed", res
    assert res["steps"] == scn.num_steps - 1 - k0
    assert 2 * res["steps"] - 1 <= res["sensor_cycles"] <= 2 * res["steps"]
    assert bad == 0
    assert len(headers) == res["sensor_cycles"]
    assert objects == sum(headers) and sum(headers) > 0
    assert res["score"] > 0.8 and res["collision"] == 1.0
    assert (tmp_path / "gt.npz").exists()


def test_the_world_publishes_each_signalled_lanes_state_in_range():
    """SIGNAL_STATE: one frame per signalled lane within SIGNAL_RANGE_M of the ego, with the state
    of the traffic's current step; none for an ego far from every junction."""
    import can

    from firmware_sim.world.hil import SIGNAL_RANGE_M, HILWorld, Pose
    from firmware_sim.world.sensors import SensorConfig, SensorModel

    scn = resolve_scenario("left_turn-4000003")
    with can.Bus(interface="virtual", channel="signals") as tx, can.Bus(interface="virtual", channel="signals") as rx:
        world = HILWorld(scn, tx, Encoder(), SensorModel(SensorConfig(), seed=0))
        sent = world.publish_signals(Pose(scn.ego.x, scn.ego.y, scn.ego.heading, 0.0))
        dec, got = Decoder(), {}
        while (m := rx.recv(timeout=0.2)) is not None:
            d = dec.decode_message(m)
            assert d.usable and d.name == "SIGNAL_STATE"
            got[int(d.values["LANE_ID"])] = int(d.values["STATE"])
        far = world.publish_signals(Pose(scn.ego.x + 10 * SIGNAL_RANGE_M, scn.ego.y, 0.0, 0.0))
    lanes = {lane.id: lane for lane in scn.map.lanes}
    expected = {tl.lane_id: int(tl.states[scn.start_step]) for tl in scn.traffic_lights
                if np.hypot(*(np.asarray(lanes[tl.lane_id].centerline[0]) - [scn.ego.x, scn.ego.y])) <= SIGNAL_RANGE_M}
    assert sent == len(got) == len(expected) > 0 and got == expected
    assert got[22] == 3  # the ego's route connector: red
    assert far == 0 and world.frames_sent == sent
