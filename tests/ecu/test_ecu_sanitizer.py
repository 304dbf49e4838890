"""The core suite once more against the -fsanitize=address,undefined library: it must be clean."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import ecu_harness as harness
from ecu_harness import asan_env

HERE = Path(__file__).resolve().parent


@pytest.mark.slow
@pytest.mark.skipif(harness.sanitized(), reason="this is the sanitized run itself")
def test_core_suite_is_clean_under_asan_and_ubsan():
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "not hil",
                           str(HERE)], env=asan_env(), capture_output=True, text=True, timeout=900,
                          cwd=HERE.parents[1])
    report = proc.stdout[-4000:] + proc.stderr[-4000:]
    assert proc.returncode == 0, report
    assert "runtime error:" not in proc.stderr, report          # UBSan
    assert "ERROR: AddressSanitizer" not in proc.stderr, report  # ASan
    assert " passed" in proc.stdout


@pytest.mark.skipif(not harness.sanitized(), reason="only in the sanitized run")
def test_the_sanitized_library_is_the_one_under_test():
    assert harness.lib()._name.endswith("libecu_fake_asan.so")
    maps = Path("/proc/self/maps").read_text()
    assert "libasan" in maps and "libecu_fake_asan.so" in maps
