"""HIL: `lap-rig --fast`, the whole rig in lock-step on one simulated clock. It completes, two
runs are identical frame for frame, the bus log decodes and accounts for every frame, and no
process is left behind, also when a child dies mid-run. No timing is asserted."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_sim.rig import cli as rig_cli
from firmware_sim.rig.buslog import BusLog
from lap_vehicle.bus import E2EStatus

from test_rig import MODEL, _assert_none_left, _ecu_pids, _log_says, _watch

pytestmark = pytest.mark.hil

SCENARIO = "follow_lead-4000000-3"  # 3 s of scenario: 150 lock-step ticks
RUN = SCENARIO.rsplit("-", 1)[0]
SCORES = ("score", "collision", "drivable", "direction", "making_progress", "progress", "ttc", "speed", "comfort")


def _rig(out: Path, scenario: str = SCENARIO) -> subprocess.Popen:
    missing = rig_cli.prerequisites(MODEL)
    if missing:
        pytest.skip("lap-rig prerequisites missing: " + "; ".join(missing))
    return subprocess.Popen([sys.executable, "-m", "firmware_sim.rig.cli", "--fast", "--scenario", scenario,
                             "--model", str(MODEL), "--report-dir", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _run_fast(out: Path, seen: set[int]) -> dict:
    proc = _rig(out)
    _watch(proc, seen)
    text = proc.stdout.read()
    assert proc.returncode == 0, text
    assert "report in" in text and (out / "report.html").exists()
    run_dir = out / RUN
    run = json.loads((run_dir / "run.json").read_text())
    world = json.loads((run_dir / "world.json").read_text())
    watchdog = json.loads((run_dir / "watchdog" / "report.json").read_text())
    log = BusLog.load(run_dir / "bus.log")
    analysis = json.loads((run_dir / "analysis.json").read_text())
    return {"run": run, "world": world, "watchdog": watchdog, "log": log, "analysis": analysis}


def test_fast_rig_is_deterministic_complete_and_leaves_nothing(tmp_path):
    seen: set[int] = set()
    a = _run_fast(tmp_path / "a", seen)
    b = _run_fast(tmp_path / "b", seen)
    assert seen, "the rig started no processes?"
    _assert_none_left(seen)
    for r in (a, b):
        run, world, watchdog, log = r["run"], r["world"], r["watchdog"], r["log"]
        assert run["outcome"] == "completed" and run["mode"] == "lock-step" and not run["crashes"]
        assert world["status"] == "completed" and world["steps"] == world["steps_planned"]
        assert run["lockstep"]["ticks"] == (world["steps"] - 1) * 5 + 1  # a world step every 5th pose, from pose 0
        # the watchdog says it ran on simulated time, and what the work cost on the wall clock
        assert watchdog["mode"] == "lock-step" and watchdog["cycles"] > 0 and watchdog["ended_by"] == "quit"
        assert watchdog["wall_inference"]["max_ms"] > 0
        # the report reads a lock-step log on simulated time: one 10 Hz comfort sample per world
        # step (on the hub's relay times it had as many as the wall-clock seconds gave, and
        # following a lead failed the check on "accelerations" of compressed time)
        comfort = r["analysis"]["comfort_from_bus"]
        assert abs(comfort["samples_10hz"] - world["steps"]) <= 2 and comfort["ok"], comfort
        # the bus log decodes, every frame is E2E-clean, and it holds every frame sent through the hub
        assert len(log) == run["sender_counts"]["hub_frames_in"] and run["sender_counts"]["hub_dropped"] == 0
        assert all(f.status in (E2EStatus.OK,) for f in log.frames), log.e2e_summary()
        counts = log.counts_by_name()
        assert counts["EGO_POSE"] == run["lockstep"]["ticks"]  # one pose per tick, as the world acknowledged
        assert counts["PLANNER_COMMAND"] == run["lockstep"]["ticks"] + 1  # + the one that withdraws the request at exit
        assert run["sender_counts"]["ecu"]["tx"] == sum(counts[n] for n in ("VEHICLE_STATE", "VEHICLE_DYNAMICS",
                                                                            "EGO_POSE", "ECU_STATUS", "ECU_DIAG"))
    # deterministic: same scores, same frame counts per ID, same payloads per ID in the same order
    assert {k: a["world"][k] for k in SCORES} == {k: b["world"][k] for k in SCORES}
    assert a["log"].counts_by_id() == b["log"].counts_by_id()
    for can_id in a["log"].counts_by_id():
        assert [f.data for f in a["log"].frames if f.can_id == can_id] == \
               [f.data for f in b["log"].frames if f.can_id == can_id], hex(can_id)
    assert a["log"].last("EGO_POSE") == b["log"].last("EGO_POSE")
    assert a["watchdog"]["outcomes"] == b["watchdog"]["outcomes"]


def test_fast_rig_reports_a_child_crash_and_leaves_nothing(tmp_path):
    proc = _rig(tmp_path, "follow_lead-4000000-8")
    run_dir = tmp_path / RUN
    seen: set[int] = set()
    _watch(proc, seen, until=lambda: _log_says(run_dir, "lap-sim", "pose 20 "))
    ecu = _ecu_pids(proc)
    assert ecu, "no lap-ecu process found"
    os.kill(ecu[0], signal.SIGKILL)
    _watch(proc, seen, timeout_s=120)
    out = proc.stdout.read()
    assert proc.returncode == 1, out
    run = json.loads((run_dir / "run.json").read_text())
    assert run["outcome"] == "crash" and any(c["name"] == "lap-ecu" and c["returncode"] == -9 for c in run["crashes"])
    # the planner was told to quit and still wrote its report; the world its partial result
    assert json.loads((run_dir / "watchdog" / "report.json").read_text())["mode"] == "lock-step"
    assert json.loads((run_dir / "world.json").read_text())["interrupted"]
    _assert_none_left(seen)
