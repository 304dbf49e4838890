"""`lap-sim run`: the world process of the hardware-in-the-loop rig.

It reads EGO_POSE (and VEHICLE_STATE for speed) from the bus, steps reactive traffic, publishes
the sensor object list (OBJECT_LIST_HEADER, then OBJECT_GENERAL + OBJECT_EXTENDED per object)
at 20 Hz and the traffic-signal state of every signalled lane within SIGNAL_RANGE_M
(SIGNAL_STATE, one frame per lane) at 10 Hz, logs ground truth, and at the end scores the run and
writes a JSON result.

Timing:
  free-running  20 Hz on monotonic deadlines; the world uses the newest ego pose; traffic steps
                every second sensor cycle (the scenario's 10 Hz).
  --lockstep    scenario time is driven by the ECU: every EGO_POSE frame advances it by the
                DBC's EGO_POSE cycle (20 ms). Poses are consumed in order from a queue, each with
                the VEHICLE_STATE speed received before it, so a run is reproducible whatever
                the wall-clock speed.
  --ack         (with --lockstep) after the world has reacted to a pose and sent every frame for
                it, print `pose K t_us=T frames=N last=L` on stdout, flushed: K counts poses from
                0, T = K * 20000 is the pose's scenario time in microseconds, N the frames sent
                for it (0 when the pose carried no sensor cycle), L 1 when the scenario ends with
                this pose (the world then scores, writes its result and exits), else 0. A
                lock-step master (`lap-rig --fast`) waits for this line before it lets the ECU
                step again, and stops stepping after last=1.

Stopping: SIGTERM (a rig supervisor) or SIGINT (Ctrl-C) ends the run after the current cycle; the
partial run is scored and its JSON written all the same, with "status": "interrupted",
"interrupted": true, the "signal" and the "steps" completed (of "steps_planned"). Exit status: 0
for a completed run or a requested stop, 2 when the run ended without EGO_POSE.
"""
from __future__ import annotations

import json
import math
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from .mapindex import map_index
from .metrics import RunLog, score_run
from .sensors import SensorConfig, SensorModel
from .traffic import EgoObj, ReactiveLogTraffic

SENSOR_PERIOD = 0.05  # [s] object list at 20 Hz (DBC cycle time of OBJECT_LIST_HEADER)
# Signals are reported out to a camera's or a V2X receiver's range, and at most this many per
# cycle: the DBC's full-load budget (docs/bus.md) counts 32 signalled lanes.
SIGNAL_RANGE_M = 150.0  # [m] from the ego to the signalled lane's stop line (its first point)
MAX_SIGNALS_PER_CYCLE = 32
POSE_PERIOD = 0.02  # [s] EGO_POSE cycle (DBC), one lockstep tick


@dataclass
class Pose:
    x: float
    y: float
    hd: float
    t: float  # monotonic receive time
    speed: float | None = None  # VEHICLE_STATE speed received before this pose (lock-step uses it)


class BusListener:
    """Receive thread: decodes EGO_POSE / VEHICLE_STATE, never inside the world loop."""

    def __init__(self, bus, decoder):
        self.bus = bus
        self.dec = decoder
        self.poses: queue.Queue = queue.Queue()
        self.latest: Pose | None = None
        self.speed: float | None = None
        self.bad = 0
        # why each unusable EGO_POSE was refused, and whether a usable one had come before it
        # (a receiver that joins a running bus may see a partial first frame): {"bad_crc@join": n, ...}
        self.bad_by_status: dict[str, int] = {}
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, name="lap-sim-rx", daemon=True)

    def start(self):
        self._th.start()
        return self

    def stop(self):
        self._stop.set()
        self._th.join(2.0)

    def _run(self):
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.1)
            except Exception:  # noqa: BLE001 - a broken bus ends the run through the timeout
                time.sleep(0.05)
                continue
            if msg is None:
                continue
            d = self.dec.decode_message(msg)
            if d.name == "EGO_POSE":
                if not d.usable:
                    self.bad += 1
                    key = f"{d.status.value}@{'join' if self.latest is None else 'run'}"
                    self.bad_by_status[key] = self.bad_by_status.get(key, 0) + 1
                    continue
                p = Pose(float(d.values["X"]), float(d.values["Y"]), float(d.values["HEADING"]), time.monotonic(),
                         self.speed)
                self.latest = p
                self.poses.put(p)
            elif d.name == "VEHICLE_STATE" and d.usable:
                self.speed = float(d.values["SPEED"])


