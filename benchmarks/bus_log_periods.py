"""Period error |dt - cycle time| per periodic message of the DBC, over the bus logs of a run directory.

    python benchmarks/bus_log_periods.py REPORT_DIR    # e.g. the --report-dir of lap-bench loop

Our PLANNER_COMMAND stream (a Python thread under SCHED_FIFO, sharing the GIL with the planning
thread) next to the C ECU's own periodic frames (VEHICLE_STATE, VEHICLE_DYNAMICS, ECU_STATUS) on
the same bus, stamped by the same hub: if the ECU's frames wobble as much, the wobble is the host's
and not the GIL's. Gaps over 1.5 periods (start, stop) are left out. Messages sent in bursts of
their own period (object lists, signal states) show their burst spacing, not a period error.
"""
import glob, sys
import numpy as np, can
from lap_vehicle.bus import message_specs
specs = message_specs()
names = {specs[n].frame_id: n for n in specs}
errs = {}
logs = sorted(glob.glob(sys.argv[1] + "/*/bus.log"))
if not logs:
    raise SystemExit(f"{sys.argv[1]}: no */bus.log below it; give a lap-bench loop or lap-rig report directory")
for log in logs:
    t = {}
    for m in can.LogReader(log):
        t.setdefault(m.arbitration_id, []).append(m.timestamp)
    for fid, ts in t.items():
        n = names.get(fid)
        if n is None or not specs[n].cycle_time_s: continue
        dt = np.diff(ts); p = specs[n].cycle_time_s
        e = np.abs(dt - p); e = e[dt < 1.5 * p]  # skip gaps (start/stop)
        errs.setdefault(n, []).extend(e.tolist())
for n, e in sorted(errs.items()):
    e = np.array(e) * 1e3
    print(f"{n:22s} period {specs[n].cycle_time_s*1e3:5.0f} ms n {len(e):6d} p50 {np.percentile(e,50):.3f} p99 {np.percentile(e,99):.3f} max {e.max():.2f}")
