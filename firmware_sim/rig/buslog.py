"""Read a candump log of the whole bus and say what happened on it, from the bus alone.

This is the rig's independent witness: the HIL tests and `lap-rig`'s report assert on what this
module decodes from the log (with the DBC, through the same E2E decoder every node uses), never
on what the planner or the world believe about themselves.

    log = BusLog.load("bus.log")
    log.counts_by_name()            frames per message name (unknown IDs under "UNKNOWN")
    log.e2e_summary()               per message: OK / OK_SOME_LOST / REPEATED / ... counts
    log.ecu_timeline()              ECU state changes with reason, from ECU_STATUS (10 Hz)
    log.first_vehicle_fault_after(t)  first VEHICLE_STATE (100 Hz) with FAULT=1 after t
    log.kinematics()                speed/accel/jerk/yaw rate/lat accel series (measured, 100 Hz)
    log.comfort()                   nuPlan comfort check on the 10 Hz resampled ego motion

Times are the log's timestamps [s] (the hub's relay time, or the kernel's on SocketCAN), so one
clock orders every node's frames. Units are the DBC's: m, m/s, m/s^2, rad, rad/s.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np
from scipy.signal import savgol_filter

from lap_vehicle.bus import Decoder, E2EStatus, load_database, message_specs

# ECU_STATUS.STATE and .REASON, PLANNER_COMMAND.MODE, PLANNER_STATUS.STATE: the DBC's value tables.
_DB = load_database()
ECU_STATE = {int(k): str(v) for k, v in _DB.get_message_by_name("ECU_STATUS").get_signal_by_name("STATE").choices.items()}
ECU_REASON = {int(k): str(v) for k, v in _DB.get_message_by_name("ECU_STATUS").get_signal_by_name("REASON").choices.items()}
PLANNER_STATE = {int(k): str(v) for k, v in _DB.get_message_by_name("PLANNER_STATUS").get_signal_by_name("STATE").choices.items()}
SPECS = message_specs()
ID_OF = {name: spec.frame_id for name, spec in SPECS.items()}

# nuPlan comfort bounds (../shared/reference/NOTES.md, nuplan-devkit ego_is_comfortable).
COMFORT_BOUNDS = {
    "lon_accel_min": -4.05,  # [m/s^2]
    "lon_accel_max": 2.40,  # [m/s^2]
    "lat_accel": 4.89,  # [m/s^2] absolute
    "jerk": 8.37,  # [m/s^3] absolute
    "lon_jerk": 4.13,  # [m/s^3] absolute
    "yaw_rate": 0.95,  # [rad/s] absolute
    "yaw_accel": 1.93,  # [rad/s^2] absolute
}
COMFORT_DT = 0.1  # [s] nuPlan evaluates at 10 Hz; its Savitzky-Golay windows are in those samples
_SG_WINDOW = {"accel": 8, "jerk": 15, "yaw": 5}


@dataclass
class Frame:
    t: float  # [s] log timestamp
    can_id: int
    data: bytes
    name: str | None  # DBC message name, None for an unknown ID
    status: E2EStatus
    values: dict | None  # decoded signals when length and CRC were good


@dataclass
class StateChange:
    t: float  # [s] log time of the first ECU_STATUS frame showing the new state
    state: str
    reason: str


@dataclass
class ComfortResult:
    ok: bool
    checks: dict[str, bool]
    worst: dict[str, float]  # the extreme value of each signal, same keys as COMFORT_BOUNDS
    samples: int


@dataclass
class BusLog:
    frames: list[Frame] = field(default_factory=list)

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | Path) -> "BusLog":
        """Decode every frame of a candump .log with one receiver-side E2E decoder.

        The decoder sees the frames in log order, as any node on the bus would, so its counter
        statistics are what a receiver of the whole bus experiences (a second sender on one ID
        shows up as REPEATED / WRONG_SEQUENCE frames, exactly as the ECU sees it).
        """
        decoder = Decoder()
        frames = []
        for msg in can.LogReader(str(path)):
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                frames.append(Frame(msg.timestamp, msg.arbitration_id, bytes(msg.data), None,
                                    E2EStatus.UNKNOWN_ID, None))
                continue
            d = decoder.decode(msg.arbitration_id, msg.data)
            frames.append(Frame(msg.timestamp, msg.arbitration_id, bytes(msg.data), d.name, d.status,
                                dict(d.values) if d.values is not None else None))
        return cls(frames)

    def on_ecu_clock(self) -> "BusLog":
        """The same frames on the ECU's clock: time = (VEHICLE_STATE frames so far) x 10 ms.

        In a lock-step run (`lap-rig --fast`) log times are the hub's wall-clock relay times,
        which say nothing about simulated time; the ECU sends one VEHICLE_STATE per 10 ms period,
        so counting them recovers simulated time to one period. Frames before the first
        VEHICLE_STATE get time 0. The order is kept; for a real-time log this is a close copy.
        """
        period = SPECS["VEHICLE_STATE"].cycle_time_s
        state_id = SPECS["VEHICLE_STATE"].frame_id
        out, k = [], 0
        for f in self.frames:
            if f.can_id == state_id:
                k += 1
            out.append(replace(f, t=max(k - 1, 0) * period))
        return BusLog(out)

    # ------------------------------------------------------------------ counts
    def __len__(self) -> int:
        return len(self.frames)

    @property
    def t0(self) -> float:
        return self.frames[0].t if self.frames else 0.0

    @property
    def duration_s(self) -> float:
        return self.frames[-1].t - self.frames[0].t if len(self.frames) > 1 else 0.0

    def counts_by_id(self) -> dict[int, int]:
        out: dict[int, int] = {}
        for f in self.frames:
            out[f.can_id] = out.get(f.can_id, 0) + 1
        return out

    def counts_by_name(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for f in self.frames:
            key = f.name or "UNKNOWN"
            out[key] = out.get(key, 0) + 1
        return out

    def unknown_ids(self) -> dict[int, int]:
        return {i: n for i, n in self.counts_by_id().items() if i not in SPECS_BY_ID}

    def e2e_summary(self) -> dict[str, dict[str, int]]:
        """Per message name: frame count per E2E status (only statuses that occurred)."""
        out: dict[str, dict[str, int]] = {}
        for f in self.frames:
            key = f.name or "UNKNOWN"
            row = out.setdefault(key, {})
            row[f.status.value] = row.get(f.status.value, 0) + 1
        return out

    def rate_hz(self, name: str, t_from: float | None = None, t_to: float | None = None) -> float:
        """Mean frame rate of one message between two log times [Hz]."""
        ts = [f.t for f in self.frames if f.name == name
              and (t_from is None or f.t >= t_from) and (t_to is None or f.t <= t_to)]
        if len(ts) < 2:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])

    # ------------------------------------------------------------------ signals
    def of(self, name: str, usable_only: bool = True) -> list[Frame]:
        return [f for f in self.frames if f.name == name and f.values is not None
                and (not usable_only or f.status.usable)]

    def series(self, name: str, signal: str, usable_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(log times [s], values) of one signal over the frames that passed E2E."""
        rows = self.of(name, usable_only)
        return (np.array([f.t for f in rows], float), np.array([f.values[signal] for f in rows], float))

    def last(self, name: str, before: float | None = None) -> dict | None:
        for f in reversed(self.frames):
            if f.name == name and f.values is not None and f.status.usable and (before is None or f.t <= before):
                return f.values
        return None

    # ------------------------------------------------------------------ the ECU
    def ecu_timeline(self) -> list[StateChange]:
        """Each ECU state change with its reason, as ECU_STATUS (10 Hz) reported it."""
        out: list[StateChange] = []
        for f in self.of("ECU_STATUS"):
            state = ECU_STATE.get(int(f.values["STATE"]), str(int(f.values["STATE"])))
            reason = ECU_REASON.get(int(f.values["REASON"]), str(int(f.values["REASON"])))
            if not out or out[-1].state != state or out[-1].reason != reason:
                out.append(StateChange(f.t, state, reason))
        return out

    def first_state(self, state: str, after: float = float("-inf")) -> StateChange | None:
        for change in self.ecu_timeline():
            if change.state == state and change.t >= after:
                return change
        return None

    def first_vehicle_fault_after(self, t: float) -> Frame | None:
        """First VEHICLE_STATE with FAULT=1 (set in SAFE_STOP and FAULT) at or after log time t.

        VEHICLE_STATE goes out every ECU control period (10 ms), so it shows a transition to
        SAFE_STOP ten times sooner than ECU_STATUS does.
        """
        for f in self.of("VEHICLE_STATE"):
            if f.t >= t and f.values["FAULT"] == 1:
                return f
        return None

    def fault_intervals(self, t_from: float = float("-inf")) -> list[tuple[float, float | None]]:
        """(start, end) log times of each run of VEHICLE_STATE FAULT=1 (SAFE_STOP or FAULT) from
        t_from on; end is the first FAULT=0 frame after it, None when the run lasts to the end.

        At 100 Hz this catches a safe stop that RESUMED before a 10 Hz ECU_STATUS showed it.
        """
        out: list[tuple[float, float | None]] = []
        start = None
        for f in self.of("VEHICLE_STATE"):
            if f.t < t_from:
                continue
            if f.values["FAULT"] == 1 and start is None:
                start = f.t
            elif f.values["FAULT"] == 0 and start is not None:
                out.append((start, f.t))
                start = None
        if start is not None:
            out.append((start, None))
        return out

    def ecu_periods_between(self, t_from: float, t_to: float) -> int:
        """VEHICLE_STATE frames sent in (t_from, t_to]: elapsed ECU control periods (10 ms each).

        The ECU sends one VEHICLE_STATE per control period, so this counts time on the ECU's own
        clock, which a busy host delays but does not stretch (a late ECU catches up in a burst).
        """
        return sum(1 for f in self.frames if f.name == "VEHICLE_STATE" and t_from < f.t <= t_to)

    def ecu_diag_final(self) -> dict | None:
        return self.last("ECU_DIAG")

    def limiter_summary(self) -> dict:
        """Final saturating clamp counts from ECU_STATUS and diagnostics from ECU_DIAG."""
        status = self.last("ECU_STATUS") or {}
        diag = self.last("ECU_DIAG") or {}
        clamps = {k: int(v) for k, v in status.items() if k.endswith("_CLAMPS")}
        counts = {k: int(v) for k, v in diag.items() if k.endswith("_COUNT")}
        return {"clamps": clamps, "diag": counts}

    # ------------------------------------------------------------------ vehicle motion
    def kinematics(self, t_from: float | None = None, t_to: float | None = None) -> dict[str, np.ndarray]:
        """Measured motion at 100 Hz from VEHICLE_STATE and VEHICLE_DYNAMICS.

        jerk is the finite difference of the measured ACCEL between consecutive frames [m/s^3];
        times are log times, so a frame delayed by the host shows as a spike. Use `jerk_ecu`,
        differenced on the ECU's 10 ms period, for limits the ECU itself guarantees.
        """
        def window(t, *arrays):
            keep = np.ones(len(t), bool)
            if t_from is not None:
                keep &= t >= t_from
            if t_to is not None:
                keep &= t <= t_to
            return (t[keep], *(a[keep] for a in arrays))

        t, v = self.series("VEHICLE_STATE", "SPEED")
        _, a = self.series("VEHICLE_STATE", "ACCEL")
        t, v, a = window(t, v, a)
        td, yaw = self.series("VEHICLE_DYNAMICS", "YAW_RATE")
        _, lat = self.series("VEHICLE_DYNAMICS", "LAT_ACCEL")
        td, yaw, lat = window(td, yaw, lat)
        ecu_period = SPECS["VEHICLE_STATE"].cycle_time_s
        jerk_ecu = np.diff(a) / ecu_period if len(a) > 1 else np.zeros(0)
        return {"t": t, "speed": v, "accel": a, "jerk_ecu": jerk_ecu,
                "t_dyn": td, "yaw_rate": yaw, "lat_accel": lat}

    def ego_path(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, x, y, heading) of the ego from EGO_POSE (50 Hz), map frame [s, m, m, rad]."""
        t, x = self.series("EGO_POSE", "X")
        _, y = self.series("EGO_POSE", "Y")
        _, h = self.series("EGO_POSE", "HEADING")
        return t, x, y, h

    def comfort(self, t_from: float | None = None, t_to: float | None = None) -> ComfortResult:
        """nuPlan's comfort check on the measured ego motion, resampled to 10 Hz.

        Speed comes from VEHICLE_STATE, heading from EGO_POSE; both are interpolated onto a 10 Hz
        grid of log time and filtered with nuPlan's Savitzky-Golay windows (order 2; accel 8,
        jerk 15, yaw 5 samples), as the world's scorer does on its own ground truth.
        """
        tv, v = self.series("VEHICLE_STATE", "SPEED")
        tp, _, _, h = self.ego_path()
        lo = max(tv[0] if len(tv) else 0.0, tp[0] if len(tp) else 0.0, t_from if t_from is not None else -np.inf)
        hi = min(tv[-1] if len(tv) else 0.0, tp[-1] if len(tp) else 0.0, t_to if t_to is not None else np.inf)
        if len(tv) < 2 or len(tp) < 2 or hi - lo < 5 * COMFORT_DT:
            return ComfortResult(False, {"enough_data": False}, {}, 0)
        grid = np.arange(lo, hi, COMFORT_DT)
        vs = np.interp(grid, tv, v)
        hs = np.interp(grid, tp, np.unwrap(h))
        lon = _sg(vs, _SG_WINDOW["accel"], 1)
        yaw = _sg(hs, _SG_WINDOW["yaw"], 1)
        yaw_acc = _sg(hs, _SG_WINDOW["yaw"], 2)
        lat = vs * yaw
        lon_jerk = _sg(vs, _SG_WINDOW["jerk"], 2)
        lat_jerk = _sg(lat, _SG_WINDOW["jerk"], 1)
        jerk = np.hypot(lon_jerk, lat_jerk)
        b = COMFORT_BOUNDS
        worst = {"lon_accel_min": float(lon.min()), "lon_accel_max": float(lon.max()),
                 "lat_accel": float(np.abs(lat).max()), "jerk": float(np.abs(jerk).max()),
                 "lon_jerk": float(np.abs(lon_jerk).max()), "yaw_rate": float(np.abs(yaw).max()),
                 "yaw_accel": float(np.abs(yaw_acc).max())}
        checks = {"lon_accel": b["lon_accel_min"] <= worst["lon_accel_min"] and worst["lon_accel_max"] <= b["lon_accel_max"],
                  "lat_accel": worst["lat_accel"] < b["lat_accel"], "jerk": worst["jerk"] < b["jerk"],
                  "lon_jerk": worst["lon_jerk"] < b["lon_jerk"], "yaw_rate": worst["yaw_rate"] < b["yaw_rate"],
                  "yaw_accel": worst["yaw_accel"] < b["yaw_accel"]}
        return ComfortResult(all(checks.values()), checks, worst, len(grid))

    # ------------------------------------------------------------------ summary for reports
    def summary(self) -> dict:
        timeline = self.ecu_timeline()
        return {
            "frames": len(self.frames),
            "duration_s": round(self.duration_s, 3),
            "counts": self.counts_by_name(),
            "unknown_ids": {f"0x{i:03X}": n for i, n in sorted(self.unknown_ids().items())},
            "e2e": self.e2e_summary(),
            "ecu_timeline": [{"t_s": round(c.t - self.t0, 3), "state": c.state, "reason": c.reason}
                             for c in timeline],
            "limiter": self.limiter_summary(),
        }


SPECS_BY_ID = {spec.frame_id: spec for spec in SPECS.values()}


def _sg(x: np.ndarray, window: int, deriv: int) -> np.ndarray:
    n = len(x)
    w = min(window, n if n % 2 == 1 else n - 1)  # nuPlan's (even) windows, shortened for short runs
    if w <= 2:
        out = np.gradient(x, COMFORT_DT)
        return out if deriv == 1 else np.gradient(out, COMFORT_DT)
    return savgol_filter(x, window_length=w, polyorder=min(2, w - 1), deriv=deriv, delta=COMFORT_DT, mode="interp")
