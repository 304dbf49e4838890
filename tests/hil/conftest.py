"""HIL fixtures: a bench (bus + recorder + supervised processes) per test, on every bus backend.

Each test runs on the loopback hub `lap-vcan` and, where the kernel has SocketCAN and a `vcan0`
interface exists, again on `vcan0` (skipped here with the reason). Assertions come from the
candump log of the whole bus (`firmware_sim.rig.buslog`), never from a node's opinion of itself.
"""
from __future__ import annotations

import json
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from firmware_sim.rig.bench import Bench, SenderCounts
from firmware_sim.rig.buslog import BusLog, SPECS
from firmware_sim.rig.supervisor import tail
from lap_vehicle.bus import load_database, socketcan_available

HERE = Path(__file__).resolve().parent
NODES = HERE / "nodes.py"
# What the world (the DBC's SENSOR node) sends: the object list and the signal states.
WORLD_IDS = {m.frame_id for m in load_database().messages if m.senders == ["SENSOR"]}
ECU_IDS = {spec.frame_id for spec in SPECS.values() if spec.name in
           ("VEHICLE_STATE", "VEHICLE_DYNAMICS", "EGO_POSE", "ECU_STATUS", "ECU_DIAG")}


def _vcan0_reason() -> str | None:
    ok, why = socketcan_available()
    if not ok:
        return f"SocketCAN not available here: {why}"
    if not os.path.exists("/sys/class/net/vcan0"):
        return "no vcan0 interface (sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0)"
    return None


@pytest.fixture(params=["hub", "vcan0"])
def bus_spec(request):
    """None: the bench starts its own loopback hub; 'vcan0': kernel CAN."""
    if request.param == "vcan0":
        reason = _vcan0_reason()
        if reason:
            pytest.skip(reason)
        return "vcan0"
    return None


@dataclass
class Result:
    log: BusLog
    counts: SenderCounts
    nodes: dict[str, dict]
    world: dict | None = None  # `lap-sim run`'s JSON result (score, ground-truth counts)


class HilBench(Bench):
    """A Bench with the test nodes of tests/hil/nodes.py and a checked shut-down."""

    def node(self, role: str, *args: str, name: str | None = None, spec: str | None = None, control: bool = False):
        name = name or role
        out = self.run_dir / f"{name}.json"
        return self.start_node(name, [sys.executable, str(NODES), role, "--can", spec or self.spec, "--out", str(out),
                                      *args], control=control)

    def second_hub(self, name: str = "lap-vcan-a") -> str:
        """Another loopback hub (a second bus segment); returns its spec."""
        from firmware_sim.rig.bench import HUB_START_TIMEOUT_S, _HUB_LISTENING

        child = self.group.start(name, [sys.executable, "-m", "lap_vehicle.bus.hub", "--port", "0"])
        port = self._wait_log(child, _HUB_LISTENING, HUB_START_TIMEOUT_S)
        return f"socketcand://127.0.0.1:{int(port.group(1))}/vcan0"

    def finish(self, killed_ids: tuple[int, ...] = (), first: tuple[str, ...] = (),
               senders: tuple[str, ...] | None = None, world_json: Path | None = None) -> Result:
        """Stop everything, check that no node crashed and no frame was lost.

        `killed_ids`: IDs sent only by a node the test SIGKILLed, which could not report its
        counts; for those the hub's own intake count is the sender-side figure. `senders`: the
        nodes whose `sent` counts went onto the recorded bus (default: all).
        """
        crashed = self.group.crashed()
        counts = self.stop(first=first)
        assert not crashed, "\n".join(f"{c.name} exited {c.returncode}:\n{c.log_tail}" for c in crashed)
        nodes = {}
        for child in self.group.children:
            report = self.run_dir / f"{child.name}.json"
            if report.exists():
                nodes[child.name] = json.loads(report.read_text())
        # A test node that was not killed on purpose always reports its counts; without them the
        # frames it sent have no sender, so say which node and how it ended, not just "lost data".
        silent = [c for c in self.group.children
                  if str(NODES) in c.argv and not c.killed and c.name not in nodes]
        assert not silent, "\n".join(
            f"test node {c.name} wrote no report (exit code {c.process.returncode}"
            f"{', SIGKILL: it did not exit within the stop timeout' if c.process.returncode == -signal.SIGKILL else ''}):\n"
            f"{tail(c.log_path)}" for c in silent)
        vehicle_report = self.run_dir / "watchdog" / "report.json"
        if any(c.name == "lap-vehicle" for c in self.group.children) and vehicle_report.exists():
            # lap-vehicle counts its own TX in the watchdog report it writes at exit.
            sent = json.loads(vehicle_report.read_text()).get("setpoints", {})
            nodes["lap-vehicle"] = {"sent": {str(SPECS["PLANNER_COMMAND"].frame_id): sent.get("commands_sent", 0),
                                             str(SPECS["PLANNER_STATUS"].frame_id): sent.get("status_sent", 0),
                                             str(SPECS["PLANNER_PATH"].frame_id): sent.get("paths_sent", 0)}}
        counts.nodes = nodes
        result = Result(BusLog.load(self.bus_log), counts, nodes)
        world_frames = None
        if world_json is not None:
            result.world = json.loads(Path(world_json).read_text())
            world_frames = result.world["frames_sent"]
        assert_no_data_lost(result, killed_ids, senders, world_frames)
        return result


