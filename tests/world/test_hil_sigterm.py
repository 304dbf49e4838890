"""`lap-sim run` stopped by a signal (a rig supervisor's SIGTERM, Ctrl-C) still writes its result
JSON, marked interrupted with the steps it completed, and exits cleanly."""
import json
import math
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("lap_vehicle.bus")
from lap_vehicle.bus import Decoder, Encoder, open_bus  # noqa: E402
from lap_vehicle.bus.hub import HubThread  # noqa: E402

from firmware_sim.rig.report import analyse_run  # noqa: E402
from firmware_sim.world.cli import resolve_scenario  # noqa: E402

pytestmark = pytest.mark.hil
SCENARIO = "follow_lead-4000000-3"  # 3 s: 30 world steps
ROOT = Path(__file__).resolve().parents[2]


class World:
    """`lap-sim run` as a child process on the hub; its stdout lines on a queue."""

    def __init__(self, spec: str, out: Path, *extra: str):
        self.lines: queue.Queue = queue.Queue()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_sim.world.cli", "run", "--can", spec, "--scenario", SCENARIO,
             "--json", str(out / "world.json"), "--log", str(out / "ground_truth.npz"), "--timeout", "30", *extra],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)

    def wait_line(self, text: str, timeout: float = 60.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            try:
                if text in self.lines.get(timeout=0.2):
                    return
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
        raise AssertionError(f"no {text!r} from lap-sim run: {''.join(self.output)[-2000:]}")

    def stop(self, signum: int, timeout: float = 30.0) -> int:
        self.proc.send_signal(signum)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise


def _pose_sender(spec: str, scn):
    """Send ECU-like EGO_POSE + VEHICLE_STATE along the logged expert drive, pose i at t = i x 20 ms."""
    bus = open_bus(spec)
    enc, ex, k0 = Encoder(), scn.expert, scn.start_step

    def send(i: int) -> None:
        f = k0 + i * 0.02 / scn.dt
        k = min(int(f), scn.num_steps - 2)
        u = f - k
        x = ex.x[k] * (1 - u) + ex.x[k + 1] * u
        y = ex.y[k] * (1 - u) + ex.y[k + 1] * u
        h = math.atan2(math.sin(ex.heading[k]), math.cos(ex.heading[k]))
        v = float(np.hypot(ex.vx[k], ex.vy[k]))
        bus.send(enc.message("VEHICLE_STATE", {"ENGAGED": 1, "STANDSTILL": 0, "FAULT": 0, "SPEED": v, "ACCEL": 0.0, "CURVATURE": 0.0}))
        bus.send(enc.message("EGO_POSE", {"X": x, "Y": y, "HEADING": h}))

    return bus, send


def _count_headers(bus, dec, until: int, timeout: float = 30.0) -> int:
    n, t_end = 0, time.monotonic() + timeout
    while n < until and time.monotonic() < t_end:
        m = bus.recv(timeout=0.1)
        if m is not None:
            d = dec.decode_message(m)
            if d.usable and d.name == "OBJECT_LIST_HEADER":
                n += 1
    return n


def _result(out: Path) -> dict:
    path = out / "world.json"
    assert path.exists(), "no result JSON after the signal"
    assert not (out / "world.json.tmp").exists()
    return json.loads(path.read_text())


def test_sigterm_mid_run_writes_an_interrupted_result(tmp_path):
    scn = resolve_scenario(SCENARIO)
    with HubThread() as hub:
        spec = hub.spec()
        ecu, send = _pose_sender(spec, scn)
        world = World(spec, tmp_path, "--lockstep")
        try:
            world.wait_line("lap-sim run: " + scn.id)
            time.sleep(0.3)  # the hub holds a new client's frames back briefly
            steps = 10
            for i in range(steps * 5):  # 5 poses of 20 ms per world step
                send(i)
                time.sleep(0.002)
            # sensor cycles: one at the first pose, then one per 50 ms boundary crossed
            assert _count_headers(ecu, Decoder(), until=2 * steps) == 2 * steps
            code = world.stop(signal.SIGTERM)
        finally:
            if world.proc.poll() is None:
                world.proc.kill()
            ecu.shutdown()
    out = "".join(world.output)
    assert code == 0, out[-2000:]
    assert "Traceback" not in out, out[-2000:]
    res = _result(tmp_path)
    assert res["status"] == "interrupted" and res["interrupted"] is True and res["signal"] == "SIGTERM"
    assert res["steps"] == steps and res["steps_planned"] == scn.num_steps - 1 - scn.start_step
    assert 0.0 <= res["score"] <= 1.0 and res["collision"] == 1.0  # the partial run is scored
    assert (tmp_path / "ground_truth.npz").exists()
    assert "stopped by SIGTERM after 10 of 30 steps" in out
    # the rig's report reads it as any other world result
    a = analyse_run(tmp_path)
    assert a["world"]["status"] == "interrupted" and a["world"]["steps"] == steps


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_before_the_first_pose_still_writes_a_result(tmp_path, signum):
    with HubThread() as hub:
        world = World(hub.spec(), tmp_path)  # free-running, waiting for EGO_POSE
        try:
            world.wait_line("lap-sim run: ")
            code = world.stop(signum)
        finally:
            if world.proc.poll() is None:
                world.proc.kill()
    assert code == 0, "".join(world.output)[-2000:]
    res = _result(tmp_path)
    assert res["status"] == "interrupted" and res["signal"] == signal.Signals(signum).name
    assert res["steps"] == 0 and "error" in res
    assert analyse_run(tmp_path)["world"]["steps"] == 0
