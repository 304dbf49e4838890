"""The bus contract itself: message set, E2E signals, nodes, ranges, cycle times."""
import subprocess
import sys
from pathlib import Path

import pytest

from lap_vehicle.bus.dbc import dbc_path, load_database, message_specs

EXPECTED = {
    "PLANNER_COMMAND": ("PLANNER", 20),
    "PLANNER_STATUS": ("PLANNER", 100),
    "PLANNER_PATH": ("PLANNER", 100),
    "VEHICLE_STATE": ("ECU", 10),
    "VEHICLE_DYNAMICS": ("ECU", 10),
    "EGO_POSE": ("ECU", 20),
    "ECU_STATUS": ("ECU", 100),
    "ECU_DIAG": ("ECU", 100),
    "OBJECT_LIST_HEADER": ("SENSOR", 50),
    "OBJECT_GENERAL": ("SENSOR", 50),
    "OBJECT_EXTENDED": ("SENSOR", 50),
    "SIGNAL_STATE": ("SENSOR", 100),
}


def test_message_set_senders_and_cycle_times():
    db = load_database()
    assert {m.name for m in db.messages} == set(EXPECTED)
    assert {n.name for n in db.nodes} == {"PLANNER", "ECU", "SENSOR"}
    for message in db.messages:
        sender, cycle_ms = EXPECTED[message.name]
        assert message.senders == [sender]
        assert message.cycle_time == cycle_ms
        assert message.length == 8 and not message.is_extended_frame  # classic CAN
        assert message.receivers, f"{message.name} has no receiver"


def test_every_message_is_e2e_protected_with_unique_data_id():
    specs = message_specs()
    for spec in specs.values():
        assert spec.protected, spec.name
        assert 0 < spec.data_id < 65536
    assert len({s.data_id for s in specs.values()}) == len(specs)
    db = load_database()
    for message in db.messages:
        crc = message.get_signal_by_name("CRC")
        counter = message.get_signal_by_name("COUNTER")
        assert (crc.start, crc.length) == (0, 8)
        assert counter.length == 4 and counter.start == 8


def test_units_ranges_and_value_tables():
    db = load_database()
    for message in db.messages:
        for signal in message.signals:
            assert signal.minimum is not None and signal.maximum is not None, signal.name
    assert db.get_message_by_name("ECU_STATUS").get_signal_by_name("STATE").choices[2] == "ENGAGED"
    assert db.get_message_by_name("PLANNER_COMMAND").get_signal_by_name("TARGET_ACCEL").unit == "m/s^2"


def test_path_covers_the_ecu_curvature_range_and_a_stop_from_30_m_s():
    m = load_database().get_message_by_name("PLANNER_PATH")
    spacing = m.get_signal_by_name("KNOT_SPACING")
    # the ECU's stop from 25 m/s (90 km/h): 104 m at -3 m/s^2, 19 m while the brake builds, 2 m margin;
    # from faster the last knot's curvature holds for the rest
    assert spacing.minimum == 0.0 and 4 * spacing.maximum >= 25.0 ** 2 / (2 * 3.0) + 0.75 * 25.0 + 2.0
    for i in range(1, 5):
        k = m.get_signal_by_name(f"CURVATURE_{i}")
        assert k.maximum >= 0.2 and k.minimum <= -0.2 and k.scale <= 2e-4  # the ECU's 0.20 1/m at 0 m/s
        assert k.unit == "1/m"


def test_pose_covers_5km_at_1cm():
    pose = load_database().get_message_by_name("EGO_POSE")
    for name in ("X", "Y"):
        signal = pose.get_signal_by_name(name)
        assert signal.scale <= 0.01
        reach = signal.scale * 2 ** (signal.length - 1)
        assert reach >= 5000.0


def test_object_list_carries_32_objects():
    db = load_database()
    header = db.get_message_by_name("OBJECT_LIST_HEADER").get_signal_by_name("NUM_OBJECTS")
    index = db.get_message_by_name("OBJECT_EXTENDED").get_signal_by_name("OBJ_INDEX")
    assert header.maximum >= 32 and 2 ** header.length - 1 >= 32
    assert index.maximum >= 31


def test_signal_states_are_the_features_light_states():
    """The bus's STATE values are the feature builder's light one-hot index and the world's
    LIGHT_STATES, so a state crosses the bus unmapped."""
    from firmware_sim.world.scenario import LIGHT_STATES
    from lap_vehicle.features import snapshot

    state = load_database().get_message_by_name("SIGNAL_STATE").get_signal_by_name("STATE")
    assert {int(k): str(v) for k, v in state.choices.items()} == {
        snapshot.LIGHT_UNKNOWN: "UNKNOWN", snapshot.LIGHT_GREEN: "GREEN", snapshot.LIGHT_YELLOW: "YELLOW",
        snapshot.LIGHT_RED: "RED"}
    assert [name.upper() for name in LIGHT_STATES] == [state.choices[i] for i in range(4)]
    lane = load_database().get_message_by_name("SIGNAL_STATE").get_signal_by_name("LANE_ID")
    assert (lane.minimum, lane.maximum, lane.scale) == (0, 65535, 1)


def test_cantools_dump_lists_the_message_set():
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc_path())],
                         capture_output=True, text=True, check=True).stdout
    for name in EXPECTED:
        assert name in out
    # Each message shows CRC and COUNTER twice: in its layout and in its signal tree.
    assert out.count("+-- CRC") == 2 * len(EXPECTED)
    assert out.count("+-- COUNTER") == 2 * len(EXPECTED)


def test_planner_acceptance_filters_pass_exactly_what_others_send():
    import can

    from lap_vehicle.bus import Encoder, acceptance_filters

    filters = acceptance_filters("PLANNER")
    ids = {f["can_id"] for f in filters}
    specs = message_specs()
    assert ids == {specs[n].frame_id for n in ("VEHICLE_STATE", "VEHICLE_DYNAMICS", "EGO_POSE", "ECU_STATUS",
                                               "ECU_DIAG", "OBJECT_LIST_HEADER", "OBJECT_GENERAL", "OBJECT_EXTENDED",
                                               "SIGNAL_STATE")}
    assert all(f["can_mask"] == 0x7FF and not f["extended"] for f in filters)
    # as python-can applies them (in the kernel on SocketCAN, after receiving elsewhere)
    with can.Bus(interface="virtual", channel="filters", can_filters=filters) as rx, \
            can.Bus(interface="virtual", channel="filters") as tx:
        enc = Encoder()
        tx.send(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False))
        tx.send(enc.message("PLANNER_COMMAND", {"ENGAGE_REQUEST": 0, "MODE": 0, "TARGET_ACCEL": 0.0,
                                                "TARGET_CURVATURE": 0.0, "TARGET_SPEED": 0.0}))
        tx.send(enc.message("EGO_POSE", {"X": 1.0, "Y": 2.0, "HEADING": 0.0}))
        got = [rx.recv(timeout=0.5) for _ in range(2)]
        assert got[0] is not None and got[0].arbitration_id == specs["EGO_POSE"].frame_id and got[1] is None
    with pytest.raises(KeyError, match="not a node"):
        acceptance_filters("GATEWAY")
