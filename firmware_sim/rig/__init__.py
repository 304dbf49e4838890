"""The hardware-in-the-loop rig: separate processes sharing only one CAN bus.

    supervisor.py  ProcessGroup: start, watch and always clean up child processes
    bench.py       Bench: a bus (loopback hub or SocketCAN), a recorder on it, supervised nodes,
                   a stop order that loses no frame, and the senders' own counts
    buslog.py      BusLog: decode a candump of the whole bus with the DBC; the HIL tests' witness
    report.py      report.html of a rig run: scores, animation, latency, ECU state and limiter
    cli.py         lap-rig: planner, ECU and world on one bus, per scenario, and the report

HIL tests: tests/hil (`pytest -m hil`).
"""
