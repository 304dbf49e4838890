"""Record every frame on a bus to a candump-format `.log` file (python-can's Logger).

The file is what `candump -l` writes, so `cantools decode can_dbc/lap_vehicle.dbc < bus.log`,
`canplayer` and python-can's LogReader all read it. Frames are received on python-can's Notifier
thread, never inside a control loop.
"""
from __future__ import annotations

import threading
from pathlib import Path

import can


class _Counter(can.Listener):
    def __init__(self):
        self.count = 0
        self.by_id: dict[int, int] = {}
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.count += 1
            self.by_id[msg.arbitration_id] = self.by_id.get(msg.arbitration_id, 0) + 1


class BusRecorder:
    """Logs all frames of `bus` to `path` until `stop()`; `count` says how many."""

    def __init__(self, bus: can.BusABC, path: str | Path, extra_listeners=()):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = can.Logger(str(self.path))
        self._counter = _Counter()
        self._notifier = can.Notifier(bus, [self._writer, self._counter, *extra_listeners],
                                      timeout=0.1)

    @property
    def count(self) -> int:
        return self._counter.count

    @property
    def count_by_id(self) -> dict[int, int]:
        return dict(self._counter.by_id)

    def stop(self) -> None:
        """Stop receiving and flush the file."""
        self._notifier.stop()
        self._writer.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
