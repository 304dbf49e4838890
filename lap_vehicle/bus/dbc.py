"""The bus contract, loaded once from `can_dbc/lap_vehicle.dbc`.

Everything about a message that is not a bit layout also lives in the DBC, as attributes:
cycle time (GenMsgCycleTime), E2E data ID (E2EDataID) and the largest counter jump that still
counts as "some lost" (E2EMaxDeltaCounter). Python and the generated C read the same file.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import cantools
import cantools.database

DBC_ENV = "LAP_DBC"
DEFAULT_DBC = Path(__file__).resolve().parents[2] / "can_dbc" / "lap_vehicle.dbc"

COUNTER_SIGNAL = "COUNTER"
CRC_SIGNAL = "CRC"


@dataclass(frozen=True)
class MessageSpec:
    name: str
    frame_id: int
    length: int  # [bytes]
    cycle_time_s: float  # [s]; 0 for event messages
    data_id: int  # 16-bit E2E data ID
    max_delta_counter: int  # counter jumps 2..max are OK_SOME_LOST
    protected: bool  # carries CRC + COUNTER
    signal_names: tuple[str, ...]


def dbc_path() -> Path:
    """The DBC in use: $LAP_DBC if set, else the one in the repository."""
    return Path(os.environ.get(DBC_ENV, DEFAULT_DBC))


def _attribute(message: cantools.database.Message, name: str, default: int) -> int:
    attributes = message.dbc.attributes if message.dbc is not None else {}
    if name in attributes:
        return int(attributes[name].value)
    definitions = message.dbc.attribute_definitions if message.dbc is not None else {}
    if name in definitions and definitions[name].default_value is not None:
        return int(definitions[name].default_value)
    return default


@functools.lru_cache(maxsize=4)
def load_database(path: str | os.PathLike | None = None) -> cantools.database.can.Database:
    path = Path(path) if path is not None else dbc_path()
    if not path.is_file():
        raise FileNotFoundError(
            f"DBC not found at {path}; set ${DBC_ENV} or run from a checkout of lap-vehicle"
        )
    return cantools.database.load_file(str(path), strict=True)


@functools.lru_cache(maxsize=4)
def message_specs(path: str | os.PathLike | None = None) -> dict[str, MessageSpec]:
    database = load_database(path)
    specs = {}
    for message in database.messages:
        names = tuple(signal.name for signal in message.signals)
        specs[message.name] = MessageSpec(
            name=message.name,
            frame_id=message.frame_id,
            length=message.length,
            cycle_time_s=(message.cycle_time or 0) / 1000.0,
            data_id=_attribute(message, "E2EDataID", 0),
            max_delta_counter=_attribute(message, "E2EMaxDeltaCounter", 3),
            protected=CRC_SIGNAL in names and COUNTER_SIGNAL in names,
            signal_names=names,
        )
    return specs


def acceptance_filters(node: str, path: str | os.PathLike | None = None) -> list[dict]:
    """python-can `can_filters` that pass exactly the frames `node` receives: every DBC message
    another node sends. On SocketCAN they become kernel filters, so a flood of other IDs never
    reaches the process (a CAN controller's acceptance filter, in software)."""
    database = load_database(path)
    if node not in [n.name for n in database.nodes]:
        raise KeyError(f"{node!r} is not a node of the DBC; nodes: {', '.join(n.name for n in database.nodes)}")
    return [{"can_id": m.frame_id, "can_mask": 0x7FF, "extended": False}
            for m in database.messages if node not in m.senders]
