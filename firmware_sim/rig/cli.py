"""`lap-rig`: the hardware-in-the-loop bench. Planner, ECU and world as separate processes on one bus.

    lap-rig [--scenario NAME|FILE|DIR|SET] [--can SPEC] [--report-dir DIR] [--realtime|--fast]
            [--model FILE] [--timeout-factor F] [--planner-cpus auto|none|LIST]

Per scenario it starts, each under the supervisor (own process group, log file):
    lap-vcan     the loopback hub, unless --can names a SocketCAN interface;
    lap-vehicle  the planner runtime with the scenario as its map and route (started first: it
                 loads and warms up the model, then waits for inputs without engaging);
    lap-ecu      the vehicle ECU, with the ego at the scenario's start pose and speed;
    lap-sim run  the world: reads EGO_POSE, steps traffic, publishes the object list, logs ground
                 truth, scores the run and exits at the scenario's end (or a collision);
and records the whole bus with its own connection (bus.log, candump format). It then writes
report.html (scores, an animation per run, latency plots, ECU state and limiter summary).

CPUs: as a vehicle computer isolates its planner, the rig gives lap-vehicle's planning thread a
CPU of its own (`--planner-cpus auto`, the highest-numbered CPU where there are two or more) and
starts everything else on the rest: the hub, the ECU, the world, its own recorder and
lap-vehicle's receive and setpoint threads. Sharing a core's time slices and caches with the
world made inference 1.5-2x slower than alone on the 2-core bench (docs/performance.md).

Every exit path, the scenario's end, a child's crash, Ctrl-C or SIGTERM, stops all children
(SIGTERM, then SIGKILL for what is left) and still writes the report, with the crash in it.
Exit code: 0 when every scenario completed, 1 when one did not (crash, timeout), 2 when the rig
cannot start (a missing prerequisite, a bad argument), 130 on Ctrl-C.

`--fast` runs the same processes in lock-step on one simulated clock, as fast as they compute:
`lap-vehicle --lockstep`, `lap-ecu --lockstep` and `lap-sim run --lockstep --ack`, driven by the
rig through their stdin/stdout (clock control only; all data still goes over the bus). Per 20 ms
tick: hub barrier (`< sync N >`), `tick T` to the planner and wait for `done T`, hub barrier,
`step 2` to the ECU and read its state line, wait for the world's `pose K` acknowledgement
(firmware_sim/rig/lockstep.py). A run is reproducible: two runs give the same frames and the
same score. Recording, the watchdog report (its times are simulated, so it adds the wall-clock
inference times), world.json, report.html and the clean-up work as in real time; the timeout is
the same wall-clock limit. On SocketCAN the barriers are skipped (the kernel delivers during
send()); that path is untested here. Real time is the default, and the only mode whose latency
figures are real.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import signal
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from .bench import HUB_RT_PRIORITY, Bench, BenchError
from .host import cpu_steal_s, steal_since
from .lockstep import LockstepMaster

REPO = Path(__file__).resolve().parents[2]
DEFAULT_MODEL = REPO / "model" / "artifacts" / "lap.pt"
DEFAULT_SCENARIO = "smoke"  # the built-in scenario set of the world simulator (10 short scenes)
PLANNER_READY_TIMEOUT_S = 180.0  # model load + warm-up inferences on a busy 2-core machine
WORLD_GRACE_S = 30.0  # [s] beyond the scenario duration x timeout factor before the rig gives up
POLL_S = 0.1


class RigError(RuntimeError):
    """The rig cannot run; the message says what is missing and what to do."""


def prerequisites(model: Path) -> list[str]:
    """What the rig needs that this checkout lacks, each as one line saying what to do."""
    missing = []
    if not model.is_file():
        missing.append(f"the planner artifact {model} does not exist: train and export it "
                       "(model/README.md), or pass --model FILE")
    if importlib.util.find_spec("firmware_sim.world.hil") is None:
        missing.append("the world process `lap-sim run` (firmware_sim/world/hil.py) is not in this checkout")
    return missing


def resolve_scenarios(name: str) -> list[tuple[str, object]]:
    """(id, Scenario) pairs for a file, a directory of files, a named set or TYPE-SEED[-DURATION]."""
    from firmware_sim.world.cli import resolve_scenario
    from firmware_sim.world.sets import list_set, load_item, set_specs
    from firmware_sim.world.scenario import load_scenario

    path = Path(name)
    if path.is_file():
        scn = load_scenario(path)
        return [(scn.id, scn)]
    if path.is_dir():
        return [(s.id, s) for s in (load_scenario(f) for f in list_set(str(path)))]
    try:
        specs = set_specs(name)
    except (KeyError, ValueError):
        specs = None
    if specs is not None:
        from firmware_sim.world.sets import default_cache

        return [(s.id, s) for s in (load_item(item, default_cache()) for item in specs)]
    try:
        scn = resolve_scenario(name)
    except SystemExit as exc:
        raise RigError(str(exc)) from None
    return [(scn.id, scn)]


def start_stack(bench: Bench, scn, scenario_file: Path, run_dir: Path, model: Path, stop: threading.Event | None = None,
                vehicle_spec: str | None = None, world_spec: str | None = None, vehicle_args: tuple[str, ...] = (),
                lockstep: bool = False):
    """Bring up planner, ECU and world on a started bench; returns (lap-vehicle, lap-sim) children.

    Order: lap-vehicle and the world first (model load and warm-up, scenario and map index take
    seconds; the planner waits for inputs without engaging, the world for the first EGO_POSE),
    then lap-ecu at the scenario's start: from then on the ego moves (STANDBY holds the start
    speed) and the world's scenario clock runs.
    `vehicle_spec` / `world_spec` put those processes on another bus segment (a relay between
    them is the caller's); by default everything shares the bench's bus.
    `lockstep`: all three on simulated time with clock-control pipes (`lap-rig --fast`); returns
    (lap-vehicle, lap-sim, lap-ecu) then, lap-ecu being None when interrupted while loading.
    """
    py = sys.executable
    vehicle = bench.start_node("lap-vehicle", [
        py, "-m", "lap_vehicle.cli", "--can", vehicle_spec or bench.spec, "--map", str(scenario_file), "--model",
        str(model), "--report-dir", str(run_dir / "watchdog"), *(("--lockstep",) if lockstep else ()), *vehicle_args],
        control=lockstep)
    # The world loads its scenario and map index meanwhile; its scenario clock starts only with the
    # first EGO_POSE, so it waits (up to --timeout) for the ECU, which comes once the planner is up.
    world = bench.start_node("lap-sim", [
        py, "-m", "firmware_sim.world.cli", "run", "--can", world_spec or bench.spec, "--scenario", str(scenario_file),
        "--json", str(run_dir / "world.json"), "--log", str(run_dir / "ground_truth.npz"),
        "--timeout", f"{PLANNER_READY_TIMEOUT_S + WORLD_GRACE_S:.0f}", *(("--lockstep", "--ack") if lockstep else ())],
        control=lockstep)

    def ready() -> bool:
        return ("lap-vehicle: planner" in vehicle.log_path.read_text(errors="replace")
                and "lap-sim run:" in world.log_path.read_text(errors="replace"))

    bench.wait_for(lambda: ready() or (stop is not None and stop.is_set()), PLANNER_READY_TIMEOUT_S,
                   "lap-vehicle to load its model and lap-sim run to load its scenario", vehicle)
    if stop is not None and stop.is_set():
        return (vehicle, world, None) if lockstep else (vehicle, world)  # interrupted while loading: nothing moves
    e = scn.ego
    curvature = start_curvature(scn)
    if lockstep:
        ecu = bench.start_ecu("--lockstep", x=e.x, y=e.y, heading=e.heading, speed=e.speed,
                              curvature=curvature, control=True)
        return vehicle, world, ecu
    bench.start_ecu(x=e.x, y=e.y, heading=e.heading, speed=e.speed, curvature=curvature)
    return vehicle, world


MAX_START_CURVATURE = 0.2  # [1/m] the ECU's bound on its initial curvature (limits.c)


def start_curvature(scn) -> float:
    """[1/m] the curvature the ego drives at the scenario's start: its logged heading change per
    metre over the steps around `start_step`, 0 without a log or while standing.

    The ECU holds it in STANDBY, as it holds the start speed. Held at 0, the ego left a curve
    straight while the planner engaged (0.3-0.4 s at 9 m/s on curvy_road: 0.07 rad off the lane's
    heading before the first command), and the run began with a lane error no driver would have.
    """
    ex, k = scn.expert, scn.start_step
    if ex is None or k < 1 or k + 1 >= len(ex.valid) or not (ex.valid[k - 1] and ex.valid[k + 1]):
        return 0.0
    travelled = math.hypot(ex.x[k + 1] - ex.x[k], ex.y[k + 1] - ex.y[k]) + \
        math.hypot(ex.x[k] - ex.x[k - 1], ex.y[k] - ex.y[k - 1])
    if travelled < 0.2:  # [m] over 0.2 s: standing or creeping, the heading change is noise
        return 0.0
    turn = math.remainder(float(ex.heading[k + 1] - ex.heading[k - 1]), math.tau)
    return max(-MAX_START_CURVATURE, min(MAX_START_CURVATURE, turn / travelled))


def bench_cpus(spec: str, allowed) -> tuple[frozenset[int], frozenset[int]]:
    """(CPUs for lap-vehicle's planning thread, CPUs for the rest of the bench) from --planner-cpus.

    'auto' isolates one CPU for the planner (the highest-numbered, where there are two or more)
    and runs everything else, hub, ECU, world, recorder and lap-vehicle's other threads, on the
    rest; 'none' pins nothing (both sets empty). Raises RigError naming what is wrong.
    """
    from lap_vehicle.runtime.timing import auto_planner_cpus, parse_cpu_list, split_cpus

    try:
        planner = auto_planner_cpus(allowed) if spec.strip().lower() == "auto" else parse_cpu_list(spec)
        if not planner:
            return frozenset(), frozenset()
        planner, others = split_cpus(planner, allowed)
    except ValueError as exc:
        raise RigError(f"--planner-cpus {spec!r}: {exc}") from None
    if others & planner:
        raise RigError(f"--planner-cpus {spec!r}: leaves no CPU for the rest of the bench "
                       f"(available: {sorted(allowed)}): give fewer CPUs, or 'none'")
    return planner, others


class Rig:
    def __init__(self, args):
        self.args = args
        self.stop_requested = threading.Event()
        self.interrupted_by: str | None = None
        spec = getattr(args, "planner_cpus", "auto")
        self.planner_cpus, self.bench_cpus = bench_cpus(spec, os.sched_getaffinity(0)) \
            if hasattr(os, "sched_getaffinity") else (frozenset(), frozenset())

    def request_stop(self, signum, _frame) -> None:
        self.interrupted_by = signal.Signals(signum).name
        self.stop_requested.set()

    def run_scenario(self, scn, run_dir: Path, vehicle_args: tuple[str, ...] = ()) -> dict:
        """One scenario on a fresh bench; returns the run record (also written to run.json).
        `vehicle_args` go to lap-vehicle as they are (lap-bench loop passes its --config)."""
        from firmware_sim.world.scenario import save_scenario

        a = self.args
        run_dir.mkdir(parents=True, exist_ok=True)
        scenario_file = save_scenario(scn, run_dir / "scenario.json.gz")
        record: dict = {"scenario": scn.id, "type": getattr(scn, "type", "?"), "outcome": "running",
                        "detail": "", "crashes": [], "started_utc": _utc()}
        bench = Bench(run_dir, a.can, hub_rt_priority=getattr(a, "hub_rt_priority", 0))
        t_start = time.monotonic()
        steal_before = cpu_steal_s()
        master = None
        own_cpus = None
        if self.planner_cpus:
            # This thread starts every child and the recorder: they inherit the bench's CPUs, and
            # lap-vehicle moves its planning thread alone onto the planner's.
            vehicle_args = (*vehicle_args, "--planner-cpus", ",".join(map(str, sorted(self.planner_cpus))))
            own_cpus = os.sched_getaffinity(0)
            os.sched_setaffinity(0, self.bench_cpus)
        record["cpus"] = {"planner": sorted(self.planner_cpus), "bench": sorted(self.bench_cpus)} \
            if self.planner_cpus else "not pinned"
        try:
            bench.start()
            record["bus"] = bench.spec
            limit = scn.duration * a.timeout_factor + WORLD_GRACE_S
            if getattr(a, "fast", False):
                record["mode"] = "lock-step"
                vehicle, world, ecu = start_stack(bench, scn, scenario_file, run_dir, a.model, self.stop_requested,
                                                  vehicle_args=vehicle_args, lockstep=True)
                if ecu is None:
                    record["outcome"], record["detail"] = "interrupted", f"stopped by {self.interrupted_by}"
                else:
                    master = LockstepMaster(bench, vehicle, ecu, world, self.stop_requested,
                                            limit_s=limit - (time.monotonic() - t_start))
                    result = master.run()
                    record["outcome"], record["detail"] = result.outcome, result.detail
                    if result.outcome == "interrupted":
                        record["detail"] = f"stopped by {self.interrupted_by}"
                    record["lockstep"] = {"ticks": result.ticks, "simulated_s": result.simulated_s,
                                          "hub_syncs": bench.syncs, "ecu_state": result.ecu_state}
            else:
                _, world = start_stack(bench, scn, scenario_file, run_dir, a.model, self.stop_requested,
                                       vehicle_args=vehicle_args)
            while record["outcome"] == "running":
                if self.stop_requested.is_set():
                    record["outcome"], record["detail"] = "interrupted", f"stopped by {self.interrupted_by}"
                    break
                code = world.process.poll()
                if code is not None:
                    record["outcome"] = "completed" if code == 0 else "world failed"
                    record["detail"] = f"lap-sim run exited with code {code}"
                    world.expected_exit = True
                    break
                crashed = bench.group.crashed()
                if crashed:
                    record["outcome"] = "crash"
                    record["detail"] = ", ".join(f"{c.name} exited with code {c.returncode}" for c in crashed)
                    break
                if time.monotonic() - t_start > limit:
                    record["outcome"], record["detail"] = "timeout", f"no end after {limit:.0f} s"
                    break
                time.sleep(POLL_S)
        except BenchError as exc:
            record["outcome"], record["detail"] = "crash", str(exc).splitlines()[0]
        finally:
            crashed = bench.group.crashed()
            if master is not None:
                master.finish()  # `quit`: planner and ECU exit on their own, with report and counters
            counts = bench.stop(first=("lap-vehicle", "lap-sim", "lap-ecu"))
            record["crashes"] = [{"name": c.name, "returncode": c.returncode, "log_tail": c.log_tail} for c in crashed
                                 if c.name != "lap-sim" or c.returncode != 0]
            record["sender_counts"] = {"hub_frames_in": counts.hub_frames_in, "hub_dropped": counts.hub_dropped,
                                       "ecu": counts.ecu}
            record["wall_s"] = round(time.monotonic() - t_start, 2)
            record["steal_ms"] = {cpu: round(t * 1e3, 1) for cpu, t in steal_since(steal_before).items()}  # {}: none read
            (run_dir / "run.json").write_text(json.dumps(record, indent=2))
            if own_cpus is not None:
                os.sched_setaffinity(0, own_cpus)
        return record


def _utc() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lap-rig", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME|FILE|DIR|SET",
                   help=f"a scenario file, a directory of them, a named set (smoke, ci50, val[N], test[N]) or "
                        f"TYPE-SEED[-DURATION] (default: the built-in set {DEFAULT_SCENARIO!r})")
    p.add_argument("--can", default=None, metavar="SPEC",
                   help="a SocketCAN interface (vcan0) or any bus spec; default: a loopback hub on a free port")
    p.add_argument("--report-dir", default=None, metavar="DIR",
                   help="where the run goes (default reports/lap-rig/<UTC time>)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--realtime", action="store_true", help="run on wall time (the default)")
    mode.add_argument("--fast", action="store_true", help="lock-step, faster than real time (see above)")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="planner artifact (default: the shipped one)")
    p.add_argument("--timeout-factor", type=float, default=3.0,
                   help="give a scenario this many times its duration (plus 30 s) before calling it a timeout")
    p.add_argument("--hub-rt-priority", type=int, default=HUB_RT_PRIORITY, metavar="N",
                   help=f"run the loopback hub under SCHED_FIFO N, 0 = normal scheduling (default {HUB_RT_PRIORITY}; "
                        "ignored with --can)")
    p.add_argument("--planner-cpus", default="auto", metavar="auto|none|LIST",
                   help="CPUs for lap-vehicle's planning thread alone; the hub, ECU, world, recorder and "
                        "lap-vehicle's other threads run on the rest. 'auto' (default): the highest-numbered "
                        "CPU where there are two or more; 'none': no pinning; or a list such as 3 or 2-3")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    missing = prerequisites(args.model)
    if missing:
        print("lap-rig: cannot start the rig:\n" + "\n".join(f"  - {m}" for m in missing), file=sys.stderr)
        return 2
    try:
        scenarios = resolve_scenarios(args.scenario)
    except (RigError, OSError, ValueError) as exc:
        print(f"lap-rig: {exc}", file=sys.stderr)
        return 2
    try:
        rig = Rig(args)
    except RigError as exc:
        print(f"lap-rig: {exc}", file=sys.stderr)
        return 2
    report_dir = Path(args.report_dir or REPO / "reports" / "lap-rig" / datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ"))
    report_dir.mkdir(parents=True, exist_ok=True)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, rig.request_stop)
    records, run_dirs = [], []
    for i, (sid, scn) in enumerate(scenarios):
        if rig.stop_requested.is_set():
            break
        print(f"lap-rig: [{i + 1}/{len(scenarios)}] {sid}", flush=True)
        run_dir = report_dir / sid
        record = rig.run_scenario(scn, run_dir)
        records.append(record)
        run_dirs.append(run_dir)
        steal = f", host steal {max(record['steal_ms'].values()) / 1e3:.2f} s" if record["steal_ms"] else ""
        print(f"lap-rig:   {record['outcome']} ({record['detail']}) in {record['wall_s']:.1f} s{steal}", flush=True)
        for crash in record["crashes"]:
            print(f"lap-rig:   {crash['name']} exited with code {crash['returncode']}; last lines:\n{crash['log_tail']}",
                  file=sys.stderr, flush=True)
    from .report import write_report

    header = {"command": "lap-rig " + " ".join(argv if argv is not None else sys.argv[1:]), "finished": _utc(),
              "bus": args.can or "loopback hub (lap-vcan)", "model": str(args.model),
              "mode": "lock-step (--fast: simulated time, reproducible)" if args.fast else "real time",
              "scenarios": len(records),
              "cpus": (f"lap-vehicle's planning thread on CPU(s) {','.join(map(str, sorted(rig.planner_cpus)))}, "
                       f"everything else on {','.join(map(str, sorted(rig.bench_cpus)))}") if rig.planner_cpus
              else "not pinned"}
    path = write_report(report_dir, run_dirs, header)
    print(f"lap-rig: report in {path}", flush=True)
    if rig.stop_requested.is_set():
        return 130
    return 0 if records and all(r["outcome"] == "completed" for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
