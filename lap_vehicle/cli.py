"""`lap-vehicle`: the on-vehicle runtime, and `lap-vehicle replay` against a recorded bus log.

    lap-vehicle --can SPEC [--model FILE] [--map FILE] [--route IDS] [--config FILE]
                [--report-dir DIR] [--duration S] [--log-bus FILE] [--lockstep]
    lap-vehicle replay LOG --map FILE [--model FILE] [--config FILE] [--out DIR]

`main()` only wires things up; `PlanningLoop.step()` is one cycle (see planner_loop.py).
`--lockstep` runs on simulated time given by a master on stdin (`tick T_US` -> `done T_US`,
`quit`), without the Notifier and setpoint threads: see runtime/lockstep.py.
"""
from __future__ import annotations

import argparse
import csv
import gc
import os
import signal
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np

from .bus import BusError, acceptance_filters, open_bus
from .bus.recorder import BusRecorder
from .config import ConfigError, load_config
from .features import build_features
from .features.snapshot import EgoState, SceneSnapshot
from .mapfile import MapFileError, load_map
from .runtime.inputs import BatchReceiver, InputCache, ReceiverUnavailable
from .runtime.lockstep import LockstepDriver, WallTimer
from .runtime.planner_loop import LoopConfig, MapContext, PlanningLoop
from .runtime.setpoints import SetpointStream
from .runtime.smoothing import SmootherLimits, TrajectorySmoother
from .runtime.timing import (CONTROL_PERIOD_S, NO_THREAD_TIMES, PLANNING_PERIOD_S, DeadlineScheduler, FakeClock, GcMonitor,
                             HostStealReader, MonotonicClock, ThreadTimesReader, apply_cpu_affinity,
                             apply_realtime_priority, parse_cpu_list, split_cpus, thread_cpu_report)
from .runtime.tracking import MultiObjectTracker, TrackerConfig
from .runtime.watchdog import LatencyWatchdog

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = REPO / "model" / "artifacts" / "lap.pt"


class StartupError(RuntimeError):
    pass


class ThreadPlacement:
    """Which CPUs the runtime's threads run on (`--planner-cpus`, `[runtime] planner_cpus`).

    The planning thread (tracking, features, inference, selection, smoothing) gets its CPUs
    alone; the other threads (bus receive, the setpoint stream) get the rest. The other threads
    are placed first, on the main thread before it starts any, so they inherit the mask; the main
    thread moves to the planner's CPUs just before the loop. On the 2-core bench, inference ran
    1.5-2x slower than alone while the rig's processes shared its core's caches and time slices
    (docs/performance.md, "the planner on its own core").
    """

    def __init__(self, planner_cpus: frozenset[int]):
        self.planner: frozenset[int] = frozenset()
        self.others: frozenset[int] = frozenset()
        self.planning_thread = self.other_threads = "any CPU (no pinning)"
        self.planning_priority = "normal"
        if planner_cpus:
            try:
                self.planner, self.others = split_cpus(planner_cpus, os.sched_getaffinity(0),
                                                       range(os.cpu_count() or 1))
            except AttributeError:
                raise StartupError("planner_cpus: CPU pinning needs Linux (os.sched_setaffinity)") from None
            except ValueError as exc:
                raise StartupError(f"--planner-cpus / [runtime] planner_cpus: {exc}") from None

    def place_other_threads(self) -> None:
        if self.planner:
            self.other_threads = apply_cpu_affinity(self.others)
            if self.others & self.planner:
                self.other_threads += " (shared: no CPU left to isolate the planner on)"

    def place_planning_thread(self, rt_priority: int = 0) -> None:
        """Move the calling thread to the planner's CPUs and, with `rt_priority`, under SCHED_FIFO
        ([runtime] planner_rt_priority): only there, on CPUs this process keeps its other threads
        off, since a real-time planner computing 30-50 ms a cycle on a CPU it shares would hold
        the processes there off for as long."""
        if self.planner:
            self.planning_thread = apply_cpu_affinity(self.planner)
            if self.planning_thread.startswith("not granted"):  # e.g. outside this process's cpuset
                print(f"lap-vehicle: warning: planning thread not pinned to CPU(s) {sorted(self.planner)}: "
                      f"{self.planning_thread}", file=sys.stderr, flush=True)
        if rt_priority <= 0:
            self.planning_priority = "normal priority"
        elif not self.planner or self.planning_thread.startswith("not granted") or self.others & self.planner:
            self.planning_priority = "normal (planner_rt_priority needs the planning thread on CPUs of its own: --planner-cpus)"
        else:
            self.planning_priority = apply_realtime_priority(rt_priority)

    def report(self) -> dict:
        return {"planning_thread": self.planning_thread, "other_threads": self.other_threads,
                "planning_thread_priority": self.planning_priority}


