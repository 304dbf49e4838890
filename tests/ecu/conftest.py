"""ECU test fixtures. LAP_ECU_SANITIZE=1 runs the suite against the ASan/UBSan library; the ASan
runtime has to be the first library in the process, so pytest is re-executed with it preloaded."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.ecu import harness


def _asan_runtime() -> str:
    return subprocess.run(["gcc", "-print-file-name=libasan.so"], capture_output=True, text=True,
                          check=True).stdout.strip()


if harness.sanitized() and "libasan" not in os.environ.get("LD_PRELOAD", ""):
    env = dict(os.environ)
    env["LD_PRELOAD"] = _asan_runtime()
    # CPython keeps its allocations until exit by design: leak reports would only be noise.
    env.setdefault("ASAN_OPTIONS", "detect_leaks=0:abort_on_error=1")
    env.setdefault("UBSAN_OPTIONS", "print_stacktrace=1:halt_on_error=1")
    os.execve(sys.executable, [sys.executable, "-m", "pytest", *sys.argv[1:]], env)


@pytest.fixture
def ecu():
    return harness.Ecu()


@pytest.fixture
def planner(ecu):
    return harness.PlannerSim(ecu)
