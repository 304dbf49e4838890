"""Pinning the planning thread to CPUs of its own: the set arithmetic, the per-thread mask, and
the clear errors for a CPU list that cannot be honoured."""
import os
import subprocess
import sys
import threading

import pytest

from lap_vehicle.config import ConfigError, load_config
from lap_vehicle.runtime.timing import apply_cpu_affinity, auto_planner_cpus, parse_cpu_list, split_cpus


def test_the_planner_gets_its_cpus_and_everything_else_the_rest():
    assert split_cpus({3}, {0, 1, 2, 3}) == ({3}, {0, 1, 2})
    assert split_cpus({2, 3}, {0, 1, 2, 3}) == ({2, 3}, {0, 1})
    # a bench that started us on its own CPUs already: the planner's CPU is possible, not current
    assert split_cpus({1}, {0}, possible=range(2)) == ({1}, {0})
    # one CPU: nothing to isolate, the rest is everything
    assert split_cpus({0}, {0}) == ({0}, {0})


def test_a_cpu_outside_the_machine_or_none_at_all_is_refused_by_name():
    with pytest.raises(ValueError, match=r"CPU\(s\) \[7\] are not available .*available: \[0, 1\]"):
        split_cpus({7}, {0, 1})
    with pytest.raises(ValueError, match="no CPU given"):
        split_cpus(set(), {0, 1})


def test_cpu_lists_parse_like_taskset_and_name_the_bad_part():
    assert parse_cpu_list("3") == {3}
    assert parse_cpu_list("0,2-3") == {0, 2, 3}
    assert parse_cpu_list("none") == parse_cpu_list("") == frozenset()
    for bad in ("x", "3-1", "-1", "1,,2"):
        with pytest.raises(ValueError, match="expected"):
            parse_cpu_list(bad)


def test_auto_isolates_the_highest_cpu_and_nothing_on_one_cpu():
    assert auto_planner_cpus({0, 1}) == {1}
    assert auto_planner_cpus({0, 1, 2, 3}) == {3}
    assert auto_planner_cpus({0}) == frozenset()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux only")
def test_affinity_is_the_calling_threads_own():
    """pid 0 is this thread only: a thread pinning itself leaves the caller's mask as it was."""
    before = os.sched_getaffinity(0)
    target = min(before)
    seen = {}

    def pin():
        seen["status"] = apply_cpu_affinity({target})
        seen["mask"] = os.sched_getaffinity(0)

    worker = threading.Thread(target=pin)
    worker.start()
    worker.join()
    assert seen["status"] == f"CPUs {target}" and seen["mask"] == {target}
    assert os.sched_getaffinity(0) == before
    assert apply_cpu_affinity({10_000}).startswith("not granted (")  # no such CPU: said, not raised
    assert os.sched_getaffinity(0) == before


def test_config_planner_cpus_must_be_cpu_numbers(tmp_path):
    assert load_config()["runtime"]["planner_cpus"] == []  # the runtime pins nothing unless asked
    path = tmp_path / "c.toml"
    path.write_text("[runtime]\nplanner_cpus = [1]\n")
    assert load_config(path)["runtime"]["planner_cpus"] == [1]
    for bad in ("[-1]", "['1']", "[true]", "1"):
        path.write_text(f"[runtime]\nplanner_cpus = {bad}\n")
        with pytest.raises(ConfigError, match=r"\[runtime\] planner_cpus: expected"):
            load_config(path)


def test_lap_vehicle_refuses_a_cpu_it_does_not_have(tmp_path):
    result = subprocess.run([sys.executable, "-m", "lap_vehicle.cli", "--can", "virtual:x", "--planner-cpus",
                             str((os.cpu_count() or 1) + 3), "--report-dir", str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "planner_cpus" in result.stderr and "not available" in result.stderr
    assert "Traceback" not in result.stderr
    bad = subprocess.run([sys.executable, "-m", "lap_vehicle.cli", "--can", "virtual:x", "--planner-cpus", "x"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "expected a CPU number" in bad.stderr


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux only")
def test_the_planning_thread_runs_real_time_only_on_cpus_of_its_own():
    """[runtime] planner_rt_priority puts the planning thread under SCHED_FIFO where it has CPUs
    that the process keeps its other threads off, and nowhere else: unpinned, a real-time planner
    would hold off whatever shares its CPUs for its whole computation. Run on a worker thread, so
    the test's own thread keeps its mask and policy."""
    from lap_vehicle.cli import ThreadPlacement

    allowed = os.sched_getaffinity(0)
    seen = {}

    def place(name, cpus, priority):
        placement = ThreadPlacement(cpus)
        placement.place_planning_thread(priority)
        seen[name] = (placement.report()["planning_thread_priority"], os.sched_getscheduler(0))

    cases = [("unpinned", frozenset(), 5), ("off", frozenset({max(allowed)}), 0)]
    if len(allowed) >= 2:
        cases.append(("pinned", frozenset({max(allowed)}), 5))
    for case in cases:
        worker = threading.Thread(target=place, args=case)
        worker.start()
        worker.join()
    assert seen["unpinned"] == ("normal (planner_rt_priority needs the planning thread on CPUs of its own: "
                                "--planner-cpus)", os.SCHED_OTHER)
    assert seen["off"] == ("normal priority", os.SCHED_OTHER)
    if "pinned" in seen:
        status, policy = seen["pinned"]
        assert (status, policy) == ("SCHED_FIFO 5", os.SCHED_FIFO) or status.startswith("not granted")
    assert os.sched_getscheduler(0) == os.SCHED_OTHER and os.sched_getaffinity(0) == allowed


def test_config_planner_rt_priority_is_a_sched_fifo_priority(tmp_path):
    assert load_config()["runtime"]["planner_rt_priority"] == 5
    path = tmp_path / "c.toml"
    path.write_text("[runtime]\nplanner_rt_priority = 100\n")
    with pytest.raises(ConfigError, match=r"\[runtime\] planner_rt_priority: must be 0 .* 1..99, got 100"):
        load_config(path)