def _load_planner(path: Path, config: dict, seed: int):
    """The artifact as a PlanFn: features → [K, 80, 4] ego futures (x, y, cos, sin)."""
    import torch  # imported here so `--help` and bad-argument errors stay instant

    from .planner_artifact import ArtifactError, load_planner

    torch.set_num_threads(int(config["runtime"]["torch_threads"]))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # already set in this process (tests); it only can be set once
    torch.manual_seed(seed)
    try:
        artifact = load_planner(path, cut_padding=bool(config["runtime"]["cut_padding"]))
    except ArtifactError as exc:
        raise StartupError(str(exc)) from exc

    def plan(features: dict) -> np.ndarray:
        return artifact.plan(features)["trajectories"][:, 0]

    return artifact, plan


def _padding_note(artifact) -> str:
    check = artifact.padding_check
    return "trailing padding cut" if check["cut"] else f"full input shapes: {check['why']}"


class InferenceStall:
    """Fault injection for HIL tests: `cycles` consecutive inferences overrun the budget, starting
    `at_s` seconds after the runtime first requests engagement. Off unless asked for."""

    def __init__(self, plan, clock, budget_s: float, cycles: int, at_s: float):
        self.plan, self.clock = plan, clock
        self.stall_s = budget_s + 0.03  # [s] clearly past the budget, well inside a period + budget
        self.remaining, self.at_s = cycles, at_s
        self.loop = None
        self.engaged_at = None

    def __call__(self, features):
        result = self.plan(features)
        if self.remaining > 0 and self.loop is not None and self.loop.engaged:
            now = self.clock.now()
            self.engaged_at = now if self.engaged_at is None else self.engaged_at
            if now - self.engaged_at >= self.at_s:
                time.sleep(self.stall_s)
                self.remaining -= 1
        return result


def _warm_up(plan, map_context: MapContext, ego_start: dict, count: int) -> None:
    ego = EgoState(x=float(ego_start.get("x", 0.0)), y=float(ego_start.get("y", 0.0)),
                   heading=float(ego_start.get("heading", 0.0)), vx=float(ego_start.get("speed", 0.0)))
    features = build_features(SceneSnapshot(timestamp=0.0, ego=ego, lanes=map_context.lanes,
                                            route_lane_ids=map_context.route_lane_ids))
    for _ in range(count):
        plan(features)


