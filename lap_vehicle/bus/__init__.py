"""The bus room: contract (DBC), E2E codec, transports and the loopback hub."""
from .codec import Decoded, Decoder, Encoder, FreshnessMonitor, MessageHealth, ERROR_COUNT_MAX
from .dbc import MessageSpec, acceptance_filters, load_database, message_specs
from .e2e import E2EStatus, crc8_j1850, frame_crc
from .transport import BusError, open_bus, parse_bus_spec, socketcan_available

__all__ = [
    "BusError", "Decoded", "Decoder", "E2EStatus", "ERROR_COUNT_MAX", "Encoder",
    "FreshnessMonitor", "MessageHealth", "MessageSpec", "crc8_j1850", "frame_crc",
    "acceptance_filters", "load_database", "message_specs", "open_bus", "parse_bus_spec", "socketcan_available",
]
