"""`open_bus` spec parsing and its error messages."""
import socket

import pytest

from lap_vehicle.bus import BusError, open_bus, parse_bus_spec, socketcan_available


@pytest.mark.parametrize("spec,expected", [
    ("vcan0", ("socketcan", "vcan0", None, None)),
    ("can0", ("socketcan", "can0", None, None)),
    ("socketcan:vcan1", ("socketcan", "vcan1", None, None)),
    ("socketcand://127.0.0.1:29536/vcan0", ("socketcand", "vcan0", "127.0.0.1", 29536)),
    ("virtual:unit", ("virtual", "unit", None, None)),
    ("pcan:PCAN_USBBUS1", ("pcan", "PCAN_USBBUS1", None, None)),
])
def test_parse(spec, expected):
    parsed = parse_bus_spec(spec)
    assert (parsed.interface, parsed.channel, parsed.host, parsed.port) == expected


@pytest.mark.parametrize("spec", ["", "socketcand://127.0.0.1/vcan0", "socketcand://:1/x",
                                  "socketcand://h:99999/c", "http://x", "not a bus", ":x", "x:"])
def test_bad_specs_say_what_to_use(spec):
    with pytest.raises(BusError) as info:
        open_bus(spec)
    assert "socketcand" in str(info.value) or "INTERFACE:CHANNEL" in str(info.value)


def test_unknown_interface_lists_known_ones():
    with pytest.raises(BusError, match="unknown CAN interface 'nosuch'.*socketcand"):
        open_bus("nosuch:0")


def test_interface_whose_driver_is_missing():
    # PCAN needs the vendor's PCANBasic library, which this machine does not have.
    with pytest.raises(BusError, match="pcan"):
        open_bus("pcan:PCAN_USBBUS1")


def test_unreachable_hub_names_the_fix():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        free_port = probe.getsockname()[1]
    with pytest.raises(BusError, match=f"lap-vcan --port {free_port}"):
        open_bus(f"socketcand://127.0.0.1:{free_port}/vcan0")


def test_socketcan_error_explains_both_ways_out():
    available, _ = socketcan_available()
    if available:
        # With kernel CAN, a missing interface explains how to create vcan0.
        with pytest.raises(BusError, match="ip link add dev vcan0 type vcan"):
            open_bus("vcannotthere9")
    else:
        with pytest.raises(BusError) as info:
            open_bus("vcan0")
        assert "lap-vcan" in str(info.value) and "socketcand://" in str(info.value)