def _components(config: dict, clock, bus, plan, map_context, steal_cpus=frozenset()):
    loop_cfg = config["loop"]
    inputs = InputCache(clock=clock.now, stale_factor=config["inputs"]["stale_factor"],
                        timeouts_s={"OBJECT_LIST_HEADER": config["inputs"]["object_list_timeout_s"],
                                    "SIGNAL_STATE": config["inputs"]["signal_timeout_s"]})
    stream = SetpointStream(bus, clock, max_plan_age_s=loop_cfg["max_plan_age_s"],
                            safe_stop_decel=loop_cfg["safe_stop_decel"],
                            safe_stop_jerk=loop_cfg["safe_stop_jerk"],
                            realtime_priority=config["runtime"]["setpoint_rt_priority"],
                            transmit=config["runtime"]["setpoint_transmit"])
    watchdog = LatencyWatchdog(budget_s=loop_cfg["budget_ms"] / 1e3)
    tracker_cfg = config["tracker"]
    loop = PlanningLoop(
        clock, inputs, plan, map_context, stream, watchdog,
        LoopConfig(budget_s=loop_cfg["budget_ms"] / 1e3, max_plan_age_s=loop_cfg["max_plan_age_s"],
                   misses_to_safe_stop=loop_cfg["misses_to_safe_stop"],
                   auto_engage=loop_cfg["auto_engage"] and bool(map_context.lanes),
                   safe_stop_decel=loop_cfg["safe_stop_decel"], safe_stop_jerk=loop_cfg["safe_stop_jerk"],
                   refine=loop_cfg["refine"], refine_reserve_s=loop_cfg["refine_reserve_ms"] / 1e3,
                   refine_reserve_adaptive=loop_cfg["refine_reserve_adaptive"],
                   refine_reserve_margin=loop_cfg["refine_reserve_margin"],
                   refine_probe=loop_cfg["refine_probe"], refine_lite_probe=loop_cfg["refine_lite_probe"],
                   refine_stage_guard=loop_cfg["refine_stage_guard"], pick_reserve_s=loop_cfg["pick_reserve_ms"] / 1e3,
                   refine_lite=loop_cfg["refine_lite"], refine_lite_reserve_s=loop_cfg["refine_lite_reserve_ms"] / 1e3,
                   refine_lite_gate_median=loop_cfg["refine_lite_gate_median"],
                   stitch=loop_cfg["stitch"], track_between_cycles=loop_cfg["track_between_cycles"],
                   track_reserve_s=loop_cfg["track_reserve_ms"] / 1e3),
        tracker=MultiObjectTracker(TrackerConfig(**tracker_cfg)),
        smoother=TrajectorySmoother(SmootherLimits(**config["smoothing"])),
        # On simulated time (--lockstep) a cycle's CPU time against its simulated duration means
        # nothing: no reading, so the watchdog attributes no miss ("unknown").
        thread_times=(lambda: NO_THREAD_TIMES) if isinstance(clock, FakeClock) else ThreadTimesReader(),
        # the host's steal says something of the planning thread only where it has its CPU alone
        steal_clock=None if isinstance(clock, FakeClock) else HostStealReader(steal_cpus))
    return inputs, stream, watchdog, loop


REPORT_COST_START_S = 0.010  # [s] what a periodic report.json is taken to cost until one was timed


def _start_receiver(bus, inputs: InputCache, batch_ms: float, rt_priority: int = 0):
    """(receive thread, why it is python-can's Notifier or None). Batches read in C every
    `batch_ms` at most (BatchReceiver), or the Notifier, which returns to Python for every read:
    with 0, or where the batch receiver cannot read this bus. Either starts here, before the
    planning thread is placed, so it stays on the process's other CPUs."""
    why = "receive_batch_ms = 0"
    if batch_ms > 0:
        try:
            receiver = BatchReceiver(bus, inputs, batch_s=batch_ms / 1e3, rt_priority=rt_priority)
        except ReceiverUnavailable as exc:
            why = str(exc)
        else:
            receiver.start()
            return receiver, None
    return can.Notifier(bus, [inputs], timeout=0.1), why


def _receive_counters(bus, receiver=None, why: str | None = None) -> dict:
    """What the bus client filtered before parsing (FilteringSocketcandBus), when it counts, and
    how the receive thread took the frames."""
    names = ("frames_accepted", "frames_filtered", "malformed", "server_errors")
    out = {"client": type(bus).__name__, **{n: getattr(bus, n) for n in names if hasattr(bus, n)}}
    if isinstance(receiver, BatchReceiver):
        out.update(receiver.report())
    elif receiver is not None:
        out.update(receiver="notifier", why=why)
    return out


