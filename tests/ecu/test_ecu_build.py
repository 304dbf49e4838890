"""Build hygiene: warning-free C11, the core's include discipline, rebuild-on-change."""
from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from firmware_sim.ecu import build

CORE_FILES = ["ecu.c", "ecu.h", "e2e.c", "e2e.h", "plant.c", "plant.h", "limits.c", "limits.h", "scd_parse.c",
              "scd_parse.h", "hal.h", "hal_fake.c", "hal_fake.h", "fuzz_rx.c"]
ALLOWED_SYSTEM = {"stdint.h", "stdbool.h", "stddef.h", "math.h"}
FUZZ_EXTRA = {"stdlib.h"}  # abort() is how a libFuzzer target reports a broken invariant


@pytest.mark.parametrize("name", CORE_FILES)
def test_core_includes_no_os_headers(name):
    text = (build.SRC / name).read_text()
    system = set(re.findall(r'#include\s*<([^>]+)>', text))
    allowed = ALLOWED_SYSTEM | (FUZZ_EXTRA if name == "fuzz_rx.c" else set())
    assert system <= allowed, system - allowed
    local = set(re.findall(r'#include\s*"([^"]+)"', text))
    assert all(not h.startswith("hal_socket") and h != "hal_backends.h" for h in local)


def test_core_has_no_heap_and_no_todo():
    for path in build.SRC.glob("*.[ch]"):
        text = path.read_text()
        assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", text), path.name
        assert "TODO" not in text and "FIXME" not in text, path.name


def test_every_source_compiles_warning_free_standalone(tmp_path):
    gcc = shutil.which("gcc")
    for path in sorted(build.SRC.glob("*.c")) + [build.GEN / "lap_vehicle.c"]:
        proc = subprocess.run([gcc, *build.WARN, "-fsyntax-only", "-I", str(build.SRC), "-I", str(build.GEN),
                               str(path)], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr


def test_up_to_date_targets_are_not_rebuilt():
    out = build.ensure("lib")
    stamp = out.with_name(out.name + ".stamp")
    before = (out.stat().st_mtime_ns, stamp.read_text())
    assert build.ensure("lib") == out
    assert (out.stat().st_mtime_ns, stamp.read_text()) == before


def test_fingerprint_follows_sources_and_flags(monkeypatch):
    target = build.TARGETS["lib"]
    fp = build._fingerprint(target, "gcc")
    flagged = build.Target(target.name, target.output, target.sources, target.flags + ["-DX=1"])
    assert build._fingerprint(flagged, "gcc") != fp
    original = build._inputs()
    monkeypatch.setattr(build, "_inputs", lambda: original[:-1])
    assert build._fingerprint(target, "gcc") != fp
