"""Bus logging: every frame at full project bus load lands in a candump log that cantools reads."""
import subprocess
import sys
import threading
import time

import can

from lap_vehicle.bus import Encoder, load_database, open_bus
from lap_vehicle.bus.dbc import dbc_path
from lap_vehicle.bus.hub import JOIN_HOLD_S
from lap_vehicle.bus.recorder import BusRecorder

# One second of the project's full bus load, by DBC cycle time: 100 Hz state x2, 50 Hz command and
# pose, 10 Hz planner heartbeat + ECU status + ECU diag, 20 Hz object lists of 32 objects (1 + 2 x 32 frames),
# and 10 Hz signal states of 32 lanes (one frame each).
FULL_LOAD_PER_S = 2 * 100 + 2 * 50 + 4 * 10 + 20 * (1 + 2 * 32) + 10 * 32


def _full_load_second(encoder):
    frames = []
    db = load_database()
    for message in db.messages:
        if message.name.startswith("OBJECT_") and message.name != "OBJECT_LIST_HEADER":
            per_s = 20 * 32
        elif message.name == "SIGNAL_STATE":
            per_s = 10 * 32
        else:
            per_s = round(1000 / message.cycle_time)
        values = {s.name: max(s.minimum, 0) for s in message.signals
                  if s.name not in ("CRC", "COUNTER")}
        frames += [encoder.message(message.name, values) for _ in range(per_s)]
    return frames


def test_full_bus_load_is_logged_without_loss(hub, tmp_path):
    encoder = Encoder()
    frames = _full_load_second(encoder)
    assert len(frames) == FULL_LOAD_PER_S
    sender, listener = open_bus(hub.spec()), open_bus(hub.spec())
    log = tmp_path / "bus.log"
    recorder = BusRecorder(listener, log)
    time.sleep(JOIN_HOLD_S + 0.05)
    seconds = 3
    # Paced at the real rate in 10 ms slots, as the ECU, sensor and planner would send.
    per_slot = len(frames) // 100
    start = time.monotonic()
    for second in range(seconds):
        for slot in range(100):
            chunk = frames[slot * per_slot:(slot + 1) * per_slot] if slot < 99 else frames[99 * per_slot:]
            for msg in chunk:
                sender.send(msg)
            deadline = start + second + (slot + 1) * 0.01
            time.sleep(max(0.0, deadline - time.monotonic()))
    deadline = time.monotonic() + 10
    while recorder.count < seconds * len(frames) and time.monotonic() < deadline:
        time.sleep(0.05)
    recorder.stop()
    sender.shutdown()
    listener.shutdown()
    lines = log.read_text().splitlines()
    assert recorder.count == seconds * len(frames)
    assert len(lines) == seconds * len(frames)

    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(dbc_path())], input="\n".join(lines[:200]) + "\n",
                             capture_output=True, text=True, check=True).stdout
    assert decoded.count("VEHICLE_STATE(") + decoded.count("PLANNER_COMMAND(") > 0
    assert "Unknown frame" not in decoded


def test_log_replays_with_python_can(hub, tmp_path):
    sender, listener = open_bus(hub.spec()), open_bus(hub.spec())
    log = tmp_path / "bus.log"
    with BusRecorder(listener, log) as recorder:
        time.sleep(JOIN_HOLD_S + 0.05)
        for i in range(50):
            sender.send(can.Message(arbitration_id=0x210, data=bytes([i] * 8), is_extended_id=False))
        deadline = time.monotonic() + 5
        while recorder.count < 50 and time.monotonic() < deadline:
            time.sleep(0.02)
    sender.shutdown()
    listener.shutdown()
    replayed = list(can.LogReader(str(log)))
    assert [m.data[0] for m in replayed] == list(range(50))
