"""The scheduler readings behind the watchdog's wait attribution (timing.ThreadTimesReader,
HostStealReader, thread_cpu_report): parsed from files in the kernel's formats, and on Linux
against the real /proc."""
import math
import os
import threading

import pytest

from lap_vehicle.runtime.timing import HostStealReader, ThreadTimes, ThreadTimesReader, thread_cpu_report

linux_only = pytest.mark.skipif(not os.path.exists("/proc/thread-self/schedstat"),
                                reason="needs Linux /proc/thread-self/schedstat")


def test_schedstat_fields_become_queued_seconds_and_slices(tmp_path):
    path = tmp_path / "schedstat"
    path.write_text("349499020 54513000 51\n")  # run ns, run-queue ns, slices
    reader = ThreadTimesReader(str(path))
    first = reader()
    assert (first.queued, first.slices) == (pytest.approx(0.054513), 51.0)
    path.write_text("359499020 64513000 60\n")  # the same descriptor reads the new contents
    later = reader().since(first)
    assert (later.queued, later.slices) == (pytest.approx(0.010), 9.0)
    assert later.cpu >= 0.0  # the CPU time is the thread's own clock, not the file's
    reader.close()


def test_without_schedstat_only_the_cpu_time_is_read(tmp_path):
    times = ThreadTimesReader(str(tmp_path / "missing"))()
    assert math.isfinite(times.cpu) and math.isnan(times.queued) and math.isnan(times.slices)
    (tmp_path / "odd").write_text("not numbers\n")
    assert math.isnan(ThreadTimesReader(str(tmp_path / "odd"))().queued)


def test_steal_sums_the_named_cpus_in_user_hz_ticks(tmp_path):
    stat = tmp_path / "stat"
    stat.write_text("cpu  2310320 78708 183541 2547923 19420 0 21264 4456 0 0\n"
                    "cpu0 957640 48384 86458 1471807 3719 0 12573 2232 0 0\n"
                    "cpu1 1352680 30323 97083 1076116 15700 0 8690 2223 0 0\n"
                    "intr 1 2 3\n")
    tick = 1.0 / os.sysconf("SC_CLK_TCK")
    assert HostStealReader({1}, str(stat))() == pytest.approx(2223 * tick)
    assert HostStealReader({0, 1}, str(stat))() == pytest.approx((2232 + 2223) * tick)
    assert math.isnan(HostStealReader(set(), str(stat))())  # an unpinned thread: no CPU to read
    assert math.isnan(HostStealReader({0}, str(tmp_path / "missing"))())


@linux_only
def test_on_linux_a_sleep_is_neither_cpu_time_nor_queueing_and_a_wake_up_is_a_slice():
    import time

    reader = ThreadTimesReader()
    before = reader()
    time.sleep(0.05)
    spent = reader().since(before)
    assert spent.cpu < 0.04 and spent.queued < 0.04 and spent.slices >= 1


@linux_only
def test_the_reader_follows_the_thread_that_first_read_it():
    """Opened on one thread, read from another, it still reads the first: the loop's reader is
    the planning thread's even when a report reads it."""
    reader = ThreadTimesReader()
    before = reader()
    seen = {}
    worker = threading.Thread(target=lambda: seen.update(times=reader()))
    worker.start()
    worker.join()
    after = reader()
    assert before.slices > 1 and before.slices <= seen["times"].slices <= after.slices


@linux_only
def test_every_thread_of_the_process_is_reported_by_name():
    done = threading.Event()
    worker = threading.Thread(target=done.wait, name="bus-receive-test")
    worker.start()
    try:
        report = thread_cpu_report()
    finally:
        done.set()
        worker.join()
    assert {"MainThread", "bus-receive-test"} <= set(report)
    assert report["MainThread"]["cpu_s"] > 0 and set(report["bus-receive-test"]) == {"cpu_s", "queued_s", "slices"}


def test_since_subtracts_field_by_field():
    assert ThreadTimes(3.0, 2.0, 10).since(ThreadTimes(1.0, 0.5, 4)) == ThreadTimes(2.0, 1.5, 6)
