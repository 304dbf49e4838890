"""ECU test fixtures. LAP_ECU_SANITIZE=1 runs the suite against the ASan/UBSan library; the ASan
runtime has to be the first library in the process, so pytest re-executes itself with it
preloaded (before any test runs, with output capture released so nothing is lost)."""
from __future__ import annotations

import os
import sys

import pytest

import ecu_harness as harness


def pytest_configure(config):
    if harness.sanitized() and "libasan" not in os.environ.get("LD_PRELOAD", ""):
        capture = config.pluginmanager.getplugin("capturemanager")
        if capture is not None:
            capture.stop_global_capturing()
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, "-m", "pytest", *config.invocation_params.args], harness.asan_env())


@pytest.fixture
def ecu():
    return harness.Ecu()


@pytest.fixture
def planner(ecu):
    return harness.PlannerSim(ecu)
