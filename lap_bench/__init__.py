"""`lap-bench`: the performance harness of issue 8 (docs/performance.md).

Subcommands (lap_bench/cli.py): `latency` (planners side by side in one process), `loop` (the
runtime on the HIL rig), `bus` (the loopback hub), `train` (training throughput per stage).
Each prints a table and, with `--json FILE`, writes its figures with the machine they ran on.

Shared here: spread statistics and the machine description every result carries.
"""
from __future__ import annotations

import os
import platform
import sys
import warnings
from contextlib import contextmanager
from datetime import datetime, timezone

import numpy as np


def percentiles_ms(samples_s) -> dict:
    """p50 / p90 / p99 / max / mean [ms] and n of a list of durations [s]."""
    ms = np.asarray(samples_s, dtype=float) * 1e3
    if ms.size == 0:
        return {"n": 0, "p50": float("nan"), "p90": float("nan"), "p99": float("nan"), "max": float("nan"),
                "mean": float("nan")}
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {"n": int(ms.size), "p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(ms.max()),
            "mean": float(ms.mean())}


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(threads: int | None = None) -> dict:
    """What a figure needs next to it: CPU, cores, versions, threads, time, load, command line."""
    info = {"cpu_model": cpu_model(), "nproc": os.cpu_count(),
            "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "python": platform.python_version(), "platform": platform.platform(),
            "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "command": " ".join(["lap-bench", *sys.argv[1:]]) if sys.argv and sys.argv[0].endswith("lap-bench")
            else " ".join(sys.argv),
            "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = threads if threads is not None else torch.get_num_threads()
    except ImportError:
        pass
    return info


def busy_warning() -> str | None:
    """A line to print when other work shares the cores (the figures then say little)."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    if load > 0.5:
        return (f"warning: 1-minute load average {load:.2f} before the run: other work shares the CPU, "
                f"so absolute times are not representative (ratios from interleaved runs hold better)")
    return None


@contextmanager
def quiet_torchscript():
    """TorchScript is deprecated upstream in favour of torch.export; the project ships TorchScript
    on purpose. Hide exactly that notice (as lap_vehicle.planner_artifact does), nothing else."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=FutureWarning)
        yield


def scenario_for_spec(spec: tuple[str, int, float]):
    """A scenario of a named set: read from the world simulator's cache when it is there,
    generated otherwise, and never written (the benchmark does not touch data/)."""
    from firmware_sim.world.sets import default_cache, scenario_for

    cache = default_cache()
    cached = cache is not None and (cache / f"{spec[0]}-{spec[1]}-{int(spec[2] * 10)}.json.gz").exists()
    return scenario_for(spec, cache if cached else None)
