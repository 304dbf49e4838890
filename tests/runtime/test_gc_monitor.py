"""GcMonitor: the collector's time per generation and thread, and the per-cycle settle."""
import gc
import threading
import weakref

import pytest

from lap_vehicle.runtime.timing import GcMonitor


class _Node:
    def __init__(self):
        self.me = self  # a reference cycle: only the collector frees it


@pytest.fixture
def monitor():
    monitor = GcMonitor().install()
    yield monitor
    monitor.uninstall()
    gc.unfreeze()  # the settle froze this process's objects: give them back to the collector


def test_collections_are_counted_by_generation_and_thread(monitor):
    gc.collect(0)
    worker = threading.Thread(target=gc.collect, name="collector-test")
    worker.start()
    worker.join()
    assert monitor.count[0] >= 1 and monitor.count[2] >= 1
    assert set(monitor.by_thread) >= {threading.current_thread().name, "collector-test"}
    assert monitor() == pytest.approx(sum(monitor.total_s)) and monitor() > 0
    report = monitor.report()
    assert report["collections"]["gen2"]["n"] == monitor.count[2] and "settle" in report
    monitor.uninstall()
    before = list(monitor.count)
    gc.collect()
    assert monitor.count == before  # uninstalled: no longer called


def test_settle_frees_this_cycles_garbage_and_freezes_what_lives_on(monitor):
    garbage, alive = _Node(), _Node()
    dead = weakref.ref(garbage)
    del garbage
    frozen_before = gc.get_freeze_count()
    monitor.settle()
    assert dead() is None  # collected before the freeze, not frozen with the rest
    assert gc.get_freeze_count() > frozen_before and monitor.settles == 1
    assert monitor.report()["settle"]["n"] == 1 and monitor.settle_max_s >= 0.0
    # a frozen object still goes with its last reference; a frozen cycle that dies is only found
    # by the full collection at exit, which names its type
    ref = weakref.ref(alive)
    del alive
    assert ref() is not None  # its cycle holds it, and no collection looks at frozen objects
    found = monitor.cyclic_garbage()
    assert ref() is None and found["objects"] >= 1
    assert any("_Node" in name for name in found["top_types"]), found
