"""`lap-vehicle --lockstep`'s driver on python-can's in-process virtual bus: frames are taken in
only at a tick, the 20 ms / 100 ms work runs exactly when due on simulated time, the command
protocol answers `done T_US`, and the same inputs give the same frames out."""
import io
import itertools

import can
import numpy as np

from lap_vehicle.bus import Decoder, Encoder
from lap_vehicle.features.snapshot import LanePolyline
from lap_vehicle.runtime.inputs import InputCache
from lap_vehicle.runtime.lockstep import LockstepDriver, WallTimer
from lap_vehicle.runtime.planner_loop import LoopConfig, MapContext, PlanningLoop
from lap_vehicle.runtime.setpoints import SetpointStream
from lap_vehicle.runtime.timing import FakeClock
from lap_vehicle.runtime.watchdog import LatencyWatchdog

_channels = itertools.count()
SPEED = 10.0


def _plan(_features):
    t = 0.1 * np.arange(1, 81)
    return np.stack([SPEED * t, 0 * t, np.ones_like(t), 0 * t], -1)[None].repeat(2, 0)


def _lane():
    x = np.linspace(-50, 500, 111)
    return LanePolyline(id=1, centerline=np.stack([x, 0 * x], 1), left_boundary=np.stack([x, 0 * x + 1.75], 1),
                        right_boundary=np.stack([x, 0 * x - 1.75], 1), speed_limit=15.0)


class Runtime:
    """The runtime's components on one end of a virtual bus, the 'ECU' on the other."""

    def __init__(self):
        channel = f"lockstep-test-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.ecu = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.clock = FakeClock(0.0)
        self.inputs = InputCache(clock=self.clock.now)
        self.stream = SetpointStream(self.bus, self.clock)
        self.watchdog = LatencyWatchdog(budget_s=0.08)
        self.timer = WallTimer(_plan)
        self.loop = PlanningLoop(self.clock, self.inputs, self.timer, MapContext(lanes=[_lane()], route_lane_ids=[1]),
                                 self.stream, self.watchdog, LoopConfig())
        self.driver = LockstepDriver(self.bus, self.clock, [self.inputs], self.stream, self.loop, self.timer)
        self.enc, self.dec = Encoder(), Decoder()
        self.x = 0.0

    def send_inputs(self, objects=True):
        send = self.ecu.send
        send(self.enc.message("VEHICLE_STATE", {"ENGAGED": 1, "STANDSTILL": 0, "FAULT": 0, "SPEED": SPEED,
                                                "ACCEL": 0.0, "CURVATURE": 0.0}))
        send(self.enc.message("EGO_POSE", {"X": self.x, "Y": 0.0, "HEADING": 0.0}))
        send(self.enc.message("ECU_STATUS", {"STATE": 1, "REASON": 0, "ACCEL_CLAMPS": 0, "JERK_CLAMPS": 0,
                                             "CURVATURE_CLAMPS": 0, "CURVATURE_RATE_CLAMPS": 0,
                                             "LAT_ACCEL_CLAMPS": 0}))
        if objects:
            send(self.enc.message("OBJECT_LIST_HEADER", {"SENSOR_STATUS": 0, "NUM_OBJECTS": 0, "MEAS_CYCLE": 0,
                                                         "MEAS_LATENCY": 0.0}))
        self.x += SPEED * 0.02

    def out(self):
        frames = []
        while (msg := self.ecu.recv(timeout=0)) is not None:
            frames.append(msg)
        return frames

    def close(self):
        self.bus.shutdown()
        self.ecu.shutdown()


def test_work_runs_exactly_when_due_on_simulated_time():
    rt = Runtime()
    try:
        names = []
        for k in range(11):  # 0 .. 200 ms
            rt.driver.tick(k * 20_000)
            assert rt.clock.now() == k * 0.02
            names.append([rt.dec.decode_message(m).name for m in rt.out()])
        assert all(n.count("PLANNER_COMMAND") == 1 for n in names)  # one 20 ms tick per tick
        assert [i for i, n in enumerate(names) if "PLANNER_STATUS" in n] == [0, 5, 10]  # 10 Hz heartbeat
        assert rt.watchdog.cycles == 3  # planning at 0, 100, 200 ms
        assert [r.start for r in rt.watchdog.recent] == [0.0, 0.1, 0.2]
        # a tick that skips ahead runs every 20 ms tick it passed over, at the new time
        rt.driver.tick(300_000)
        assert [rt.dec.decode_message(m).name for m in rt.out()].count("PLANNER_COMMAND") == 5
        assert rt.watchdog.cycles == 4
    finally:
        rt.close()


def test_frames_are_taken_in_only_at_a_tick_through_the_e2e_path():
    rt = Runtime()
    try:
        rt.driver.tick(0)
        rt.send_inputs()
        assert rt.inputs.latest("EGO_POSE") is None  # nothing is read between ticks: no thread
        bad = rt.enc.message("EGO_POSE", {"X": 1.0, "Y": 0.0, "HEADING": 0.0})
        bad.data = bytearray(bad.data)
        bad.data[0] ^= 0xFF  # the CRC byte no longer matches
        rt.ecu.send(bad)
        assert rt.driver.tick(20_000) == 5
        pose = rt.inputs.latest("EGO_POSE")
        assert pose is not None and pose.values["X"] == 0.0
        assert rt.inputs.age("EGO_POSE") == 0.0  # received at the tick's simulated time
        assert rt.inputs.decoder.summary()["EGO_POSE"]["bad_crc"] == 1
    finally:
        rt.close()


def test_engages_on_valid_inputs_and_runs_deterministically():
    def run():
        rt = Runtime()
        try:
            frames = []
            for k in range(60):
                rt.driver.tick(k * 20_000)
                frames += [(m.arbitration_id, bytes(m.data)) for m in rt.out()]
                rt.send_inputs(objects=k % 2 == 0)
            assert rt.loop.engaged and rt.watchdog.deadline_misses == 0
            assert len(rt.timer.inference_s) > 0 and rt.driver.report()["mode"] == "lock-step"
            return frames
        finally:
            rt.close()

    first, second = run(), run()
    dec = Decoder()
    assert any(dec.decode_message(can.Message(arbitration_id=i, data=d, is_extended_id=False)).values
               .get("ENGAGE_REQUEST") == 1 for i, d in first if i == 0x100)
    assert first == second


def test_command_protocol():
    rt = Runtime()
    try:
        out = io.StringIO()
        why = rt.driver.serve(io.StringIO("tick 0\ntick x\ntick -5\ntick 40000\ntick 20000\nbogus\n\ntick 60000\nquit\n"
                                          "tick 80000\n"), out)
        assert why == "quit"
        lines = out.getvalue().splitlines()
        assert lines[0] == "done 0" and lines[3] == "done 40000" and lines[-1] == "done 60000"
        assert [line.startswith("error: ") for line in lines] == [False, True, True, False, True, True, True, False]
        assert "back in time" in lines[4]
        assert rt.driver.now_us == 60_000
        assert rt.driver.serve(io.StringIO("tick 80000\n"), io.StringIO()) == "eof"
    finally:
        rt.close()


def test_cli_refuses_lockstep_with_options_it_cannot_honour(tmp_path):
    import subprocess
    import sys

    for extra in (["--log-bus", str(tmp_path / "bus.log")], ["--fault-stall-inference", "3"]):
        proc = subprocess.run([sys.executable, "-m", "lap_vehicle.cli", "--can", "virtual:x", "--lockstep", *extra],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "--lockstep cannot be combined" in proc.stderr, proc.stderr
