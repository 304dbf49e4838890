"""`open_bus(spec)`: one string names any bus this project can run on.

    vcan0, can0, socketcan:vcan0    SocketCAN (Linux kernel CAN)
    socketcand://HOST:PORT/CHANNEL  a socketcand server, e.g. our loopback hub `lap-vcan`
    virtual:NAME                    python-can's in-process bus (unit tests)
    INTERFACE:CHANNEL               any other python-can interface, e.g. pcan:PCAN_USBBUS1

Buses come from `can.Bus(interface=..., channel=...)`, python-can's registry; the interface
package is imported only when asked for. Every failure is one `BusError` whose message says what
to do next.
"""
from __future__ import annotations

import logging
import re
import socket
from dataclasses import dataclass
from urllib.parse import urlsplit

import can

from .socketcand_client import FilteringSocketcandBus

DEFAULT_HUB_PORT = 29536
_SOCKETCAN_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_.-]{0,14}$")  # IFNAMSIZ is 16 incl. NUL

VCAN_HELP = (
    "To create a virtual CAN interface on Linux with kernel CAN:\n"
    "    sudo ip link add dev vcan0 type vcan\n"
    "    sudo ip link set up vcan0\n"
    "(after `sudo modprobe vcan` if the module is not loaded)."
)
HUB_HELP = (
    "Without kernel CAN, start the loopback hub and use it instead:\n"
    f"    lap-vcan --port {DEFAULT_HUB_PORT} &\n"
    f"    ... --can socketcand://127.0.0.1:{DEFAULT_HUB_PORT}/vcan0"
)


class BusError(RuntimeError):
    """A bus spec that cannot be opened; the message says why and what to do."""


@dataclass(frozen=True)
class BusSpec:
    interface: str
    channel: str
    host: str | None = None
    port: int | None = None

    def describe(self) -> str:
        if self.interface == "socketcand":
            return f"socketcand://{self.host}:{self.port}/{self.channel}"
        return f"{self.interface}:{self.channel}"


def parse_bus_spec(spec: str) -> BusSpec:
    spec = spec.strip()
    if not spec:
        raise BusError("empty bus spec; use e.g. vcan0 or socketcand://127.0.0.1:29536/vcan0")
    if spec.startswith("socketcand://"):
        parts = urlsplit(spec)
        channel = parts.path.lstrip("/")
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None or not channel:
            raise BusError(
                f"bad socketcand spec {spec!r}: expected socketcand://HOST:PORT/CHANNEL, "
                f"e.g. socketcand://127.0.0.1:{DEFAULT_HUB_PORT}/vcan0"
            )
        return BusSpec("socketcand", channel, parts.hostname, port)
    if "://" in spec:
        raise BusError(f"unknown bus URL scheme in {spec!r}; the only URL form is socketcand://HOST:PORT/CHANNEL")
    if ":" in spec:
        interface, channel = spec.split(":", 1)
        if not interface or not channel:
            raise BusError(f"bad bus spec {spec!r}: expected INTERFACE:CHANNEL, e.g. virtual:test")
        return BusSpec(interface, channel)
    if _SOCKETCAN_NAME.match(spec):
        return BusSpec("socketcan", spec)
    raise BusError(
        f"unrecognised bus spec {spec!r}; use a SocketCAN name (vcan0), "
        "socketcand://HOST:PORT/CHANNEL, virtual:NAME or INTERFACE:CHANNEL"
    )


def socketcan_available() -> tuple[bool, str]:
    """Whether this kernel can open a raw CAN socket, and if not, why."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False, "this Python has no socket.AF_CAN"
    try:
        probe = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"the kernel refuses AF_CAN sockets ({exc.strerror or exc})"
    probe.close()
    return True, ""


def _open_socketcan(spec: BusSpec, **kwargs) -> can.BusABC:
    available, why = socketcan_available()
    if not available:
        raise BusError(f"cannot open SocketCAN interface {spec.channel!r}: {why}.\n{HUB_HELP}")
    try:
        return can.Bus(interface="socketcan", channel=spec.channel, **kwargs)
    except (OSError, can.CanError) as exc:
        raise BusError(f"cannot open SocketCAN interface {spec.channel!r}: {exc}.\n{VCAN_HELP}") from exc


def _open_socketcand(spec: BusSpec, connect_timeout_s: float = 2.0, **kwargs) -> can.BusABC:
    # python-can retries a refused connection for 10 s, logging every try; probe once ourselves
    # so an absent hub is one clear error.
    try:
        with socket.create_connection((spec.host, spec.port), timeout=connect_timeout_s):
            pass
    except OSError as exc:
        raise BusError(
            f"cannot reach a socketcand server at {spec.host}:{spec.port} ({exc.strerror or exc}).\n"
            f"Start the loopback hub with `lap-vcan --port {spec.port}` and try again."
        ) from exc
    # The client logs a WARNING for every partial TCP read, which is normal at any real rate.
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    try:
        if kwargs.get("can_filters"):
            # Filters before parsing, as kernel filters do on SocketCAN (socketcand_client.py).
            return FilteringSocketcandBus(spec.channel, spec.host, spec.port, **kwargs)
        return can.Bus(interface="socketcand", channel=spec.channel, host=spec.host,
                       port=spec.port, tcp_tune=True, **kwargs)
    except (OSError, can.CanError) as exc:
        raise BusError(f"socketcand handshake with {spec.host}:{spec.port} failed: {exc}") from exc


def open_bus(spec: str, **kwargs) -> can.BusABC:
    """Open the bus named by `spec`; see the module doc for the forms. Raises BusError."""
    parsed = parse_bus_spec(spec)
    if parsed.interface == "socketcan":
        return _open_socketcan(parsed, **kwargs)
    if parsed.interface == "socketcand":
        return _open_socketcand(parsed, **kwargs)
    if parsed.interface == "virtual":
        return can.Bus(interface="virtual", channel=parsed.channel, **kwargs)
    if parsed.interface not in can.interfaces.VALID_INTERFACES:
        raise BusError(
            f"unknown CAN interface {parsed.interface!r} in {spec!r}; python-can knows "
            f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))}"
        )
    try:
        return can.Bus(interface=parsed.interface, channel=parsed.channel, **kwargs)
    except ImportError as exc:
        raise BusError(
            f"the python-can interface {parsed.interface!r} needs a package that is not "
            f"installed ({exc}); install the vendor driver / Python package it names"
        ) from exc
    except can.CanInterfaceNotImplementedError as exc:
        raise BusError(f"interface {parsed.interface!r} is not usable here: {exc}") from exc
    except (OSError, can.CanError) as exc:
        raise BusError(f"cannot open {parsed.describe()}: {exc}") from exc
