"""The rig's process supervisor leaves nothing behind, whatever happens."""
import os
import signal
import sys
import time

from firmware_sim.rig.supervisor import ProcessGroup


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it is gone once reaped, which wait() does.
    with open(f"/proc/{pid}/stat") as handle:
        return handle.read().split()[2] != "Z"


SPAWNS_GRANDCHILD = ("import subprocess, sys, time; "
                     "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
                     "print(p.pid, flush=True); time.sleep(60)")
IGNORES_SIGTERM = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)"


def test_stop_all_cleans_children_grandchildren_and_stubborn_ones(tmp_path):
    group = ProcessGroup(tmp_path)
    parent = group.start("parent", [sys.executable, "-c", SPAWNS_GRANDCHILD])
    stubborn = group.start("stubborn", [sys.executable, "-c", IGNORES_SIGTERM])
    deadline = time.monotonic() + 10
    while not (tmp_path / "parent.log").read_text().strip() and time.monotonic() < deadline:
        time.sleep(0.05)
    grandchild = int((tmp_path / "parent.log").read_text().split()[0])
    group.stop_all(timeout=1.0)
    for pid in (parent.process.pid, stubborn.process.pid, grandchild):
        deadline = time.monotonic() + 5
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(pid), pid
    assert not group.crashed()


def test_a_crash_is_reported_with_its_log(tmp_path):
    with ProcessGroup(tmp_path) as group:
        group.start("fine", [sys.executable, "-c", "import time; time.sleep(30)"])
        group.start("crasher", [sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"])
        deadline = time.monotonic() + 10
        while not group.crashed() and time.monotonic() < deadline:
            time.sleep(0.05)
        crashed = group.crashed()
        assert [c.name for c in crashed] == ["crasher"]
        assert crashed[0].returncode == 3 and "boom" in crashed[0].log_tail


def test_an_injected_kill_is_not_a_crash(tmp_path):
    with ProcessGroup(tmp_path) as group:
        child = group.start("victim", [sys.executable, "-c", "import time; time.sleep(30)"])
        group.kill("victim", signal.SIGKILL)
        child.process.wait(5)
        assert child.process.returncode == -signal.SIGKILL
        assert not group.crashed()
