"""The lock-step master of `lap-rig --fast`: one simulated clock for planner, ECU and world.

Planner, ECU and world stay separate processes that share only the bus; the master drives their
clocks through their stdin/stdout (clock control only, never data). Per 20 ms tick k, T = k * 20 ms:

    1. hub barrier            every frame sent so far (the world's object list for pose k-1, the
                              ECU's frames of the last step) is in every receiver's socket
    2. lap-vehicle  `tick T`  -> `done T`: it drained the bus at T, ran its 20 ms setpoint tick
                              and, every 5th tick, its 100 ms planning step, and sent its frames
    3. hub barrier            the planner's PLANNER_COMMAND / PLANNER_STATUS are in the ECU's socket
    4. lap-ecu      `step 2`  -> `t_us=... state=...`: two 10 ms periods from T; the first one sends
                              EGO_POSE (50 Hz), so every step carries exactly one pose
    5. lap-sim run  (--ack)   -> `pose k t_us=T frames=N last=L`: the world reacted to that pose
                              and sent its frames; last=1: the scenario ends with this pose

until the world ends the scenario (last=1, then it exits), a child exits or stops answering (a crash), the
rig's wall-clock limit passes (timeout) or a stop is requested (Ctrl-C, SIGTERM). Every process
sees the same frames at the same simulated instants in every run, so a run is reproducible, and
it runs as fast as the three processes compute.

On SocketCAN (`--can vcan0`) the kernel delivers each frame to every socket during send(), so
the barriers are skipped (`Bench.sync` returns at once); that path is not tested on this machine.

`barrier(t_us)` replaces the hub barrier where the rig has more than one bus segment (a gateway
between two hubs, as in the HIL fault tests): it must return once every frame sent so far has
crossed the gateway and reached every receiver (t_us: the tick's simulated time). It is then also called after the ECU's step
(4.), because the world may sit behind the gateway and waits for the step's EGO_POSE.
"""
from __future__ import annotations

import re
import signal
import threading
import time
from dataclasses import dataclass

from .bench import Bench
from .supervisor import Child, ChildGone

TICK_US = 20_000  # one EGO_POSE cycle, one setpoint tick
ECU_STEPS_PER_TICK = 2  # the ECU's 10 ms periods
ANSWER_TIMEOUT_S = 120.0  # [s] one answer (a planning step on a loaded 2-core machine takes < 2 s)

_DONE = re.compile(r"^done (\d+)")
_ECU_LINE = re.compile(r"^t_us=(\d+) state=(\w+)")
_POSE = re.compile(r"^pose (\d+) t_us=(\d+) frames=(\d+) last=([01])")


class Stopped(Exception):
    """A stop was requested while the master waited."""


@dataclass
class LockstepResult:
    outcome: str  # completed / world failed / crash / timeout / interrupted
    detail: str
    ticks: int
    simulated_s: float
    ecu_state: str | None


