"""The 50 Hz setpoint stream and the 10 Hz heartbeat, independent of inference.

The planning loop hands over a `SmoothedTrajectory` (and the status to report); this stream
samples it at the current time every 20 ms and sends PLANNER_COMMAND, and every 100 ms
PLANNER_STATUS and PLANNER_PATH (the trajectory's curvature ahead, which the ECU's safe stop
follows if this process dies: `fallback_path`). It runs on its own thread and its own deadlines,
so a slow plan never delays a setpoint. Counter and CRC come from the Encoder, i.e. from this loop: if the stream stalls, the
ECU sees a frozen counter and a timeout, never resent stale data.

Its own guard: a trajectory older than `max_plan_age_s` is replaced by a jerk-limited safe stop
from the last commanded state, so even a hung planning loop ends in a controlled stop.

Two ways to put a tick's frames on the bus (`transmit`): "python" sends them from this thread when
it wakes at the deadline; "timer" wakes `TX_LEAD_S` earlier, encodes them for the deadline (the
trajectory sampled at the time the frame leaves) and queues them to a C thread that writes them at
the deadline without the interpreter's lock (tx_timer.py). Either way nothing is sent that this
thread did not encode, so a stalled stream still freezes the counter and the ECU times out.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace

import can
import numpy as np

from ..bus.codec import Encoder
from .smoothing import SmoothedTrajectory, VehicleNow, safe_stop_trajectory
from .timing import (CONTROL_PERIOD_S, HEARTBEAT_PERIOD_S, Clock, DeadlineScheduler, DelayHistogram,
                     MonotonicClock, apply_realtime_priority)
from .tx_timer import TX_LEAD_S, TxTimer, TxTimerUnavailable
from .tx_timer import load as load_tx_timer

TRANSMIT_MODES = ("python", "timer")

MODE_OFF, MODE_DRIVE, MODE_SAFE_STOP, MODE_HOLD = 0, 1, 2, 3
STATE_INIT, STATE_STANDBY, STATE_ACTIVE, STATE_DEGRADED, STATE_SAFE_STOP, STATE_FAULT = range(6)

# The ECU's own safe stop (docs/ecu.md): -3 m/s^2, reached under a 4 m/s^3 jerk limit.
ECU_STOP_DECEL = 3.0  # [m/s^2]
ECU_STOP_RAMP_S = 0.75  # [s] until that deceleration is reached
PATH_KNOTS = 4  # PLANNER_PATH's CURVATURE_1..4
PATH_SPACING_STEP_M, PATH_SPACING_MAX_M = 0.5, 31.5  # [m] KNOT_SPACING's resolution and range
PATH_MARGIN_M = 2.0  # [m] beyond the ECU's stopping distance


def fallback_path(trajectory: SmoothedTrajectory | None, now: float) -> dict:
    """PLANNER_PATH's signals: the trajectory ahead of where it is at `now` (monotonic time) as 4
    segments of equal length, spread over the distance the ECU's safe stop needs from the speed
    there, each as its mean curvature (its heading change over the segment). If this process dies
    the ECU's stop steers to those headings instead of holding the wheel (on a curve a held
    curvature leaves the lane: docs/ecu.md). Mean curvature, not the curvature at a point, so an
    S-bend shorter than a segment still comes out at the heading the plan has. Past the
    trajectory's end its last heading holds. No trajectory: KNOT_SPACING 0, "no path"."""
    if trajectory is None:
        return {"KNOT_SPACING": 0.0, **{f"CURVATURE_{i}": 0.0 for i in range(1, PATH_KNOTS + 1)}}
    tau = min(max(now - trajectory.start_time, 0.0), float(trajectory.t[-1]))
    s_now = float(np.interp(tau, trajectory.t, trajectory.s))
    v_now = max(float(np.interp(tau, trajectory.t, trajectory.v)), 0.0)
    stop_m = v_now ** 2 / (2.0 * ECU_STOP_DECEL) + v_now * ECU_STOP_RAMP_S + PATH_MARGIN_M
    spacing = math.ceil(stop_m / PATH_KNOTS / PATH_SPACING_STEP_M) * PATH_SPACING_STEP_M
    spacing = min(max(spacing, PATH_SPACING_STEP_M), PATH_SPACING_MAX_M)
    knots = s_now + spacing * np.arange(0, PATH_KNOTS + 1)
    heading = np.interp(knots, trajectory.s, trajectory.heading)  # integrated along s: no wraps
    kappa = np.diff(heading) / spacing
    return {"KNOT_SPACING": spacing, **{f"CURVATURE_{i + 1}": float(k) for i, k in enumerate(kappa)}}


@dataclass(frozen=True)
class PlannerStatus:
    state: int = STATE_INIT
    engage_request: bool = False
    mode: int = MODE_OFF
    fallback_active: bool = False
    inputs_valid: bool = False
    plan_reused: bool = False
    fault_code: int = 0
    last_cycle_time_ms: float = 0.0
    deadline_misses: int = 0


