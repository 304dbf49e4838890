"""DeadlineScheduler: absolute deadlines (no drift from work time), overruns skipped and counted,
and a lead that wakes early for the same deadlines (the timed transmit's encode-ahead)."""
import pytest

from lap_vehicle.runtime.timing import DeadlineScheduler, FakeClock


def test_deadlines_stay_on_the_grid_whatever_the_work_takes():
    clock = FakeClock(100.0)
    scheduler = DeadlineScheduler(0.02, clock)
    deadlines = []
    for work_s in (0.001, 0.015, 0.0, 0.019):
        tick = scheduler.wait()
        deadlines.append(tick.deadline)
        assert clock.now() == pytest.approx(tick.deadline)
        clock.advance(work_s)
    assert deadlines == pytest.approx([100.0, 100.02, 100.04, 100.06])


def test_an_overrun_skips_to_the_next_future_deadline_and_counts_the_skipped_ones():
    clock = FakeClock(100.0)
    scheduler = DeadlineScheduler(0.02, clock)
    scheduler.wait()
    clock.advance(0.065)  # work past the deadlines at 100.02, .04 and .06
    tick = scheduler.wait()
    assert tick.skipped == 2 and scheduler.skipped_total == 2
    assert tick.deadline == pytest.approx(100.06)  # the one 5 ms ago: still within a period, run late
    assert tick.lag == pytest.approx(0.005)


def test_a_lead_wakes_that_much_before_each_deadline_and_reports_the_same_deadlines():
    clock = FakeClock(100.0)
    scheduler = DeadlineScheduler(0.02, clock, start=100.02)
    woke, deadlines = [], []
    for _ in range(3):
        tick = scheduler.wait(lead=0.003)
        woke.append(clock.now())
        deadlines.append(tick.deadline)
        assert tick.lag == 0.0
    assert deadlines == pytest.approx([100.02, 100.04, 100.06])
    assert woke == pytest.approx([100.017, 100.037, 100.057])