def _report_extra(loop: PlanningLoop, inputs: InputCache, stream: SetpointStream, **more) -> dict:
    return {"inputs": {"frames": inputs.frames, "e2e": inputs.decoder.summary(),
                       "rejected_out_of_range": inputs.rejected_out_of_range,
                       "incomplete_object_cycles": inputs.incomplete_cycles,
                       "stale_at_end": inputs.stale()},
            "setpoints": {"commands_sent": stream.sent_commands, "status_sent": stream.sent_status,
                          "paths_sent": stream.sent_paths,
                          "send_errors": stream.send_errors, "thread_priority": stream.realtime,
                          "transmit": stream.transmit, "timer": stream.timer_stats,
                          "send_late": stream.send_late.to_dict(),
                          "send_period_error": stream.send_period_error.to_dict()},
            "model_errors": loop.model_errors, "final_state": loop.state,
            "refine": {"enabled": loop.config.refine, "skipped_late_cycles": loop.refine_skipped,
                       "reserve_ms": round(loop.refine_reserve() * 1e3, 2),
                       "reserve_adaptive": loop.config.refine_reserve_adaptive,
                       "cost_probes": loop.refine_probes,
                       "abandoned": loop.refine_abandoned, "stage_guard": loop.config.refine_stage_guard,
                       "pick_reserve_ms": round(loop.pick_reserve() * 1e3, 2),
                       "stage_cost_max_ms": {name: round(max(costs) * 1e3, 2) if costs else None
                                             for name, costs in loop.stage_costs.items()},
                       "cost_max_ms": round(max(loop.refine_costs) * 1e3, 2) if loop.refine_costs else None,
                       "lite": {"enabled": loop.config.refine_lite, "refined_cycles": loop.lite_refined,
                                "abandoned": loop.lite_abandoned, "cost_probes": loop.lite_probes,
                                "reserve_ms": round(loop.lite_reserve() * 1e3, 2),
                                "cost_max_ms": round(max(loop.lite_costs) * 1e3, 2) if loop.lite_costs else None}},
            "tracking_between_cycles": {"enabled": loop.config.track_between_cycles,
                                        "passes": loop.tracked_between,
                                        "cost_p50_ms": round(float(np.median(loop.between_costs)) * 1e3, 2)
                                        if loop.between_costs else None,
                                        "cost_max_ms": round(max(loop.between_costs) * 1e3, 2)
                                        if loop.between_costs else None},
            "signals": {"cycles_with_states": loop.signal_cycles, "lanes_now": inputs.signal_states()},
            "stitch": {"enabled": loop.config.stitch, "stitched_plans": loop.stitched,
                       "from_measured_state": loop.stitch_fallbacks}, **more}


def _start(args):
    """Config, map, planner (loaded and warmed up), bus and thread placement: the same for both
    clock modes."""
    config = load_config(args.config)
    cpus = args.planner_cpus if getattr(args, "planner_cpus", None) is not None \
        else frozenset(config["runtime"]["planner_cpus"])
    placement = ThreadPlacement(cpus)
    placement.place_other_threads()  # before any thread starts: they inherit it
    map_context, ego_start = (load_map(args.map, args.route) if args.map else (MapContext(), {}))
    if not args.map:
        print("lap-vehicle: no --map given: planning is disabled and the runtime will not engage",
              file=sys.stderr)
    model_path = Path(args.model)
    artifact, plan = _load_planner(model_path, config, config["runtime"]["seed"])
    # Only the frames the planner receives (the DBC's ECU and SENSOR messages): kernel filters on
    # SocketCAN, so a flood of other IDs never reaches this process (on other interfaces python-can
    # filters after receiving). Unfiltered where every frame must be seen: --log-bus records the
    # whole bus, and the lock-step drain stops at the first recv(timeout=0) that returns nothing,
    # which a filtered-out frame would also cause.
    filters = None if (args.log_bus or args.lockstep) else acceptance_filters("PLANNER")
    bus = open_bus(args.can, can_filters=filters)
    _warm_up(plan, map_context, ego_start, config["runtime"]["warmup_inferences"])
    return config, map_context, model_path, artifact, plan, bus, placement


class _Stopped(Exception):
    """SIGTERM / SIGINT in lock-step mode: ends the wait for the master's next line."""


