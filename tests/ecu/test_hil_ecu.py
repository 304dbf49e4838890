"""The real lap-ecu process on a bus: the acceptance check of issue 3, automated.

Starts the loopback hub, runs `lap-ecu` (through its console-script module, which builds the
firmware if needed), and plays the planner with the runtime's own codec over python-can, so the
C and the Python E2E implementations are checked against each other."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time

import pytest

from lap_vehicle.bus.codec import Decoder, Encoder
from lap_vehicle.bus.hub import HubThread
from lap_vehicle.bus.transport import open_bus, socketcan_available
from ecu_harness import REASON, STATE

pytestmark = pytest.mark.hil

DRIVE = {"ENGAGE_REQUEST": 1, "MODE": 1, "TARGET_ACCEL": 1.0, "TARGET_CURVATURE": 0.0, "TARGET_SPEED": 10.0}
HEARTBEAT = {"STATE": 2, "FALLBACK_ACTIVE": 0, "INPUTS_VALID": 1, "PLAN_REUSED": 0, "FAULT_CODE": 0,
             "LAST_CYCLE_TIME": 20.0, "DEADLINE_MISSES": 0, "PLAN_AGE": 0.0}


def ecu_env() -> dict:
    # The sanitizer run preloads ASan for the test library; the firmware binary runs without it.
    return {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}


def start_ecu(spec: str, *extra: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "firmware_sim.ecu.cli", "--can", spec, *extra],
                            stderr=subprocess.PIPE, text=True, env=ecu_env(), **kw)


class Listener:
    """Decodes every frame on a background thread; keeps (arrival time, name, values)."""

    def __init__(self, bus):
        self.bus = bus
        self.decoder = Decoder()
        self.frames: list[tuple[float, str, dict]] = []
        self.lock = threading.Lock()
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop:
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            d = self.decoder.decode_message(msg)
            if d.name is not None:
                with self.lock:
                    self.frames.append((time.monotonic(), d.name, d.values if d.usable else None))

    def since(self, t0: float, name: str) -> list[dict]:
        with self.lock:
            return [v for t, n, v in self.frames if t >= t0 and n == name]

    def latest(self, name: str) -> dict | None:
        with self.lock:
            for _, n, v in reversed(self.frames):
                if n == name:
                    return v
        return None

    def wait_for(self, name: str, pred, timeout: float, during=None) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if during is not None:
                during()
            v = self.latest(name)
            if v is not None and pred(v):
                return v
            time.sleep(0.005)
        raise AssertionError(f"timed out waiting for {name}; last {self.latest(name)}")

    def close(self):
        self.stop = True
        self.thread.join(2)


class PlannerStream:
    """Command at 50 Hz and heartbeat at 10 Hz on absolute deadlines, called from a polling loop."""

    def __init__(self, bus, command: dict):
        self.bus, self.command, self.encoder = bus, command, Encoder()
        self.next_cmd = self.next_hb = time.monotonic()

    def service(self):
        now = time.monotonic()
        if now >= self.next_hb:
            self.bus.send(self.encoder.message("PLANNER_STATUS", HEARTBEAT))
            self.next_hb += 0.1
        if now >= self.next_cmd:
            self.bus.send(self.encoder.message("PLANNER_COMMAND", self.command))
            self.next_cmd += 0.02


@pytest.fixture
def hub():
    with HubThread() as h:
        yield h


def test_ecu_on_the_hub_standby_engage_and_safe_stop(hub):
    proc = start_ecu(hub.spec())
    bus = open_bus(hub.spec())
    listener = Listener(bus)
    try:
        listener.wait_for("VEHICLE_STATE", lambda v: True, timeout=60)  # includes a first build
        t0 = time.monotonic()
        time.sleep(2.0)
        rate = len(listener.since(t0, "VEHICLE_STATE")) / (time.monotonic() - t0)
        assert 80 <= rate <= 120, rate  # about 100 Hz on a shared machine
        assert all(v is not None for v in listener.since(t0, "VEHICLE_STATE"))  # every CRC valid
        status = listener.latest("ECU_STATUS")
        assert status["STATE"] == STATE["STANDBY"]

        stream = PlannerStream(bus, dict(DRIVE))
        listener.wait_for("ECU_STATUS", lambda v: v["STATE"] == STATE["ENGAGED"], 3.0, stream.service)
        x0 = listener.latest("EGO_POSE")["X"]
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            stream.service()
            time.sleep(0.002)
        moved = listener.latest("EGO_POSE")["X"] - x0
        assert moved > 0.3, moved  # ~1 m/s^2 for 1.5 s
        assert listener.latest("VEHICLE_STATE")["ENGAGED"] == 1

        # The planner dies: the ECU's own timeout stops the vehicle.
        stopped_at = time.monotonic()
        status = listener.wait_for("ECU_STATUS", lambda v: v["STATE"] == STATE["SAFE_STOP"], 1.0)
        assert status["REASON"] == REASON["COMMAND_TIMEOUT"]
        assert time.monotonic() - stopped_at < 0.5
        listener.wait_for("VEHICLE_STATE", lambda v: v["STANDSTILL"] == 1, 10.0)
        status = listener.wait_for("ECU_STATUS", lambda v: v["STATE"] == STATE["STANDBY"], 1.0)
        assert status["REASON"] == REASON["STOPPED"]
        assert listener.latest("VEHICLE_STATE")["SPEED"] == 0.0
    finally:
        listener.close()
        proc.terminate()
        _, err = proc.communicate(timeout=10)
        bus.shutdown()
    assert proc.returncode == 0, err
    assert "state STANDBY" in err


def test_ecu_lockstep_advances_only_when_told(hub):
    proc = start_ecu(hub.spec(), "--lockstep", "--speed", "5", stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    bus = open_bus(hub.spec())
    listener = Listener(bus)
    try:
        proc.stdin.write("step 10\n")
        proc.stdin.flush()
        first = proc.stdout.readline()
        assert first.startswith("t_us=100000 state=STANDBY"), first
        time.sleep(0.5)  # wall time passes, simulated time does not
        assert len(listener.since(0.0, "VEHICLE_STATE")) == 10
        proc.stdin.write("step 100\n")
        proc.stdin.flush()
        line = proc.stdout.readline()
        assert line.startswith("t_us=1100000 state=STANDBY"), line
        fields = dict(kv.split("=") for kv in line.split())
        assert float(fields["x"]) == pytest.approx(5.0 * 1.1, abs=0.01)  # 5 m/s held for 1.1 s
        time.sleep(0.3)
        assert len(listener.since(0.0, "VEHICLE_STATE")) == 110
        # The master sends the planner's frames, lets them arrive, then advances 20 ms.
        encoder = Encoder()
        for i in range(10):
            if i % 5 == 0:
                bus.send(encoder.message("PLANNER_STATUS", HEARTBEAT))
            bus.send(encoder.message("PLANNER_COMMAND", DRIVE))
            time.sleep(0.03)
            proc.stdin.write("step 2\n")
            proc.stdin.flush()
            line = proc.stdout.readline()
        assert "state=ENGAGED" in line, line
        proc.stdin.write("quit\n")
        proc.stdin.flush()
        assert proc.wait(10) == 0
    finally:
        listener.close()
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
        bus.shutdown()


def test_bad_spec_is_one_clear_error():
    proc = subprocess.run([sys.executable, "-m", "firmware_sim.ecu.cli", "--can", "ftp://nowhere"],
                          capture_output=True, text=True, env=ecu_env())
    assert proc.returncode == 2
    assert "bad --can spec 'ftp://nowhere'" in proc.stderr


def test_absent_hub_is_one_clear_error():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.run([sys.executable, "-m", "firmware_sim.ecu.cli", "--can", f"socketcand://127.0.0.1:{port}/vcan0"],
                          capture_output=True, text=True, env=ecu_env(), timeout=60)
    assert proc.returncode == 2
    assert "cannot connect" in proc.stderr and "lap-vcan" in proc.stderr


_CAN_OK, _CAN_WHY = socketcan_available()


@pytest.mark.skipif(not _CAN_OK, reason=f"SocketCAN backend not testable here: {_CAN_WHY}")
def test_ecu_on_socketcan_vcan0():
    if not os.path.exists("/sys/class/net/vcan0"):
        pytest.skip("no vcan0 interface (sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0)")
    proc = start_ecu("vcan0", "--duration", "1.5")
    bus = open_bus("vcan0")
    listener = Listener(bus)
    try:
        time.sleep(1.0)
        assert len(listener.since(0.0, "VEHICLE_STATE")) > 50
    finally:
        listener.close()
        proc.communicate(timeout=10)
        bus.shutdown()
    assert proc.returncode == 0


def test_socketcan_unavailable_is_one_clear_error():
    if _CAN_OK:
        pytest.skip("this kernel has SocketCAN; the error path is not reachable")
    proc = subprocess.run([sys.executable, "-m", "firmware_sim.ecu.cli", "--can", "vcan0"],
                          capture_output=True, text=True, env=ecu_env(), timeout=60)
    assert proc.returncode == 2 and "SocketCAN is not available" in proc.stderr
