"""Benchmark of the loopback hub `lap-vcan` (kept for the README's command line).

    python benchmarks/bench_hub.py [--frames 200000] [--clients 2 4] [--latency-samples 3000] [--json FILE]

The benchmark itself lives in lap_bench/bus.py; this is `lap-bench bus` with the same options.
"""
from __future__ import annotations

import sys

from lap_bench.cli import main

if __name__ == "__main__":
    sys.exit(main(["bus", *sys.argv[1:]]))
