"""Drive the ECU core (C) through ctypes with the fake HAL and the fake clock.

`Ecu` owns one core instance in a ctypes buffer; `PlannerSim` plays the planner: an E2E
protected command stream at 50 Hz and a heartbeat at 10 Hz, built from the DBC by name.
Set LAP_ECU_SANITIZE=1 to load the ASan/UBSan build of the same library.
"""
from __future__ import annotations

import ctypes
import os
import subprocess
from dataclasses import dataclass, field

from firmware_sim.ecu import build, frames



def _choices(message: str, signal: str) -> dict[str, int]:
    sig = frames.db().get_message_by_name(message).get_signal_by_name(signal)
    return {str(name): int(value) for value, name in sig.choices.items()}


STATE = _choices("ECU_STATUS", "STATE")    # value tables from the DBC, never retyped
REASON = _choices("ECU_STATUS", "REASON")
PERIOD_MS = 10
CMD_ID = frames.db().get_message_by_name("PLANNER_COMMAND").frame_id
HB_ID = frames.db().get_message_by_name("PLANNER_STATUS").frame_id
PATH_ID = frames.db().get_message_by_name("PLANNER_PATH").frame_id


class Config(ctypes.Structure):
    _fields_ = [(n, ctypes.c_double) for n in
                ("x", "y", "heading", "speed", "curvature", "tx_drop_share", "tx_corrupt_share", "tx_delay_s", "fault_start_s")] + \
               [(n, ctypes.c_uint32) for n in ("tx_freeze_counter", "tx_silent", "seed", "reserved")]


COUNTER_NAMES = ("rx_ok", "bad_crc", "repeated", "wrong_sequence", "bad_length", "unknown_id", "foreign_id",
                 "implausible", "conflict_events", "timeouts", "accel_clamps", "jerk_clamps", "curvature_clamps",
                 "curvature_rate_clamps", "lat_accel_clamps", "tx_frames", "tx_dropped", "tx_errors", "tx_overflow",
                 "overruns", "cycles", "resumes", "path_stops")


class Counters(ctypes.Structure):
    _fields_ = [(n, ctypes.c_uint32) for n in COUNTER_NAMES]


class Snapshot(ctypes.Structure):
    _fields_ = [("now_us", ctypes.c_uint64), ("state", ctypes.c_uint32), ("reason", ctypes.c_uint32)] + \
               [(n, ctypes.c_double) for n in ("accel_request", "curvature_request", "x", "y", "heading", "speed",
                                               "accel", "curvature")] + \
               [(n, ctypes.c_uint32) for n in ("cmd_e2e_errors", "hb_e2e_errors", "cmd_fresh", "hb_fresh", "path_fresh",
                                               "stop_follows_path")] + \
               [("odometer", ctypes.c_double)]


def sanitized() -> bool:
    return os.environ.get("LAP_ECU_SANITIZE", "") not in ("", "0")


def asan_env() -> dict:
    env = dict(os.environ)
    runtime = subprocess.run(["gcc", "-print-file-name=libasan.so"], capture_output=True, text=True,
                             check=True).stdout.strip()
    env["LD_PRELOAD"] = runtime
    env["LAP_ECU_SANITIZE"] = "1"
    # CPython keeps allocations until exit by design: leak reports would be noise, not findings.
    env.setdefault("ASAN_OPTIONS", "detect_leaks=0:abort_on_error=1")
    env.setdefault("UBSAN_OPTIONS", "print_stacktrace=1:halt_on_error=1")
    return env


_LIB = None


def lib() -> ctypes.CDLL:
    global _LIB
    if _LIB is None:
        path = build.ensure("asan" if sanitized() else "lib")
        so = ctypes.CDLL(str(path))
        u32, u64, p = ctypes.c_uint32, ctypes.c_uint64, ctypes.c_void_p
        so.hal_fake_reset.restype = p
        so.hal_fake_reset.argtypes = [u64]
        so.hal_fake_now.restype = u64
        so.hal_fake_push_rx.argtypes = [u32, u32, u32, ctypes.c_char_p]
        so.hal_fake_pop_tx.argtypes = [ctypes.POINTER(u32), ctypes.POINTER(u32), ctypes.c_char_p,
                                       ctypes.POINTER(u64)]
        so.hal_fake_tx_pending.restype = u32
        so.hal_fake_set_send_fails.argtypes = [u32]
        so.hal_fake_set_now.argtypes = [u64]
        so.ecu_init.argtypes = [p, ctypes.POINTER(Config), p]
        so.ecu_rx.argtypes = [p, p, u64]
        so.ecu_step.argtypes = [p, u64]
        so.ecu_run_until.argtypes = [p, u64]
        so.ecu_get_snapshot.argtypes = [p, ctypes.POINTER(Snapshot)]
        so.ecu_get_counters.argtypes = [p, ctypes.POINTER(Counters)]
        for name in ("ecu_sizeof", "ecu_config_sizeof", "ecu_snapshot_sizeof", "ecu_counters_sizeof"):
            getattr(so, name).restype = u32
        so.e2e_crc8.restype = ctypes.c_uint8
        so.e2e_crc8.argtypes = [ctypes.c_uint16, ctypes.c_char_p, ctypes.c_size_t]
        assert so.ecu_config_sizeof() == ctypes.sizeof(Config)
        assert so.ecu_snapshot_sizeof() == ctypes.sizeof(Snapshot)
        assert so.ecu_counters_sizeof() == ctypes.sizeof(Counters)
        _LIB = so
    return _LIB


