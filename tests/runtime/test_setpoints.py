"""PLANNER_PATH: the executed trajectory's curvature ahead, the path the ECU's safe stop follows."""
import numpy as np
import pytest

from lap_vehicle.bus import Decoder
from lap_vehicle.runtime.setpoints import PlannerStatus, SetpointStream, fallback_path
from lap_vehicle.runtime.smoothing import SmoothedTrajectory
from lap_vehicle.runtime.timing import FakeClock


def trajectory(speed: float, arc_from_m: float, kappa: float = 0.02, start_time: float = 0.0,
               horizon_s: float = 8.0) -> SmoothedTrajectory:
    """Constant speed [m/s]: straight, then an arc of curvature `kappa` [1/m] from `arc_from_m` on."""
    t = np.arange(0.0, horizon_s + 1e-9, 0.05)
    s = speed * t
    k = np.where(s >= arc_from_m, kappa, 0.0)
    heading = kappa * np.maximum(s - arc_from_m, 0.0)  # [rad] the arc's, exactly
    zeros = np.zeros_like(t)
    return SmoothedTrajectory(t=t, s=s, v=np.full_like(t, speed), a=zeros, kappa=k, kappa_rate=zeros,
                              x=s, y=zeros, heading=heading, start_time=start_time)


def test_segments_cover_the_ecu_stop_from_the_speed_now_with_their_mean_curvature():
    traj = trajectory(13.0, arc_from_m=25.0, start_time=100.0)
    path = fallback_path(traj, now=101.0)  # 1 s in: 13 m driven, the arc 12 m ahead
    # the ECU's stop from 13 m/s: 28.2 m at -3 m/s^2 + 9.8 m while the brake builds + 2 m, in 4 segments
    assert path["KNOT_SPACING"] == 10.0
    # segments 13-23, 23-33 (8 of its 10 m in the arc), 33-43, 43-53 m
    assert [path[f"CURVATURE_{i}"] for i in range(1, 5)] == pytest.approx([0.0, 0.016, 0.02, 0.02], abs=1e-9)


def test_an_s_bend_inside_one_segment_keeps_its_heading():
    traj = trajectory(13.0, arc_from_m=0.0, kappa=0.0)
    s = traj.s
    bend = (s > 2.0) & (s < 6.0)
    traj.kappa[:] = np.where(bend & (s < 4.0), 0.02, np.where(bend, -0.02, 0.0))  # left, then right
    traj.heading[:] = np.concatenate([[0.0], np.cumsum(traj.kappa[:-1] * np.diff(s))])
    path = fallback_path(traj, now=0.0)
    # the curvature at the knot (10 m) is 0, and so is the bend's net heading change: straight on
    assert abs(path["CURVATURE_1"]) < 1e-3


def test_spacing_follows_speed_within_the_signal_range():
    assert fallback_path(trajectory(0.0, 0.0), now=0.0)["KNOT_SPACING"] == 0.5  # standing: 2 m ahead
    assert fallback_path(trajectory(40.0, 0.0), now=0.0)["KNOT_SPACING"] == 31.5  # the DBC's maximum


def test_past_the_trajectory_end_its_last_heading_holds():
    traj = trajectory(20.0, arc_from_m=100.0, horizon_s=6.0)  # ends 120 m on, in the arc
    path = fallback_path(traj, now=5.9)  # 118 m: the trajectory ends 2 m into the first segment
    assert all(path[f"CURVATURE_{i}"] == pytest.approx(0.0, abs=1e-9) for i in range(2, 5))
    assert path["CURVATURE_1"] == pytest.approx(0.02 * 2.0 / path["KNOT_SPACING"], abs=1e-3)


def test_no_trajectory_is_no_path():
    assert fallback_path(None, now=0.0)["KNOT_SPACING"] == 0.0


class RecordingBus:
    def __init__(self):
        self.sent = []

    def send(self, msg):
        self.sent.append(msg)


def test_the_stream_sends_the_path_with_every_heartbeat_and_none_while_not_engaged():
    clock, bus = FakeClock(), RecordingBus()
    stream = SetpointStream(bus=bus, clock=clock)
    stream.update(trajectory(13.0, arc_from_m=25.0, start_time=clock.now()), PlannerStatus())
    stream.tick()  # the first tick carries a heartbeat
    stream.update(trajectory(13.0, arc_from_m=25.0, start_time=clock.now()), PlannerStatus(engage_request=True))
    for _ in range(10):  # 200 ms: two heartbeats more
        clock.advance(0.02)
        stream.tick()
    decoder = Decoder()
    paths = [decoder.decode_message(m).values for m in bus.sent if m.arbitration_id == 0x102]
    assert len(paths) == 3 == stream.sent_paths
    assert paths[0]["KNOT_SPACING"] == 0.0  # not requesting control: no path to follow
    # 100 ms into the trajectory, 1.3 m driven: segments end at 11.3, 21.3, 31.3 and 41.3 m, the arc from 25 m
    assert paths[1]["KNOT_SPACING"] == 10.0
    assert [paths[1][f"CURVATURE_{i}"] for i in range(1, 5)] == pytest.approx([0.0, 0.0, 0.0126, 0.02], abs=2e-4)


def test_the_stream_records_its_own_send_lateness_and_period_error():
    clock = FakeClock(10.0)
    stream = SetpointStream(bus=None, clock=clock)
    for deadline, sent_at in ((10.00, 10.0001), (10.02, 10.0233), (10.04, 10.0401), (10.10, 10.1002)):
        clock.sleep_until(sent_at)
        stream.tick(deadline)
    stream.tick()  # a lock-step caller passes no deadline: nothing recorded
    # late 0.1, 3.3, 0.1, 0.2 ms; periods 23.2 and 16.8 ms (errors 3.2 each); the 60 ms gap of a
    # skipped tick is not a period error, as in the bus log's figure
    assert stream.send_late.n == 4 and stream.send_period_error.n == 2
    assert stream.send_late.max_s == pytest.approx(3.3e-3)
    assert stream.send_period_error.percentile_s(50) == pytest.approx(3.2e-3, abs=stream.send_period_error.bin_s)
    report = stream.send_late.to_dict()
    assert report["n"] == 4 and report["max_ms"] == pytest.approx(3.3)