class LockstepMaster:
    def __init__(self, bench: Bench, vehicle: Child, ecu: Child, world: Child, stop: threading.Event | None = None,
                 limit_s: float = float("inf"), answer_timeout_s: float = ANSWER_TIMEOUT_S, barrier=None):
        self.bench, self.vehicle, self.ecu, self.world = bench, vehicle, ecu, world
        self.barrier = barrier or (lambda _t_us: bench.sync())
        self.barrier_after_ecu = barrier is not None
        self.stop = stop or threading.Event()
        self.limit_s = limit_s
        self.answer_timeout_s = answer_timeout_s
        self.tick = 0
        self.world_done = False
        self.ecu_state: str | None = None
        self.vehicle_killed = False  # kill_vehicle(): the rig runs on without a planner
        self._t0 = time.monotonic()

    def _clocked(self) -> tuple[Child, ...]:
        """The children that answer to the clock: the ECU, and the planner unless it was killed."""
        return (self.ecu,) if self.vehicle_killed else (self.vehicle, self.ecu)

    def kill_vehicle(self, signum: int = signal.SIGKILL, timeout_s: float = 10.0) -> None:
        """Fault injection between two ticks: the planner process dies (SIGKILL: none of its exit
        paths run) and the rig goes on without it, ECU and world on the same simulated clock. So a
        test of the ECU's command timeout is the same on a loaded machine as on an idle one."""
        self.bench.group.kill(self.vehicle.name, signum)
        self.vehicle.process.wait(timeout_s)
        self.vehicle_killed = True

    def _alive(self) -> None:
        """Called while waiting: a stop, a crash elsewhere or the wall-clock limit aborts the wait."""
        if self.stop.is_set():
            raise Stopped()
        for child in self._clocked():
            if child.process.poll() is not None:
                raise ChildGone(child, f"{child.name} exited with code {child.process.returncode}")
        if time.monotonic() - self._t0 > self.limit_s:
            raise TimeoutError(f"no end after {self.limit_s:.0f} s")

    def _world_alive(self) -> None:
        self._alive()
        if self.world.process.poll() is not None:
            raise _WorldEnded()

    def step(self) -> None:
        """One 20 ms tick of the whole rig (module doc, 1-5)."""
        t_us = self.tick * TICK_US
        self.barrier(t_us)
        if not self.vehicle_killed:
            self.vehicle.send(f"tick {t_us}")
            m = self.vehicle.expect(_DONE, self.answer_timeout_s, self._world_alive)
            if int(m.group(1)) != t_us:
                raise ChildGone(self.vehicle, f"lap-vehicle answered {m.group(0)!r} to tick {t_us}")
            self.barrier(t_us)
        self.ecu.send(f"step {ECU_STEPS_PER_TICK}")
        m = self.ecu.expect(_ECU_LINE, self.answer_timeout_s, self._world_alive)
        self.ecu_state = m.group(2)
        if self.barrier_after_ecu:
            self.barrier(t_us)
        m = self.world.expect(_POSE, self.answer_timeout_s, self._alive)  # the world may end here
        if int(m.group(1)) != self.tick:
            raise ChildGone(self.world, f"lap-sim run acknowledged {m.group(0)!r}, expected pose {self.tick}")
        self.world_done = m.group(4) == "1"
        self.tick += 1

    def run(self) -> LockstepResult:
        self._t0 = time.monotonic()
        try:
            while not self.world_done:
                if self.world.process.poll() is not None:
                    raise _WorldEnded()
                self._alive()
                self.step()
            return self._world_result()
        except _WorldEnded:
            return self._world_result()
        except ChildGone as exc:
            if exc.child is self.world:
                return self._world_result(str(exc))
            return self._result("crash", str(exc))
        except Stopped:
            return self._result("interrupted", "stop requested")
        except TimeoutError as exc:
            return self._result("timeout", str(exc))

    def _world_result(self, detail: str = "") -> LockstepResult:
        try:
            code = self.world.process.wait(60.0)  # it scores the run and writes its result first
        except Exception:  # noqa: BLE001 - still running after an odd answer: a failure of the world
            return self._result("world failed", detail or "lap-sim run stopped answering")
        self.world.expected_exit = True
        outcome = "completed" if code == 0 else "world failed"
        return self._result(outcome, f"lap-sim run exited with code {code}")

    def _result(self, outcome: str, detail: str) -> LockstepResult:
        return LockstepResult(outcome, detail, self.tick, self.tick * TICK_US / 1e6, self.ecu_state)

    def finish(self, timeout_s: float = 20.0) -> None:
        """`quit` to planner and ECU, so they exit on their own (report, counters) before the bench
        stops what is left."""
        for child in self._clocked():
            if child.process.poll() is None:
                child.expected_exit = True
                try:
                    child.send("quit")
                except ChildGone:
                    pass
                child.close_stdin()
        end = time.monotonic() + timeout_s
        for child in self._clocked():
            try:
                child.process.wait(max(0.1, end - time.monotonic()))
            except Exception:  # noqa: BLE001 - the bench's stop sends SIGTERM, then SIGKILL
                pass


class _WorldEnded(Exception):
    pass