@dataclass
class TxFrame:
    frame_id: int
    data: bytes
    t_us: int

    @property
    def name(self) -> str:
        return frames.db().get_message_by_frame_id(self.frame_id).name

    def decode(self) -> dict:
        return frames.decode(self.frame_id, self.data)[1]


class Ecu:
    """One ECU core on the fake bus. Time only advances through run_ms()."""

    def __init__(self, **config):
        self.lib = lib()
        self.hal = self.lib.hal_fake_reset(0)
        self.buf = ctypes.create_string_buffer(self.lib.ecu_sizeof())
        cfg = Config(**{"seed": 1, **config})
        self.lib.ecu_init(self.buf, ctypes.byref(cfg), self.hal)
        self.tx: list[TxFrame] = []

    @property
    def now_ms(self) -> float:
        return self.lib.hal_fake_now() / 1000.0

    def push(self, frame_id: int, data: bytes, flags: int = 0, dlc: int | None = None) -> None:
        dlc = len(data) if dlc is None else dlc
        assert self.lib.hal_fake_push_rx(frame_id, flags, dlc, bytes(data).ljust(8, b"\0")) == 0

    def run_ms(self, ms: float) -> None:
        target = self.lib.hal_fake_now() + int(round(ms * 1000))
        assert self.lib.ecu_run_until(self.buf, target) == 0
        self._drain()

    def _drain(self) -> None:
        fid, dlc, t = ctypes.c_uint32(), ctypes.c_uint32(), ctypes.c_uint64()
        data = ctypes.create_string_buffer(8)
        while self.lib.hal_fake_pop_tx(ctypes.byref(fid), ctypes.byref(dlc), data, ctypes.byref(t)) == 0:
            self.tx.append(TxFrame(fid.value, data.raw[:dlc.value], t.value))

    def snapshot(self) -> Snapshot:
        s = Snapshot()
        self.lib.ecu_get_snapshot(self.buf, ctypes.byref(s))
        return s

    def counters(self) -> Counters:
        c = Counters()
        self.lib.ecu_get_counters(self.buf, ctypes.byref(c))
        return c

    @property
    def state(self) -> int:
        return self.snapshot().state

    @property
    def reason(self) -> int:
        return self.snapshot().reason

    def take_tx(self, name: str | None = None) -> list[TxFrame]:
        out = [f for f in self.tx if name is None or f.name == name]
        self.tx = [f for f in self.tx if not (name is None or f.name == name)]
        return out


DRIVE = {"ENGAGE_REQUEST": 1, "MODE": 1, "TARGET_ACCEL": 0.0, "TARGET_CURVATURE": 0.0}


@dataclass
class PlannerSim:
    """Planner side of the bus: command at 50 Hz, heartbeat at 10 Hz, with alive counters."""

    ecu: Ecu
    command: dict = field(default_factory=lambda: dict(DRIVE))
    heartbeat: dict = field(default_factory=lambda: {"STATE": 2})
    path: dict | None = None  # PLANNER_PATH signals, sent with every heartbeat; None: no path frames
    send_command: bool = True
    send_heartbeat: bool = True
    lose_commands: bool = False  # commands are produced (counter advances) but lost on the way
    cmd_counter: int = 0
    hb_counter: int = 0
    path_counter: int = 0
    tick: int = 0

    def send_cmd_now(self, corrupt_crc: bool = False, counter: int | None = None, **signals) -> None:
        c = self.cmd_counter if counter is None else counter
        self.ecu.push(CMD_ID, frames.encode("PLANNER_COMMAND", {**self.command, **signals}, c, corrupt_crc))
        if counter is None:
            self.cmd_counter = (self.cmd_counter + 1) % 16

    def send_hb_now(self, **signals) -> None:
        self.ecu.push(HB_ID, frames.encode("PLANNER_STATUS", {**self.heartbeat, **signals}, self.hb_counter))
        self.hb_counter = (self.hb_counter + 1) % 16

    def send_path_now(self, corrupt_crc: bool = False, **signals) -> None:
        self.ecu.push(PATH_ID, frames.encode("PLANNER_PATH", {**(self.path or {}), **signals}, self.path_counter,
                                             corrupt_crc))
        self.path_counter = (self.path_counter + 1) % 16

    def run_ms(self, ms: int) -> None:
        """Advance in 10 ms ticks, sending what is due at the start of each tick."""
        for _ in range(int(ms) // PERIOD_MS):
            if self.send_heartbeat and self.tick % 10 == 0:
                self.send_hb_now()
                if self.path is not None:
                    self.send_path_now()
            if self.send_command and self.tick % 2 == 0:
                if self.lose_commands:
                    self.cmd_counter = (self.cmd_counter + 1) % 16
                else:
                    self.send_cmd_now()
            self.ecu.run_ms(PERIOD_MS)
            self.tick += 1

    def engage(self, **command) -> None:
        self.command.update(command)
        self.run_ms(200)
        assert self.ecu.state == STATE["ENGAGED"], (self.ecu.state, self.ecu.reason)
