"""Bad input to lap-vehicle: one clear message and a non-zero exit, never a traceback."""
import json
import subprocess
import sys

import numpy as np
import pytest

from lap_vehicle.config import ConfigError, load_config
from lap_vehicle.mapfile import MapFileError, load_map


def _run(*args):
    return subprocess.run([sys.executable, "-m", "lap_vehicle.cli", *args],
                          capture_output=True, text=True, timeout=120)


def test_help_explains_every_option():
    out = _run("--help").stdout
    for option in ("--can", "--model", "--map", "--route", "--config", "--report-dir", "--duration"):
        assert option in out
    assert "replay" in out
    assert "--out" in _run("replay", "--help").stdout


def test_missing_model_is_one_clear_error(tmp_path):
    result = _run("--can", "virtual:x", "--model", str(tmp_path / "none.pt"))
    assert result.returncode == 2
    assert "no such planner artifact" in result.stderr and "Traceback" not in result.stderr


def test_missing_map_is_one_clear_error(tmp_path):
    result = _run("--can", "virtual:x", "--map", str(tmp_path / "nope.json"))
    assert result.returncode == 2
    assert "no such map file" in result.stderr and "Traceback" not in result.stderr


def test_config_errors_name_the_field(tmp_path):
    assert load_config()["loop"]["budget_ms"] == 80.0
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nbudget_msec = 50\n")
    with pytest.raises(ConfigError, match=r"\[loop\] budget_msec: unknown key"):
        load_config(bad)
    bad.write_text("[loop]\nbudget_ms = 'fast'\n")
    with pytest.raises(ConfigError, match=r"\[loop\] budget_ms: expected float"):
        load_config(bad)
    bad.write_text("[loops]\n")
    with pytest.raises(ConfigError, match=r"unknown section \[loops\]"):
        load_config(bad)
    bad.write_text("[runtime]\nsetpoint_rt_priority = 100\n")
    with pytest.raises(ConfigError, match=r"\[runtime\] setpoint_rt_priority: must be 0 .* 1..99, got 100"):
        load_config(bad)
    bad.write_text("[runtime]\ngil_switch_interval_ms = 0\n")
    with pytest.raises(ConfigError, match=r"\[runtime\] gil_switch_interval_ms: must be > 0 ms"):
        load_config(bad)
    bad.write_text("[loop]\nrefine_reserve_margin = 0.9\n")
    with pytest.raises(ConfigError, match=r"\[loop\] refine_reserve_margin: must be >= 1"):
        load_config(bad)
    good = tmp_path / "good.toml"
    good.write_text("[loop]\nbudget_ms = 50\n")
    assert load_config(good)["loop"]["budget_ms"] == 50.0


def _lane(i, y):
    return {"id": i, "centerline": [[0, y], [100, y]], "left_boundary": [[0, y + 1.75], [100, y + 1.75]],
            "right_boundary": [[0, y - 1.75], [100, y - 1.75]], "speed_limit": 13.9}


def test_map_file_errors_name_field_and_index(tmp_path):
    path = tmp_path / "map.json"
    doc = {"map": {"lanes": [_lane(1, 0), _lane(2, 3.5)]}, "route": [1],
           "ego": {"x": 0, "y": 0, "heading": 0, "speed": 5}}
    path.write_text(json.dumps(doc))
    context, ego = load_map(path)
    assert [lane.id for lane in context.lanes] == [1, 2] and context.route_lane_ids == [1]
    assert ego["speed"] == 5
    doc["map"]["lanes"][1]["centerline"] = [[0, 1]]
    path.write_text(json.dumps(doc))
    with pytest.raises(MapFileError, match=r"map\.lanes\[1\]\.centerline"):
        load_map(path)
    doc["map"]["lanes"][1] = _lane(2, 3.5)
    doc["route"] = [1, 9]
    path.write_text(json.dumps(doc))
    with pytest.raises(MapFileError, match=r"route\[1\]: unknown lane id 9"):
        load_map(path)
    doc["route"] = [1]
    doc["map"]["areas"] = [{"id": 0, "kind": "intersection", "polygon": [[100, -2], [110, -2], [110, 6]]}]
    path.write_text(json.dumps(doc))
    context, _ = load_map(path)
    np.testing.assert_allclose(context.drivable_areas[0], [[100, -2], [110, -2], [110, 6]])
    doc["map"]["areas"][0]["polygon"] = [[100, -2]]
    path.write_text(json.dumps(doc))
    with pytest.raises(MapFileError, match=r"map\.areas\[0\]\.polygon"):
        load_map(path)
    path.write_text("{not json")
    with pytest.raises(MapFileError, match="not readable as JSON"):
        load_map(path)


def test_the_inputs_timeouts_come_from_the_config(tmp_path):
    from lap_vehicle.cli import _components
    from lap_vehicle.runtime.planner_loop import MapContext
    from lap_vehicle.runtime.timing import FakeClock

    user = tmp_path / "c.toml"
    user.write_text("[inputs]\nsignal_timeout_s = 2.5\n")
    for config, signal_s in ((load_config(), 1.0), (load_config(user), 2.5)):
        inputs, _, _, _ = _components(config, FakeClock(), None, lambda features: None, MapContext())
        assert inputs.freshness.timeout_s["SIGNAL_STATE"] == signal_s
        assert inputs.freshness.timeout_s["OBJECT_LIST_HEADER"] == config["inputs"]["object_list_timeout_s"]
