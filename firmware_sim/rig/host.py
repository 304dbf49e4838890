"""The host under the rig: steal time, the one measure of the hypervisor's share this VM gives.

Every run record of `lap-rig` (run.json, `steal_ms`) and of `lap-bench loop` carries the steal
per CPU over the run, so a real-time figure can be read against what the host took. It is not
the whole story: a host can also run our CPU slower without stealing it (the latency watchdog's
`work_slowed`).
"""
from __future__ import annotations

import os
from pathlib import Path

# [s] of steal on one CPU within a run above which that run's timing is the host's, not the code's
# (the real-time HIL tests void their timing checks past it; lap-bench loop's low_steal subset).
# In the 60 ms bench runs of 2026-12-19, runs under 0.3 s of steal had 1 miss in 1,599 cycles, and
# every run with 4 or more misses had at least 0.9 s.
HOST_STEAL_VOIDS_TIMING_S = 0.3
# [GFLOP/s] one thread's fp32 matmul peak (lap_bench.latency.matmul_peak_gflops) under which the
# host is not the bench the real-time budgets were set on, however little it steals: half this
# machine kind's 98.3 (the README's `lap-bench latency` run). On 2026-12-24 the same VM measured
# 33.1, LAP's inference took 44 ms at the median in `lap-bench latency` (17 ms on 2026-12-17) and
# 56 ms of CPU time in the rig's flood test, whose 80 ms budget then cannot hold.
SLOW_HOST_PEAK_GFLOPS = 50.0

def cpu_steal_s(stat_text: str | None = None) -> dict[str, float]:
    """{cpu name: seconds} of steal time since boot (/proc/stat): time a virtual CPU was ready
    but the hypervisor ran something else. A planning thread on a CPU of its own still loses
    that time, and nothing inside the guest predicts it. {} where /proc/stat has no such column."""
    if stat_text is None:
        try:
            stat_text = Path("/proc/stat").read_text()
        except OSError:
            return {}
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    out = {}
    for line in stat_text.splitlines():
        fields = line.split()
        if fields and fields[0].startswith("cpu") and fields[0] != "cpu" and len(fields) > 8:
            out[fields[0]] = int(fields[8]) / hz  # user nice system idle iowait irq softirq steal
    return out


def steal_since(before: dict[str, float]) -> dict[str, float]:
    """{cpu name: seconds} of steal time since `before` (a cpu_steal_s() reading)."""
    now = cpu_steal_s()
    return {cpu: now[cpu] - t for cpu, t in before.items() if cpu in now}
