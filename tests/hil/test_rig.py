"""HIL: `lap-rig` itself. Its report from a real bus run, its refusal to start without its parts,
and, once the planner artifact and the world process exist, a full run that leaves nothing behind.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_sim.rig import cli as rig_cli
from firmware_sim.rig.report import write_report
from firmware_sim.world.cli import resolve_scenario
from firmware_sim.world.scenario import save_scenario

from conftest import HilBench

pytestmark = pytest.mark.hil

SCENARIO = "start_from_stop-4000002-8"  # the ego starts at rest, so a straight drive stays plausible


def test_report_from_a_real_bus_run(tmp_path):
    """ECU + planner-side driver on the hub, ECU placed at a scenario's start: the report shows
    the ECU timeline, limiter counts, motion plot, animation and links, all decoded from bus.log."""
    scn = resolve_scenario(SCENARIO)
    run_dir = tmp_path / scn.id
    run_dir.mkdir()
    save_scenario(scn, run_dir / "scenario.json.gz")
    bench = HilBench(run_dir)
    bench.start()
    try:
        e = scn.ego
        bench.start_ecu(x=e.x, y=e.y, heading=e.heading, speed=e.speed)
        bench.node("planner", "--accel", "1.0")
        bench.wait_for(lambda: bench.ecu_state() == 2, 30, "the ECU to engage")
        time.sleep(2.0)
        bench.group.stop("planner")  # a clean stop of the planner side: the ECU times out and stops
        bench.wait_for(lambda: bench.ecu_state() == 1, 15, "STANDBY after the safe stop")
        bench.finish()
    finally:
        bench.stop()
    (run_dir / "run.json").write_text(json.dumps({"outcome": "completed", "detail": "test drive", "crashes": []}))
    path = write_report(tmp_path, [run_dir], {"command": "test"})
    page = path.read_text()
    assert "ENGAGED" in page and "ENGAGE_REQUESTED" in page and "COMMAND_TIMEOUT" in page and "STOPPED" in page
    assert (run_dir / "motion.png").stat().st_size > 1000
    assert (run_dir / "run.gif").stat().st_size > 1000
    assert f"{scn.id}/run.gif" in page and f"{scn.id}/bus.log" in page and f"{scn.id}/logs/lap-ecu.log" in page
    analysis = json.loads((run_dir / "analysis.json").read_text())
    assert analysis["motion"]["max_speed_mps"] > 1.5  # ~1 m/s^2 for 2 s
    states = [c["state"] for c in analysis["bus"]["ecu_timeline"]]
    # Real time: on a host that slows the CPU a command gap can time out and resume in between
    # (ENGAGED, SAFE_STOP again); that path is the lock-step tests' subject, the report's is this.
    assert states[:2] == ["STANDBY", "ENGAGED"] and states[-2:] == ["SAFE_STOP", "STANDBY"], states
    rig = json.loads((tmp_path / "rig.json").read_text())
    assert rig["cls"] is None  # no world ran, so nothing was scored, and the report says so
    assert "no scored scenarios" in page


def test_lap_rig_names_what_is_missing_and_starts_nothing(tmp_path):
    missing = rig_cli.prerequisites(tmp_path / "no-such-model.pt")
    assert any("no-such-model.pt" in m for m in missing)
    proc = subprocess.run([sys.executable, "-m", "firmware_sim.rig.cli", "--model", str(tmp_path / "nope.pt"),
                           "--report-dir", str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "nope.pt does not exist" in proc.stderr
    assert not (tmp_path / "out").exists()  # refused before anything was started or written


def test_lap_rig_fast_mode_checks_its_prerequisites_too(tmp_path):
    # --fast runs (tests/hil/test_rig_lockstep.py); without its parts it refuses like real time
    proc = subprocess.run([sys.executable, "-m", "firmware_sim.rig.cli", "--fast", "--model", str(tmp_path / "nope.pt"),
                           "--report-dir", str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "nope.pt does not exist" in proc.stderr
    assert not (tmp_path / "out").exists()


def _children_of(pid: int) -> list[int]:
    """All live descendants of pid, from /proc (the rig starts each child in its own session)."""
    parents: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as handle:
                    fields = handle.read().rsplit(")", 1)[1].split()
                if fields[0] != "Z":
                    parents.setdefault(int(fields[1]), []).append(int(entry))
            except OSError:
                continue
    out, todo = [], [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


MODEL = Path(os.environ.get("LAP_HIL_MODEL", rig_cli.DEFAULT_MODEL))  # LAP_HIL_MODEL: another artifact
RIG_SCENARIO = "follow_lead-4000000-8"


def _start_rig(tmp_path: Path) -> subprocess.Popen:
    missing = rig_cli.prerequisites(MODEL)
    if missing:
        pytest.skip("lap-rig prerequisites missing: " + "; ".join(missing))
    return subprocess.Popen([sys.executable, "-m", "firmware_sim.rig.cli", "--scenario", RIG_SCENARIO, "--model",
                             str(MODEL), "--report-dir", str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _watch(proc: subprocess.Popen, seen: set[int], until=lambda: False, timeout_s: float = 300.0,
           masks: dict | None = None) -> None:
    """Collect the rig's descendants until it exits; with `masks`, also every thread's CPU mask
    seen: {(pid, command, main thread?): set of masks}."""
    end = time.monotonic() + timeout_s
    while proc.poll() is None and not until() and time.monotonic() < end:
        children = _children_of(proc.pid)
        seen.update(children)
        if masks is not None:
            for pid in children:
                _sample_masks(pid, masks)
        time.sleep(0.2)


def _sample_masks(pid: int, masks: dict) -> None:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as handle:
            command = handle.read().replace(b"\0", b" ").decode(errors="replace")
        if not command:
            return  # exiting (its memory, the command line with it, is gone): nothing runs any more
        for tid in os.listdir(f"/proc/{pid}/task"):
            mask = frozenset(os.sched_getaffinity(int(tid)))
            masks.setdefault((pid, command, int(tid) == pid), set()).add(mask)
    except OSError:
        pass  # it exited meanwhile


def _assert_none_left(seen: set[int]) -> None:
    time.sleep(0.5)
    alive = [pid for pid in seen if os.path.exists(f"/proc/{pid}")]
    assert not alive, f"left behind: {alive}"


def _log_says(run_dir: Path, name: str, text: str) -> bool:
    log = run_dir / "logs" / f"{name}.log"
    return log.exists() and text in log.read_text(errors="replace")


def test_lap_rig_one_scenario_end_to_end_leaves_no_process(tmp_path):
    """...and, with two or more CPUs, runs lap-vehicle's planning thread on a CPU of its own: no
    other thread of the bench, lap-vehicle's own receive and setpoint threads included, is ever
    allowed on it (`--planner-cpus auto`, the default)."""
    proc = _start_rig(tmp_path)
    seen: set[int] = set()
    masks: dict = {}
    _watch(proc, seen, masks=masks)
    out = proc.stdout.read()
    assert proc.returncode == 0, out
    assert "report in" in out and (tmp_path / "report.html").exists()
    run_dir = tmp_path / RIG_SCENARIO.rsplit("-", 1)[0]
    run = json.loads((run_dir / "run.json").read_text())
    assert run["outcome"] == "completed" and run["sender_counts"]["hub_dropped"] == 0
    # the host's steal over the run, per CPU, beside the outcome (firmware_sim.rig.host)
    assert set(run["steal_ms"]) >= {"cpu0"} and min(run["steal_ms"].values()) >= 0.0
    assert ", host steal " in out
    assert "Host steal over the run" in (tmp_path / "report.html").read_text()
    assert seen, "the rig started no processes?"
    _assert_none_left(seen)
    # the bus is read in batches by the receive thread, real-time (or the report says why not)
    receive = json.loads((run_dir / "watchdog" / "report.json").read_text())["bus_receive"]
    assert receive["receiver"] == "batch" and receive["batches"] > 0 and receive["error"] is None, receive
    assert receive["priority"] == "SCHED_FIFO 8" or receive["priority"].startswith("not granted"), receive

    allowed = os.sched_getaffinity(0)
    if len(allowed) < 2:
        assert run["cpus"] == "not pinned"
        return
    planner = {max(allowed)}
    assert run["cpus"] == {"planner": sorted(planner), "bench": sorted(allowed - planner)}
    placement = json.loads((run_dir / "watchdog" / "report.json").read_text())["cpu_affinity"]
    priority = placement.pop("planning_thread_priority")
    assert placement == {"planning_thread": f"CPUs {max(allowed)}",
                         "other_threads": "CPUs " + ",".join(map(str, sorted(allowed - planner)))}
    # alone on its CPU, the planning thread runs real-time (without CAP_SYS_NICE the report says so)
    assert priority == "SCHED_FIFO 5" or priority.startswith("not granted"), priority
    vehicle_main = [m for (pid, cmd, main), m in masks.items() if "lap_vehicle.cli" in cmd and main]
    assert vehicle_main and frozenset(planner) in vehicle_main[0], masks  # it moved there
    for (pid, cmd, main), seen_masks in masks.items():
        if "lap_vehicle.cli" in cmd and main:
            continue
        assert all(not (mask & planner) for mask in seen_masks), (cmd, main, seen_masks)


def test_lap_rig_ctrl_c_stops_everything_and_still_reports(tmp_path):
    proc = _start_rig(tmp_path)
    run_dir = tmp_path / RIG_SCENARIO.rsplit("-", 1)[0]
    seen: set[int] = set()
    _watch(proc, seen, until=lambda: _log_says(run_dir, "lap-sim", "lap-sim run:"))
    proc.send_signal(signal.SIGINT)
    _watch(proc, seen, timeout_s=60)
    out = proc.stdout.read()
    assert proc.returncode == 130, out
    assert "interrupted" in out and (tmp_path / "report.html").exists()
    world = json.loads((run_dir / "world.json").read_text())  # lap-sim run wrote its partial result
    assert world["interrupted"] and world["status"] == "interrupted"
    assert "partial" in (tmp_path / "report.html").read_text() or world.get("score") is None
    _assert_none_left(seen)


def _ecu_pids(proc) -> list[int]:
    """The lap-ecu processes under a running lap-rig."""
    out = []
    for pid in _children_of(proc.pid):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as handle:
                if b"lap-ecu" in handle.read():
                    out.append(pid)
        except OSError:
            pass  # exited between the listing and the read
    return out


def test_lap_rig_reports_a_child_crash(tmp_path):
    proc = _start_rig(tmp_path)
    run_dir = tmp_path / RIG_SCENARIO.rsplit("-", 1)[0]
    seen: set[int] = set()

    def ecu_pids() -> list[int]:
        return _ecu_pids(proc)

    # The rig starts the world before the ECU: wait for both, not just the world's banner.
    _watch(proc, seen, until=lambda: _log_says(run_dir, "lap-sim", "lap-sim run:") and bool(ecu_pids()))
    # The ECU dies under the rig (SIGKILL from outside, as a segfault would end it).
    ecu = ecu_pids()
    assert ecu, "no lap-ecu process found"
    os.kill(ecu[0], signal.SIGKILL)
    _watch(proc, seen, timeout_s=60)
    out = proc.stdout.read()
    assert proc.returncode == 1, out
    run = json.loads((run_dir / "run.json").read_text())
    assert run["outcome"] == "crash" and any(c["name"] == "lap-ecu" and c["returncode"] == -9 for c in run["crashes"])
    assert "lap-ecu exited with code -9" in (tmp_path / "report.html").read_text()
    _assert_none_left(seen)
