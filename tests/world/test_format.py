"""Scenario format: JSON / JSON.gz round trip and validation errors that name the field."""
import copy
import gzip
import json

import numpy as np
import pytest

from firmware_sim.world.generator import generate
from firmware_sim.world.scenario import ScenarioFormatError, load_scenario, save_scenario, scenario_from_dict, scenario_to_dict


@pytest.fixture(scope="module")
def scn():
    return generate("left_turn", 11, duration=3.0)


def _close(a, b):
    assert a.id == b.id and a.type == b.type and a.num_steps == b.num_steps and a.start_step == b.start_step
    assert a.route == b.route
    assert len(a.map.lanes) == len(b.map.lanes)
    for la, lb in zip(a.map.lanes, b.map.lanes):
        assert la.id == lb.id and la.successors == lb.successors and la.predecessors == lb.predecessors
        assert la.left_neighbor == lb.left_neighbor and la.is_intersection == lb.is_intersection and la.turn == lb.turn
        assert np.allclose(la.centerline, lb.centerline, atol=6e-3)
    assert len(a.agents) == len(b.agents)
    for ta, tb in zip(a.agents, b.agents):
        assert ta.id == tb.id and ta.type == tb.type
        assert np.array_equal(ta.valid, tb.valid)
        assert np.allclose(ta.x, tb.x, atol=6e-4) and np.allclose(ta.heading, tb.heading, atol=6e-5)
    assert np.allclose(a.expert.x, b.expert.x, atol=6e-4)
    for la, lb in zip(a.traffic_lights, b.traffic_lights):
        assert la.lane_id == lb.lane_id and np.array_equal(la.states, lb.states)
    assert a.metadata == b.metadata


@pytest.mark.parametrize("name", ["s.json", "s.json.gz"])
def test_round_trip(tmp_path, scn, name):
    p = save_scenario(scn, tmp_path / name)
    back = load_scenario(p)
    _close(scn, back)
    # a second trip is exact (values are already rounded)
    again = load_scenario(save_scenario(back, tmp_path / ("2" + name)))
    assert scenario_to_dict(again) == scenario_to_dict(back)
    if name.endswith(".gz"):
        with gzip.open(p, "rt") as f:
            assert json.load(f)["format"] == "lap-scenario"


def _err(d, match):
    with pytest.raises(ScenarioFormatError, match=match):
        scenario_from_dict(d)


def test_validation_errors_name_the_field(scn):
    base = scenario_to_dict(scn)
    d = copy.deepcopy(base); del d["route"]; _err(d, r"^route: missing required field")
    d = copy.deepcopy(base); d["agents"][2]["x"] = d["agents"][2]["x"][:-1]; _err(d, r"agents\[2\]\.x: expected \d+ values \(num_steps\), got")
    d = copy.deepcopy(base); d["agents"][1]["valid"][5] = 2; _err(d, r"agents\[1\]\.valid\[5\]: expected 0 or 1")
    d = copy.deepcopy(base); d["agents"][0]["type"] = "truck"; _err(d, r"agents\[0\]\.type: 'truck' not one of")
    d = copy.deepcopy(base); d["agents"][3]["id"] = d["agents"][0]["id"]; _err(d, r"agents\[3\]\.id: duplicate agent id")
    d = copy.deepcopy(base); d["map"]["lanes"][4]["successors"] = [9999]; _err(d, r"map\.lanes\[4\]\.successors\[0\]: unknown lane id 9999")
    d = copy.deepcopy(base); d["map"]["lanes"][0]["centerline"] = [[0, 0]]; _err(d, r"map\.lanes\[0\]\.centerline: expected at least 2 points")
    d = copy.deepcopy(base); d["map"]["lanes"][1]["centerline"][3] = [0, None]; _err(d, r"map\.lanes\[1\]\.centerline")
    d = copy.deepcopy(base); d["map"]["lanes"][2]["speed_limit"] = -3; _err(d, r"map\.lanes\[2\]\.speed_limit: -3 outside")
    d = copy.deepcopy(base); d["traffic_lights"][0]["states"][7] = 9; _err(d, r"traffic_lights\[0\]\.states\[7\]: expected a light state")
    d = copy.deepcopy(base); d["route"][1] = 12345; _err(d, r"route\[1\]: unknown lane id 12345")
    d = copy.deepcopy(base); d["ego"]["speed"] = "fast"; _err(d, r"ego\.speed: expected a finite number")
    d = copy.deepcopy(base); d["format"] = "other"; _err(d, r"^format: expected 'lap-scenario'")
    d = copy.deepcopy(base); d["start_step"] = d["num_steps"]; _err(d, r"^start_step: ")
    d = copy.deepcopy(base); d["static_objects"] = [{"id": 1, "kind": "rock", "x": 0, "y": 0, "heading": 0, "length": 1, "width": 1}]
    _err(d, r"static_objects\[0\]\.kind: 'rock' not one of")


def test_bad_file_names_path(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(ScenarioFormatError, match="broken.json: cannot read JSON"):
        load_scenario(p)
    d = {"format": "lap-scenario", "version": 1, "id": "x", "type": "t", "dt": 0.1, "num_steps": 10}
    p.write_text(json.dumps(d))
    with pytest.raises(ScenarioFormatError, match=r"broken.json: map: missing required field"):
        load_scenario(p)


def test_minimal_hand_written_file(tmp_path):
    """What a converter of a real log has to write, at least."""
    n = 5
    d = {
        "format": "lap-scenario", "version": 1, "id": "log-0001", "type": "converted", "dt": 0.1, "num_steps": n,
        "map": {"lanes": [{"id": 1, "centerline": [[0, 0], [50, 0]], "left_boundary": [[0, 1.75], [50, 1.75]],
                           "right_boundary": [[0, -1.75], [50, -1.75]]}]},
        "route": [1],
        "ego": {"x": 1.0, "y": 0.0, "heading": 0.0, "speed": 5.0},
        "agents": [{"id": 4, "type": "vehicle", "length": 4.5, "width": 1.9, "x": [20] * n, "y": [0] * n, "heading": [0] * n,
                    "vx": [0] * n, "vy": [0] * n, "valid": [1] * n}],
    }
    p = tmp_path / "min.json"
    p.write_text(json.dumps(d))
    s = load_scenario(p)
    assert s.map.lanes[0].speed_limit is None and s.agents[0].id == 4 and s.expert is None
