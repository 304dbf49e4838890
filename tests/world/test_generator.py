"""Generator: every type builds, and the same (type, seed) gives the same scenario."""
import numpy as np
import pytest

from firmware_sim.world.generator import SCENARIO_TYPES, generate
from firmware_sim.world.scenario import scenario_to_dict


def test_at_least_ten_types():
    assert len(SCENARIO_TYPES) >= 10


@pytest.mark.parametrize("stype", SCENARIO_TYPES)
def test_every_type_generates(stype):
    s = generate(stype, 5, duration=1.0)
    assert s.type == stype and s.expert is not None
    assert s.start_step == 20 and s.num_steps == 31
    assert s.route and all(l in s.map.lane_by_id() for l in s.route)
    for a in s.agents:
        assert len(a.x) == s.num_steps


def test_deterministic_by_seed():
    a = scenario_to_dict(generate("crowded_low_speed", 3, duration=1.0))
    b = scenario_to_dict(generate("crowded_low_speed", 3, duration=1.0))
    c = scenario_to_dict(generate("crowded_low_speed", 4, duration=1.0))
    assert a == b
    assert a != c


def test_variety_across_seeds():
    limits, lanes = set(), set()
    for seed in range(6):
        s = generate("follow_lead", seed, duration=0.5)
        limits.add(s.metadata["limit"])
        lanes.add(len(s.map.lanes))
    assert len(limits) > 1 and len(lanes) > 1