def run_lockstep(args) -> int:
    """`--lockstep`: the same components on a FakeClock that the master moves (`tick T_US`)."""
    if args.log_bus or args.fault_stall_inference:
        raise StartupError("--lockstep cannot be combined with --log-bus or --fault-stall-inference "
                           "(no Notifier thread to log from; a wall-clock stall is invisible on simulated time)")
    config, map_context, model_path, artifact, plan, bus, placement = _start(args)
    placement.place_planning_thread()  # one thread does all the work in lock-step
    clock = FakeClock(0.0)
    timer = WallTimer(plan)
    inputs, stream, watchdog, loop = _components(config, clock, bus, timer, map_context)
    driver = LockstepDriver(bus, clock, [inputs], stream, loop, timer)
    stopped: list[str] = []

    def on_signal(signum, _frame):
        if not stopped:
            stopped.append(signal.Signals(signum).name)
            raise _Stopped()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    gc.collect()
    gc.freeze()
    report_dir = Path(args.report_dir)
    report_every = config["runtime"]["report_every_s"]
    state = {"next_report": report_every, "next_console": 10.0}

    def on_tick(now: float) -> bool:
        if now >= state["next_console"]:
            stale = inputs.stale()
            note = f" stale: {','.join(stale)}" if stale else ""
            print(f"lap-vehicle: t={now:.2f} s {watchdog.console_line()} state {loop.state}{note}",
                  file=sys.stderr, flush=True)
            state["next_console"] = now + 10.0
        if now >= state["next_report"]:
            watchdog.write_report(report_dir, _report_extra(loop, inputs, stream, cpu_affinity=placement.report(),
                                                            **driver.report()), html=False)
            state["next_report"] = now + report_every
        return args.duration is None or now < args.duration

    print(f"lap-vehicle: planner {model_path.name} ({artifact.metadata.get('planner', '?')}, "
          f"K={artifact.num_proposals}, {_padding_note(artifact)}) on {args.can}, "
          f"budget {config['loop']['budget_ms']:.0f} ms, lock-step (stdin: tick T_US | quit)", flush=True)
    why = "signal"
    try:
        why = driver.serve(sys.stdin, sys.stdout, on_tick)
    except _Stopped:
        why = stopped[0] if stopped else "signal"
    finally:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, signal.SIG_IGN)  # the report is written whatever comes now
        stream.stop(disengage=True)  # no thread: one last frame withdraws the engage request
        bus.shutdown()
        path = watchdog.write_report(report_dir, _report_extra(loop, inputs, stream, ended_by=why, cpu_affinity=placement.report(),
                                                                planner_padding=artifact.padding_check,
                                                                **driver.report()))
        wall = driver.report()["wall_inference"]
        print(f"lap-vehicle: lock-step, {driver.ticks} ticks ({(driver.now_us or 0) / 1e6:.2f} s simulated), "
              f"{watchdog.cycles} cycles, wall inference p50 {wall['p50_ms']:.1f} ms max {wall['max_ms']:.1f} ms; "
              f"ended by {why}; report in {path.parent}/report.html", file=sys.stderr, flush=True)
    return 0


