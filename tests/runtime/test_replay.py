"""`lap-vehicle replay` is deterministic: the same log gives the same setpoints, bit for bit."""
import json
import math
import subprocess
import sys

import can
import pytest

from lap_vehicle.bus import Encoder
from lap_vehicle.cli import DEFAULT_MODEL


def _lane(i, y):
    return {"id": i, "centerline": [[-50, y], [400, y]], "left_boundary": [[-50, y + 1.75], [400, y + 1.75]],
            "right_boundary": [[-50, y - 1.75], [400, y - 1.75]], "speed_limit": 15.0}


def _write_log(path, seconds=2.0):
    """A drive at 8 m/s past a slower car, at the DBC rates, as the ECU and sensor send it."""
    enc = Encoder()
    writer = can.Logger(str(path))
    t0 = 1000.0
    for k in range(int(seconds * 100)):  # 10 ms slots
        t = t0 + 0.01 * k
        x = 8.0 * 0.01 * k
        frames = [enc.message("VEHICLE_STATE", {"ENGAGED": 1, "STANDSTILL": 0, "FAULT": 0, "SPEED": 8.0,
                                                "ACCEL": 0.0, "CURVATURE": 0.0}),
                  enc.message("VEHICLE_DYNAMICS", {"YAW_RATE": 0.0, "LAT_ACCEL": 0.0, "STEER_ANGLE": 0.0})]
        if k % 2 == 0:
            frames.append(enc.message("EGO_POSE", {"X": x, "Y": 0.0, "HEADING": 0.0}))
        if k % 10 == 0:
            frames.append(enc.message("ECU_STATUS", {"STATE": 2, "REASON": 1, "ACCEL_CLAMPS": 0,
                                                     "JERK_CLAMPS": 0, "CURVATURE_CLAMPS": 0,
                                                     "CURVATURE_RATE_CLAMPS": 0, "LAT_ACCEL_CLAMPS": 0}))
        if k % 5 == 0:
            lead_x = 30.0 + 5.0 * 0.01 * k
            frames.append(enc.message("OBJECT_LIST_HEADER", {"SENSOR_STATUS": 0, "NUM_OBJECTS": 1,
                                                             "MEAS_CYCLE": k // 5, "MEAS_LATENCY": 0.0}))
            frames.append(enc.message("OBJECT_GENERAL", {"OBJ_ID": 4, "X": round(lead_x - x, 1), "Y": 0.0,
                                                         "VX": 5.0, "VY": 0.0}))
            frames.append(enc.message("OBJECT_EXTENDED", {"OBJ_ID": 4, "OBJ_INDEX": 0, "CLASS": 1, "LENGTH": 4.5,
                                                          "WIDTH": 1.9, "HEADING": 0.0, "EXIST_PROB": 1.0}))
        for msg in frames:
            msg.timestamp = t
            msg.channel = "vcan0"
            writer.on_message_received(msg)
    writer.stop()


def test_replay_is_deterministic(tmp_path):
    assert DEFAULT_MODEL.is_file(), "the shipped artifact is part of the repository"
    log = tmp_path / "drive.log"
    _write_log(log)
    scenario = tmp_path / "map.json"
    scenario.write_text(json.dumps({"map": {"lanes": [_lane(1, 0.0), _lane(2, 3.5)]}, "route": [1],
                                    "ego": {"x": 0, "y": 0, "heading": 0, "speed": 8}}))
    outputs = []
    for run in range(2):
        out = tmp_path / f"replay{run}"
        result = subprocess.run([sys.executable, "-m", "lap_vehicle.cli", "replay", str(log), "--map",
                                 str(scenario), "--out", str(out)], capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr
        outputs.append((out / "setpoints.csv").read_text())
        report = json.loads((out / "report.json").read_text())
        assert report["cycles"] == 19 and report["outcomes"].get("planned", 0) >= 15
    assert outputs[0] == outputs[1]
    rows = outputs[0].splitlines()[1:]
    assert len(rows) == 99  # 2 s of 20 ms setpoints after the first frame
    engaged = [r for r in rows if r.split(",")[1] == "1"]
    assert engaged and all(math.isfinite(float(r.split(",")[3])) for r in engaged)
