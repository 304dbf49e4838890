"""The benchmark scripts of session 33 run, on small inputs, and their checks hold."""
import importlib.util
import json
from pathlib import Path

import can

from lap_vehicle.bus import Encoder
from lap_vehicle.bus.dbc import load_database
from lap_vehicle.bus.e2e import frame_crc

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _bus_log(path: Path) -> int:
    """A short log as lap-rig writes one: a state, an object cycle, a frame out of its DBC range
    (SPEED 600 m/s: the range check must reject it in both forms), a bad CRC, and the planner's
    own command, which the receive filter drops. Returns the frames the planner receives."""
    enc = Encoder()
    state = dict(ENGAGED=0, STANDSTILL=0, FAULT=0, SPEED=7.5, ACCEL=0.0, CURVATURE=0.0)
    frames = [enc.message("VEHICLE_STATE", state),
              enc.message("OBJECT_LIST_HEADER", dict(SENSOR_STATUS=0, NUM_OBJECTS=1, MEAS_CYCLE=5, MEAS_LATENCY=0.02)),
              enc.message("OBJECT_GENERAL", dict(OBJ_ID=7, X=10.0, Y=-2.0, VX=3.0, VY=0.0)),
              enc.message("OBJECT_EXTENDED", dict(OBJ_ID=7, OBJ_INDEX=0, CLASS=1, LENGTH=4.0, WIDTH=1.8,
                                                  HEADING=0.1, EXIST_PROB=0.9))]
    message = load_database().get_message_by_name("VEHICLE_STATE")
    wild = bytearray(message.encode({**state, "CRC": 0, "COUNTER": 1, "SPEED": 600.0}, strict=False))
    wild[0] = frame_crc(enc.spec("VEHICLE_STATE").data_id, wild)
    frames.append(can.Message(arbitration_id=message.frame_id, data=bytes(wild), is_extended_id=False))
    good = enc.message("VEHICLE_STATE", state)
    frames.append(can.Message(arbitration_id=good.arbitration_id, data=bytes([good.data[0] ^ 1]) + bytes(good.data[1:]),
                              is_extended_id=False))
    own = next(m for m in load_database().messages if "PLANNER" in m.senders)
    frames.append(can.Message(arbitration_id=own.frame_id, data=bytes(own.length), is_extended_id=False))
    with can.Logger(str(path)) as log:
        for i, frame in enumerate(frames):
            frame.timestamp = 1.8e9 + 0.001 * i
            log(frame)
    return len(frames) - 1


def test_bench_decode_gives_both_forms_the_same_cache_and_the_range_check_rejects_in_both(tmp_path):
    log, out = tmp_path / "bus.log", tmp_path / "decode.json"
    received = _bus_log(log)
    assert _script("bench_decode").main([str(log), "--repeats", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["frames"] == received and result["same_cache_contents"]
    assert result["rejected_out_of_range"] == {"cantools": {"VEHICLE_STATE": 1}, "compiled": {"VEHICLE_STATE": 1}}
    assert result["range_checked_signals"]["compiled"] < result["range_checked_signals"]["cantools"]
    assert set(result["per_frame_us"]) == {"cantools", "compiled"}


def test_bench_watchdog_history_times_a_report_a_collection_and_the_memory_at_each_length(capsys):
    assert _script("bench_watchdog_history").main(["--hours", "0.01", "--record-cycles", "50"]) == 0  # 360 cycles, after 300 and 3000
    out = capsys.readouterr().out
    assert "  3000 cycles (   5.0 min): one full collection" in out
    assert "the same records frozen" in out and "report.json and report.html" in out
    assert "  3000 cycles: the watchdog holds" in out and "record(): " in out