class HILWorld:
    """State of the world process; step() is one sensor cycle."""

    def __init__(self, scn, bus, encoder, sensor: SensorModel):
        self.scn = scn
        self.mi = map_index(scn)
        self.bus = bus
        self.enc = encoder
        self.sensor = sensor
        lights = {tl.lane_id: tl.states for tl in scn.traffic_lights}
        self.traffic = ReactiveLogTraffic(scn, self.mi, scn.start_step, lights)
        # (lane id, states [steps], stop line [x, y]) of every signalled lane the bus can name
        lane_start = {lane.id: np.asarray(lane.centerline[0], float) for lane in scn.map.lanes}
        self._signals = [(int(tl.lane_id), tl.states, lane_start[tl.lane_id]) for tl in scn.traffic_lights
                         if isinstance(tl.lane_id, (int, np.integer)) and 0 <= tl.lane_id <= 0xFFFF
                         and tl.lane_id in lane_start]
        self.cycle = 0
        self.ego_rows: list = []
        self.agent_rows: list = []
        self.prev_pose: Pose | None = None
        self.ego_v = scn.ego.speed
        self.frames_sent = 0
        self._path = self.mi.path(self.mi.extend(list(scn.route), 1e9, prefer=set(scn.route)))
        self._s = None

    def ego_obj(self, pose: Pose) -> EgoObj:
        s, _ = self._path.project(np.array([[pose.x, pose.y]]), s_hint=self._s, window=80.0)
        self._s = float(s[0])
        return EgoObj(x=pose.x, y=pose.y, hd=pose.hd, v=self.ego_v, length=self.scn.ego_length, width=self.scn.ego_width,
                      path=self._path, s=self._s)

    def world_step(self, pose: Pose, speed: float | None, dt_pose: float) -> None:
        """Advance traffic one scenario step (0.1 s) with the ego where the ECU says it is."""
        if speed is not None:
            self.ego_v = speed
        elif self.prev_pose is not None and dt_pose > 0:
            self.ego_v = math.hypot(pose.x - self.prev_pose.x, pose.y - self.prev_pose.y) / dt_pose
        self.prev_pose = pose
        self.ego_rows.append((pose.x, pose.y, pose.hd, self.ego_v))
        self.agent_rows.append(self.traffic.agent_states())
        self.traffic.step(self.ego_obj(pose))

    def publish(self, pose: Pose, extrapolate: float = 0.0) -> int:
        """One object-list cycle from ground truth through the sensor model."""
        rows = self.traffic.agent_states()
        if extrapolate:
            rows = [r[:4] + (r[4] + r[7] * extrapolate, r[5] + r[8] * extrapolate) + r[6:] for r in rows]
        objs = self.sensor.measure(self.cycle, pose.x, pose.y, pose.hd, rows, self.scn.static_objects)
        msgs = [self.enc.message("OBJECT_LIST_HEADER", {"SENSOR_STATUS": 0, "NUM_OBJECTS": len(objs),
                                                        "MEAS_CYCLE": self.cycle % 65536, "MEAS_LATENCY": 0.01})]
        for i, o in enumerate(objs):
            msgs.append(self.enc.message("OBJECT_GENERAL", {"OBJ_ID": o.obj_id, "X": o.x, "Y": o.y, "VX": o.vx, "VY": o.vy}, clamp=True))
            msgs.append(self.enc.message("OBJECT_EXTENDED", {"OBJ_ID": o.obj_id, "OBJ_INDEX": i, "CLASS": o.cls, "LENGTH": o.length,
                                                             "WIDTH": o.width, "HEADING": o.heading, "EXIST_PROB": o.exist_prob},
                                         clamp=True))
        for m in msgs:
            self.bus.send(m)
        self.frames_sent += len(msgs)
        self.cycle += 1
        return len(objs)

    def publish_signals(self, pose: Pose) -> int:
        """One SIGNAL_STATE frame per signalled lane within SIGNAL_RANGE_M, nearest first, with the
        state of the scenario step the traffic is at (the one the object list just reported)."""
        ego = np.array([pose.x, pose.y])
        near = sorted((float(np.hypot(*(start - ego))), lane_id, states) for lane_id, states, start in self._signals)
        msgs = [self.enc.message("SIGNAL_STATE", {"LANE_ID": lane_id,
                                                  "STATE": int(states[min(self.traffic.k, len(states) - 1)])})
                for dist, lane_id, states in near[:MAX_SIGNALS_PER_CYCLE] if dist <= SIGNAL_RANGE_M]
        for m in msgs:
            self.bus.send(m)
        self.frames_sent += len(msgs)
        return len(msgs)

    def result(self) -> dict:
        if len(self.ego_rows) < 2:
            return {"scenario": self.scn.id, "error": "fewer than two world steps: no EGO_POSE received?", "steps": len(self.ego_rows)}
        log = RunLog.from_steps(self.scn.dt, self.ego_rows, self.agent_rows, self.scn.ego_length, self.scn.ego_width, self.scn.static_objects)
        sc = score_run(self.scn, log, self.mi)
        self.log = log
        return {"scenario": self.scn.id, "type": self.scn.type, "steps": len(self.ego_rows), "sensor_cycles": self.cycle,
                "frames_sent": self.frames_sent, **sc}