def assert_no_data_lost(r: Result, killed_ids: tuple[int, ...] = (), senders: tuple[str, ...] | None = None,
                        world_frames: int | None = None) -> None:
    """The candump holds exactly what the senders say they sent: per ID, and in total."""
    by_id = r.log.counts_by_id()
    if r.counts.hub_frames_in is not None:
        assert r.counts.hub_dropped == 0, f"the hub dropped {r.counts.hub_dropped} frames"
        assert len(r.log) == r.counts.hub_frames_in, (len(r.log), r.counts.hub_frames_in)
    assert r.counts.ecu is not None, "lap-ecu wrote no exit line"
    assert r.counts.ecu["tx_dropped"] == 0 and r.counts.ecu["tx_errors"] == 0, r.counts.ecu
    assert sum(n for i, n in by_id.items() if i in ECU_IDS) == r.counts.ecu["tx"], (by_id, r.counts.ecu)
    expected: dict[int, int] = {}
    for name, report in r.nodes.items():
        if senders is not None and name not in senders:
            continue
        for can_id, n in report["sent"].items():
            if int(can_id) not in killed_ids:
                expected[int(can_id)] = expected.get(int(can_id), 0) + n
    logged = {i: n for i, n in by_id.items() if i not in ECU_IDS and i not in killed_ids}
    if world_frames is not None:  # `lap-sim run` reports one total for its object-list and signal frames
        assert sum(logged.pop(i, 0) for i in WORLD_IDS) == world_frames, (by_id, world_frames)
    assert logged == expected, {i: (logged.get(i), expected.get(i)) for i in set(logged) | set(expected)
                                if logged.get(i) != expected.get(i)}


ECU_RESUME_WINDOW_S = 0.3  # [s] a COMMAND_TIMEOUT safe stop may resume this long (docs/ecu.md)


def assert_stops_resumed(log: BusLog, t_from: float, t_to: float, ecu_resumes: int) -> list[tuple[float, float]]:
    """Every safe stop that began in [t_from, t_to) was a COMMAND_TIMEOUT that the ECU ended
    itself (RESUMED) within its resume window, and the ECU counted each one; returns the stops."""
    stops = [(a, b) for a, b in log.fault_intervals(t_from) if a < t_to]
    for start, end in stops:
        assert end is not None and end - start <= ECU_RESUME_WINDOW_S + 0.02, (start, end, log.ecu_timeline())
    reasons = {c.reason for c in log.ecu_timeline() if c.state == "SAFE_STOP" and t_from <= c.t < t_to}
    assert reasons <= {"COMMAND_TIMEOUT"}, log.ecu_timeline()
    assert ecu_resumes == len(stops), (ecu_resumes, stops)
    return stops


@pytest.fixture
def bench(tmp_path, bus_spec):
    b = HilBench(tmp_path, bus_spec)
    b.start()
    try:
        yield b
    finally:
        b.stop()  # idempotent: also the clean-up path when a test failed half-way