def run(args) -> int:
    if args.lockstep:
        return run_lockstep(args)
    config, map_context, model_path, artifact, plan, bus, placement = _start(args)
    clock = MonotonicClock()
    stall = None
    if args.fault_stall_inference:
        stall = InferenceStall(plan, clock, config["loop"]["budget_ms"] / 1e3,
                               args.fault_stall_inference, args.fault_stall_at)
        plan = stall
    inputs, stream, watchdog, loop = _components(config, clock, bus, plan, map_context, placement.planner)
    if stall is not None:
        stall.loop = loop
    recorder = BusRecorder(bus, args.log_bus, extra_listeners=[inputs]) if args.log_bus else None
    receiver, notifier_why = (None, None) if recorder else _start_receiver(
        bus, inputs, config["runtime"]["receive_batch_ms"], config["runtime"]["receive_rt_priority"])
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    gc.collect()
    gc.freeze()  # everything allocated so far is permanent: the collector skips it each cycle
    collector = GcMonitor().install()
    report_dir = Path(args.report_dir)
    sys.setswitchinterval(config["runtime"]["gil_switch_interval_ms"] / 1e3)
    stream.start()
    # the receive and setpoint threads stay where they started
    placement.place_planning_thread(config["runtime"]["planner_rt_priority"])
    scheduler = DeadlineScheduler(PLANNING_PERIOD_S, clock)
    started = clock.now()
    next_report = started + config["runtime"]["report_every_s"]
    report_cost_s = REPORT_COST_START_S
    next_console = started
    print(f"lap-vehicle: planner {model_path.name} ({artifact.metadata.get('planner', '?')}, "
          f"K={artifact.num_proposals}, {_padding_note(artifact)}) on {args.can}, "
          f"budget {config['loop']['budget_ms']:.0f} ms, setpoint thread {stream.realtime}, transmit {stream.transmit}, planning thread on "
          f"{placement.planning_thread}, {placement.planning_priority}", flush=True)
    try:
        while not stop.is_set():
            if args.duration is not None and clock.now() - started >= args.duration:
                break
            if loop.config.track_between_cycles:
                loop.track_between_cycles(scheduler.next_deadline(), inputs.object_cycle_ready)
            scheduler.wait()
            loop.step()
            if config["runtime"]["gc_settle_each_cycle"]:
                collector.settle()
            now = clock.now()
            if now >= next_console:
                stale = inputs.stale()
                note = f" stale: {','.join(stale)}" if stale else ""
                print(f"\r{watchdog.console_line()} state {loop.state}{note}   ", end="", flush=True)
                next_console = now + 1.0
            # the periodic report.json only where the time left before the next cycle holds it
            # (twice its last cost): written later, never at the cost of a planning deadline
            if now >= next_report and scheduler.next_deadline() - now > 2.0 * report_cost_s:
                written = clock.now()
                watchdog.write_report(report_dir, _report_extra(loop, inputs, stream, bus_receive=_receive_counters(bus, receiver, notifier_why),
                                                                cpu_affinity=placement.report(), skipped_deadlines=scheduler.skipped_total),
                                      html=False)
                report_cost_s = max(REPORT_COST_START_S, clock.now() - written)
                next_report = now + config["runtime"]["report_every_s"]
    finally:
        threads = thread_cpu_report()  # before the receive and setpoint threads end
        stream.stop(disengage=True)
        if recorder is not None:
            recorder.stop()
        if receiver is not None:
            receiver.stop()
        bus.shutdown()
        path = watchdog.write_report(report_dir, _report_extra(
            loop, inputs, stream, skipped_deadlines=scheduler.skipped_total, bus_receive=_receive_counters(bus, receiver, notifier_why),
            planner_padding=artifact.padding_check, threads=threads,
            gc={**collector.report(), "cyclic_garbage_at_exit": collector.cyclic_garbage()},
            cpu_affinity=placement.report()))
        print(f"\nlap-vehicle: {watchdog.cycles} cycles, {watchdog.deadline_misses} deadline "
              f"misses, {watchdog.rejected_plans} rejected plans; report in {path.parent}/report.html", flush=True)
    return 0


def drive_log(frames, clock: FakeClock, inputs: InputCache, stream: SetpointStream, loop: PlanningLoop,
              on_setpoint=None, on_plan=None) -> None:
    """Feed recorded frames to the runtime on their own timestamps, running the 20 ms setpoint
    ticks and the 100 ms planning cycles due between them on `clock`. `on_setpoint(t, frame)`
    after each tick, `on_plan(t, record)` after each cycle."""
    next_plan = frames[0].timestamp + PLANNING_PERIOD_S
    next_tick = frames[0].timestamp + CONTROL_PERIOD_S

    def advance(until: float) -> None:
        nonlocal next_plan, next_tick
        while min(next_plan, next_tick) <= until:
            if next_tick <= next_plan:
                clock.sleep_until(next_tick)
                command = stream.tick()
                if on_setpoint:
                    on_setpoint(next_tick, command)
                next_tick += CONTROL_PERIOD_S
            else:
                clock.sleep_until(next_plan)
                record = loop.step()
                if on_plan:
                    on_plan(next_plan, record)
                next_plan += PLANNING_PERIOD_S

    for msg in frames:
        advance(msg.timestamp)
        clock.sleep_until(msg.timestamp)
        inputs.on_message_received(msg)
    advance(frames[-1].timestamp)


