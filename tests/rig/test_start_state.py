"""Where the rig places the ego: the scenario's start pose, speed and the curvature it drives."""
import math

import pytest

from firmware_sim.rig.cli import MAX_START_CURVATURE, start_curvature
from firmware_sim.world.cli import resolve_scenario


def _bend(scn, curvature):
    """The logged ego driving an arc of `curvature` [1/m] through the start step."""
    ex, k = scn.expert, scn.start_step
    speed = 8.0  # [m/s]
    for j in (k - 1, k, k + 1):
        s = (j - k) * speed * scn.dt
        ex.heading[j] = curvature * s
        ex.x[j] = math.sin(curvature * s) / curvature
        ex.y[j] = (1 - math.cos(curvature * s)) / curvature
        ex.valid[j] = True
    return scn


@pytest.mark.parametrize("curvature", [0.02, -0.05])
def test_the_start_curvature_is_the_logged_heading_change_per_metre(curvature):
    scn = _bend(resolve_scenario("curvy_road-4000000-8"), curvature)
    assert start_curvature(scn) == pytest.approx(curvature, rel=1e-3)


def test_no_log_standing_or_an_implausible_bend_gives_a_bounded_curvature():
    scn = resolve_scenario("curvy_road-4000000-8")
    assert start_curvature(_bend(scn, 1.0)) == MAX_START_CURVATURE  # the ECU's bound
    scn.expert.x[:] = scn.expert.x[scn.start_step]  # standing: the heading change is noise
    scn.expert.y[:] = scn.expert.y[scn.start_step]
    assert start_curvature(scn) == 0.0
    scn.expert = None
    assert start_curvature(scn) == 0.0


def test_a_straight_start_drives_straight():
    assert abs(start_curvature(resolve_scenario("stop_behind_traffic-4000000-8"))) < 1e-6
