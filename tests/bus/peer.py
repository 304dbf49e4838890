"""A bus peer in its own OS process, for the multi-process tests.

    python peer.py send SPEC N    sends N frames (ID 0x123, payload = sequence number), then waits
    python peer.py recv SPEC N    prints READY, receives N frames, prints the sequence numbers' check
"""
import struct
import sys
import time

from lap_vehicle.bus import open_bus

import can


def main() -> int:
    role, spec, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
    bus = open_bus(spec)
    if role == "send":
        for seq in range(count):
            bus.send(can.Message(arbitration_id=0x123, data=struct.pack("<Q", seq),
                                 is_extended_id=False))
        time.sleep(0.5)  # let the kernel drain the socket before it closes
        print(f"SENT {count}", flush=True)
    else:
        # The hub holds frames back briefly after a join; READY after that.
        time.sleep(0.3)
        print("READY", flush=True)
        received, in_order = 0, True
        deadline = time.monotonic() + 60
        while received < count and time.monotonic() < deadline:
            msg = bus.recv(1.0)
            if msg is None:
                continue
            seq = struct.unpack("<Q", msg.data)[0]
            in_order &= seq == received
            received += 1
        print(f"RECEIVED {received} IN_ORDER {in_order}", flush=True)
    bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