class StopRequest:
    """SIGTERM / SIGINT handler that only records the request: the world loop checks it between
    cycles, so a stop never lands inside a world step and the result is always consistent."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signal: str | None = None
        self._previous: dict = {}

    def __call__(self, signum, _frame) -> None:
        self.signal = signal.Signals(signum).name

    def __bool__(self) -> bool:
        return self.signal is not None

    def install(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():  # signals reach the main thread only
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self)
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def _next_pose(rx: BusListener, timeout: float, stop: StopRequest) -> Pose | None:
    """The next queued EGO_POSE; None when a stop was requested; queue.Empty after timeout."""
    t_end = time.monotonic() + timeout
    while not stop:
        try:
            return rx.poses.get(timeout=max(0.0, min(0.1, t_end - time.monotonic())))
        except queue.Empty:
            if time.monotonic() >= t_end:
                raise
    return None


def write_result(res: dict, path) -> None:
    """Atomically: a reader (the rig's report) never sees half a file."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(res, f, indent=1, default=float)
    os.replace(tmp, path)


def run_hil(a) -> int:
    stop = StopRequest().install()
    try:
        return _run_hil(a, stop)
    finally:
        stop.restore()


def _run_hil(a, stop: StopRequest) -> int:
    from lap_vehicle.bus import Decoder, Encoder, open_bus

    from .cli import resolve_scenario

    scn = resolve_scenario(a.scenario)
    bus = open_bus(a.can)
    enc, dec = Encoder(), Decoder()
    world = HILWorld(scn, bus, enc, SensorModel(SensorConfig(), seed=a.seed))
    rx = BusListener(bus, dec).start()
    e = scn.ego
    print(f"lap-sim run: {scn.id} on {a.can}; ego start x={e.x:.2f} y={e.y:.2f} heading={e.heading:.4f} speed={e.speed:.2f}"
          f" ({'lockstep' if a.lockstep else 'free-running'})", flush=True)
    steps_left = scn.num_steps - 1 - scn.start_step
    if a.duration:
        steps_left = min(steps_left, int(round(a.duration / scn.dt)))
    steps = 0
    status = "completed"
    try:
        if a.lockstep:
            # every EGO_POSE = 20 ms of scenario time; sensor every 50 ms; traffic every 100 ms
            tick = 0
            ack = bool(getattr(a, "ack", False))
            while steps < steps_left and not stop:
                try:
                    pose = _next_pose(rx, a.timeout, stop)
                except queue.Empty:
                    status = f"no EGO_POSE for {a.timeout} s"
                    break
                if pose is None:
                    break
                t_ms = tick * 20
                sent = world.frames_sent
                if t_ms % 100 == 0:
                    world.world_step(pose, pose.speed, 0.1)
                    steps += 1
                if tick == 0 or t_ms // 50 != (t_ms - 20) // 50:
                    # the first pose tick at or after each 50 ms boundary carries a sensor cycle
                    world.publish(pose)
                if t_ms % 100 == 0:
                    world.publish_signals(pose)  # 10 Hz, after the traffic step's object list
                if ack:
                    last = int(steps >= steps_left)  # the scenario ends with this pose: the world exits next
                    print(f"pose {tick} t_us={tick * 20000} frames={world.frames_sent - sent} last={last}", flush=True)
                tick += 1
        else:
            t0 = time.monotonic()
            deadline = t0
            k = 0
            last_pose_t = time.monotonic()
            while steps < steps_left and not stop:
                pose = rx.latest
                now = time.monotonic()
                if pose is None or now - pose.t > a.timeout:
                    if now - last_pose_t > a.timeout:
                        status = f"no EGO_POSE for {a.timeout} s"
                        break
                else:
                    last_pose_t = pose.t
                    if k % 2 == 0:
                        world.world_step(pose, rx.speed, 0.1)
                        steps += 1
                        world.publish(pose)
                        world.publish_signals(pose)
                    else:
                        world.publish(pose, extrapolate=SENSOR_PERIOD)
                    k += 1
                deadline += SENSOR_PERIOD
                sleep = deadline - time.monotonic()
                if sleep > 0:
                    time.sleep(sleep)
                else:
                    deadline = time.monotonic()  # overrun: skip to the next deadline
    except KeyboardInterrupt:  # SIGINT while another handler was installed (run_hil in a thread)
        stop.signal = stop.signal or "SIGINT"
    finally:
        rx.stop()
    if stop and steps < steps_left:
        status = "interrupted"
    res = world.result()
    res["status"] = status
    res["interrupted"] = status == "interrupted"
    res["signal"] = stop.signal
    res["steps_planned"] = steps_left
    res.setdefault("steps", len(world.ego_rows))
    res["bad_ego_pose_frames"] = rx.bad
    res["bad_ego_pose_status"] = rx.bad_by_status
    write_result(res, a.json)
    if a.log and hasattr(world, "log"):
        L = world.log
        np.savez_compressed(a.log, ego_x=L.ego_x, ego_y=L.ego_y, ego_hd=L.ego_hd, ego_v=L.ego_v, ids=L.ids, kinds=np.array(L.kinds),
                            ax=L.ax, ay=L.ay, ah=L.ah, avx=L.avx, avy=L.avy, al=L.al, aw=L.aw, avalid=L.avalid)
    bus.shutdown()
    print(f"lap-sim run: {status}; {res.get('steps', 0)} steps, score {res.get('score', float('nan')):.3f}; wrote {a.json}", flush=True)
    if status == "interrupted":
        print(f"lap-sim run: stopped by {stop.signal} after {res['steps']} of {steps_left} steps", flush=True)
    return 0 if status in ("completed", "interrupted") else 2