class SetpointStream:
    def __init__(self, bus: can.BusABC | None, clock: Clock, encoder: Encoder | None = None,
                 max_plan_age_s: float = 1.0, safe_stop_decel: float = -3.0,
                 safe_stop_jerk: float = 2.5, realtime_priority: int = 0, transmit: str = "python"):
        if transmit not in TRANSMIT_MODES:
            raise ValueError(f"SetpointStream: transmit must be one of {TRANSMIT_MODES}, got {transmit!r}")
        self.bus = bus
        self.clock = clock
        self.encoder = encoder or Encoder()
        self.max_plan_age_s = max_plan_age_s
        self.safe_stop_decel = safe_stop_decel  # [m/s^2]
        self.safe_stop_jerk = safe_stop_jerk  # [m/s^3]
        self._lock = threading.Lock()
        self._trajectory: SmoothedTrajectory | None = None
        self._status = PlannerStatus()
        self._own_safe_stop = False
        self._last = (0.0, 0.0, 0.0)  # accel, curvature, speed last commanded
        self.sent_commands = 0
        self.sent_status = 0
        self.sent_paths = 0
        self.send_errors = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ticks = 0
        self._heartbeat_every = max(1, round(HEARTBEAT_PERIOD_S / CONTROL_PERIOD_S))
        self.realtime_priority = realtime_priority  # SCHED_FIFO priority of the thread, 0 = off
        self.realtime = "not started"  # what the thread got (apply_realtime_priority)
        self._priority_set = threading.Event()
        # The sender's own timing, read at the moment before each PLANNER_COMMAND goes to the bus:
        # how late after its deadline, and the period error between consecutive sends (the bus
        # log's jitter figure, without the bus and the hub). Next to the bus log's figure it says
        # whether a late frame left us late or was delayed on its way.
        self.send_late = DelayHistogram()
        self.send_period_error = DelayHistogram()
        self._last_sent_at: float | None = None
        self.transmit_requested = transmit
        self.transmit = "python"  # what the thread uses; "python (why)" where a timer was refused
        self._timer: TxTimer | None = None
        self._timer_stats: dict | None = None  # the timer's counters when it closed
        self.timer_refused = 0  # frames the timer's queue refused (also in send_errors)

    # --- planning-loop side --------------------------------------------------------------------
    def update(self, trajectory: SmoothedTrajectory | None, status: PlannerStatus) -> None:
        with self._lock:
            self._trajectory = trajectory
            self._status = status
            self._own_safe_stop = False

    @property
    def status(self) -> PlannerStatus:
        with self._lock:
            return self._status

    @property
    def last_command(self) -> tuple[float, float, float]:
        with self._lock:
            return self._last

    # --- one 20 ms tick (the thread calls this; lock-step tests call it directly) --------------
    def tick(self, deadline: float | None = None) -> can.Message:
        """One 20 ms tick; `deadline` [s, monotonic] is the one the thread woke for (lock-step
        callers pass none, and no send timing is recorded). With the timed transmit the frames are
        encoded for `deadline` and leave then."""
        timer = self._timer
        timed = deadline is not None and timer is not None
        now = self.clock.now()
        if timed:
            now = max(now, deadline)  # [s] when this tick's frames leave: at the deadline, or at once if late
        with self._lock:
            trajectory, status = self._trajectory, self._status
            if trajectory is not None and status.engage_request and not self._own_safe_stop \
                    and now - trajectory.start_time > self.max_plan_age_s:
                # The planning loop stopped delivering: stop under our own jerk limit.
                accel, curvature, speed = self._last
                trajectory = safe_stop_trajectory(
                    VehicleNow(speed, accel, curvature), start_time=now,
                    decel=self.safe_stop_decel, jerk=self.safe_stop_jerk)
                self._trajectory = trajectory
                self._own_safe_stop = True
                status = replace(status, state=STATE_SAFE_STOP, mode=MODE_SAFE_STOP,
                                 fallback_active=True)
                self._status = status
            if trajectory is not None and status.engage_request:
                accel, curvature, speed = trajectory.sample(now)
            else:
                accel, curvature, speed = 0.0, 0.0, 0.0
            self._last = (accel, curvature, speed)
        command = self.encoder.message("PLANNER_COMMAND", {
            "ENGAGE_REQUEST": int(status.engage_request), "MODE": status.mode,
            "TARGET_ACCEL": accel, "TARGET_CURVATURE": curvature, "TARGET_SPEED": speed,
        }, clamp=True)
        if timed:
            self._send(command, deadline, record=True)
            for queued_for, sent_at in timer.results():  # earlier ticks' sends, written in C
                self._record_send_time(sent_at, queued_for)
        else:
            if deadline is not None:
                self._record_send_time(self.clock.now(), deadline)
            self._send(command)
        self.sent_commands += 1
        if self._ticks % self._heartbeat_every == 0:
            plan_age = now - trajectory.start_time if trajectory is not None else 0.0
            self._send(self.encoder.message("PLANNER_STATUS", {
                "STATE": status.state, "FALLBACK_ACTIVE": int(status.fallback_active),
                "INPUTS_VALID": int(status.inputs_valid), "PLAN_REUSED": int(status.plan_reused),
                "FAULT_CODE": status.fault_code, "LAST_CYCLE_TIME": status.last_cycle_time_ms,
                "DEADLINE_MISSES": status.deadline_misses % 65536, "PLAN_AGE": plan_age,
            }, clamp=True), deadline if timed else None)
            self.sent_status += 1
            path = fallback_path(trajectory if status.engage_request else None, now)
            self._send(self.encoder.message("PLANNER_PATH", path, clamp=True), deadline if timed else None)
            self.sent_paths += 1
        self._ticks += 1
        return command

    def _record_send_time(self, sent_at: float, deadline: float) -> None:
        self.send_late.add(sent_at - deadline)
        last, self._last_sent_at = self._last_sent_at, sent_at
        # as the bus log's figure: gaps over 1.5 periods (a skipped tick) are not a period error
        if last is not None and sent_at - last < 1.5 * CONTROL_PERIOD_S:
            self.send_period_error.add(abs(sent_at - last - CONTROL_PERIOD_S))

    def _send(self, msg: can.Message, deadline: float | None = None, record: bool = False) -> None:
        """Send `msg` now, or with the timed transmit queue it for `deadline` [s, monotonic]."""
        if self.bus is None:
            return
        timer = self._timer
        if deadline is not None and timer is not None:
            if timer.queue(deadline, msg, record) is not None:
                self.timer_refused += 1
                self.send_errors += 1  # counted like a failed send; the ECU's timeout covers the rest
            return
        try:
            self.bus.send(msg)
        except (can.CanError, OSError):
            self.send_errors += 1  # counted; the ECU's timeout covers a bus that stays down

    # --- thread --------------------------------------------------------------------------------
    def start(self) -> None:
        if self.transmit_requested == "timer":
            try:
                load_tx_timer()  # compiled here, if it must be, not on the 20 ms thread
            except TxTimerUnavailable:
                pass  # the thread's own try says why
        self._thread = threading.Thread(target=self._run, name="setpoints", daemon=True)
        self._thread.start()
        self._priority_set.wait(1.0)  # so `realtime` and `transmit` say what the thread got

    @property
    def timer_stats(self) -> dict | None:
        """The timed transmit's counters (sent, write_errors, queue_full, results_dropped,
        pending); None if it never ran."""
        timer = self._timer
        return timer.stats() if timer is not None else self._timer_stats

    def _open_timer(self) -> None:
        """On the stream's thread, after its priority is set: the C thread inherits its policy."""
        if self.bus is None:
            self.transmit = "python (no bus)"
        elif not isinstance(self.clock, MonotonicClock):  # the C thread waits on CLOCK_MONOTONIC
            self.transmit = f"python (the timed transmit needs the monotonic clock, not {type(self.clock).__name__})"
        else:
            try:
                self._timer = TxTimer(self.bus)
                self.transmit = "timer"
            except TxTimerUnavailable as exc:
                self.transmit = f"python ({exc})"

    def _close_timer(self) -> None:
        """Write what is queued (at most one tick's frames, due within TX_LEAD_S), keep the send
        times and counters, and stop the C thread: from here on `_send` writes from Python."""
        timer, self._timer = self._timer, None
        if timer is None:
            return
        timer.flush()
        for queued_for, sent_at in timer.results():
            self._record_send_time(sent_at, queued_for)
        self._timer_stats = timer.stats()
        timer.close()

    def _run(self) -> None:
        self.realtime = apply_realtime_priority(self.realtime_priority)
        if self.transmit_requested == "timer":
            self._open_timer()
        self._priority_set.set()
        # With the timer, wake early enough to encode and queue before the deadline (a plan that
        # arrives within the lead is used one tick later).
        lead = TX_LEAD_S if self._timer is not None else 0.0
        scheduler = DeadlineScheduler(CONTROL_PERIOD_S, self.clock)
        try:
            while not self._stop.is_set():
                tick = scheduler.wait(lead)
                if self._stop.is_set():
                    break
                self.tick(tick.deadline)
        finally:
            self._close_timer()
        self.skipped_ticks = scheduler.skipped_total

    def stop(self, disengage: bool = True) -> None:
        if disengage:
            with self._lock:
                self._status = replace(self._status, engage_request=False, mode=MODE_OFF)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if disengage:
            self.tick()  # one last frame that withdraws the engage request