def replay(args) -> int:
    """Run the planner offline on a candump log, on the log's clock: deterministic."""
    config = load_config(args.config)
    map_context, _ = load_map(args.map, args.route)
    _, plan = _load_planner(Path(args.model), config, config["runtime"]["seed"])
    frames = list(can.LogReader(str(args.log)))
    if not frames:
        raise StartupError(f"{args.log}: no frames in the log")
    clock = FakeClock(frames[0].timestamp)
    inputs, stream, watchdog, loop = _components(config, clock, None, plan, map_context)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []

    def setpoint(t: float, command: can.Message) -> None:
        a, k, v = stream.last_command
        status = stream.status
        rows.append((f"{t:.3f}", int(status.engage_request), status.mode,
                     f"{a:.4f}", f"{k:.6f}", f"{v:.3f}", status.state, command.data.hex()))

    drive_log(frames, clock, inputs, stream, loop, on_setpoint=setpoint)
    with open(out / "setpoints.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["t_s", "engage_request", "mode", "accel_mps2", "curvature_1pm", "speed_mps",
                         "planner_state", "frame_hex"])
        writer.writerows(rows)
    watchdog.write_report(out, _report_extra(loop, inputs, stream, replayed_frames=len(frames)))
    print(f"lap-vehicle replay: {len(frames)} frames, {watchdog.cycles} planning cycles, "
          f"{len(rows)} setpoints → {out / 'setpoints.csv'}", flush=True)
    return 0


def _parser_run() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lap-vehicle",
        description="Run the LAP planner on a CAN bus: reads vehicle state, ego pose and the sensor "
                    "object list, tracks objects, plans at 10 Hz within a fixed budget, smooths the plan "
                    "under jerk limits and streams setpoints at 50 Hz. `lap-vehicle replay --help` "
                    "for offline replay of a bus log.")
    p.add_argument("--can", required=True, metavar="SPEC",
                   help="the bus: vcan0 / can0 (SocketCAN), socketcand://HOST:PORT/CHANNEL (e.g. the "
                        "loopback hub lap-vcan), virtual:NAME or INTERFACE:CHANNEL")
    _common(p)
    p.add_argument("--report-dir", default="reports/lap-vehicle", metavar="DIR",
                   help="where report.json and report.html go (default reports/lap-vehicle)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--log-bus", default=None, metavar="FILE",
                   help="also log every frame on the bus to this candump .log file")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time from a master: read 'tick T_US' lines on stdin, drain the bus, run "
                        "the 20 ms / 100 ms work due at T, answer 'done T_US'; 'quit' or EOF ends "
                        "(--duration then counts simulated seconds)")
    p.add_argument("--planner-cpus", type=_cpu_list, default=None, metavar="LIST",
                   help="CPUs for the planning thread alone, e.g. 3 or 2-3 ('none': no pinning); the "
                        "runtime's other threads run on the remaining CPUs (overrides [runtime] planner_cpus)")
    p.add_argument("--fault-stall-inference", type=int, default=0, metavar="CYCLES",
                   help="fault injection (HIL tests): make CYCLES consecutive inferences overrun the budget")
    p.add_argument("--fault-stall-at", type=float, default=2.0, metavar="S",
                   help="start the stall S seconds after the runtime first engages (default 2)")
    return p


def _cpu_list(text: str) -> frozenset[int]:
    try:
        return parse_cpu_list(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default=str(DEFAULT_MODEL), metavar="FILE",
                   help=f"TorchScript planner artifact (default: the shipped {DEFAULT_MODEL.relative_to(REPO)})")
    p.add_argument("--map", default=None, metavar="FILE",
                   help="scenario or map file (JSON or JSON.gz, docs/scenario-format.md) with lanes and route")
    p.add_argument("--route", default=None, metavar="IDS",
                   type=lambda s: [int(x) for x in s.split(",") if x],
                   help="comma-separated lane ids overriding the file's route")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="TOML configuration (defaults and documentation: lap_vehicle/default_config.toml)")


def _parser_replay() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lap-vehicle replay",
                                description="Run the planner offline against a recorded candump log, on "
                                            "the log's timestamps. Deterministic: the same log gives the "
                                            "same setpoints. Writes setpoints.csv and the watchdog report.")
    p.add_argument("log", type=Path, help="candump-format .log file (e.g. from --log-bus)")
    _common(p)
    p.add_argument("--out", default="reports/replay", metavar="DIR", help="output directory")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    is_replay = bool(argv) and argv[0] == "replay"
    args = (_parser_replay() if is_replay else _parser_run()).parse_args(argv[1:] if is_replay else argv)
    if is_replay and args.map is None:
        print("lap-vehicle replay: --map FILE is required (the scenario the log was recorded on)",
              file=sys.stderr)
        return 2
    try:
        return replay(args) if is_replay else run(args)
    except (BusError, MapFileError, ConfigError, StartupError) as exc:
        print(f"lap-vehicle: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
