"""Named scenario sets, split by seed so training data never overlaps evaluation.

seed ranges (per scenario type): train [0, 1e6), val [1e6, 2e6), test [2e6, 3e6), ci50 and
smoke at 3e6 and 4e6. A set is a list of (type, seed, duration); it is generated on demand
(deterministic) and cached as JSON.gz under data/sets/<name>/ when that folder is writable.
"""
from __future__ import annotations

import os
from pathlib import Path

from .generator import GENERATOR_VERSION, SCENARIO_TYPES, generate
from .scenario import Scenario, load_scenario, save_scenario, scenario_from_dict, scenario_to_dict

SEED_BASE = {"train": 0, "val": 1_000_000, "test": 2_000_000, "ci50": 3_000_000, "smoke": 4_000_000}

SMOKE_TYPES = (
    "follow_lead",
    "stop_behind_traffic",
    "start_from_stop",
    "left_turn",
    "right_turn",
    "lane_change",
    "merge",
    "pass_static_obstacle",
    "crowded_low_speed",
    "pedestrian_crossing",
)


def set_specs(name: str) -> list[tuple[str, int, float]]:
    """(type, seed, duration [s]) of a named set."""
    if name == "smoke":
        return [(t, SEED_BASE["smoke"] + i, 8.0) for i, t in enumerate(SMOKE_TYPES)]
    if name == "ci50":
        return [(SCENARIO_TYPES[i % len(SCENARIO_TYPES)], SEED_BASE["ci50"] + i, 10.0) for i in range(50)]
    for base in ("val", "test"):
        # val, val200, test, test500 ...: N scenarios, types round-robin, 15 s each
        if name.startswith(base):
            n = int(name[len(base):] or 140)
            return [(SCENARIO_TYPES[i % len(SCENARIO_TYPES)], SEED_BASE[base] + i, 15.0) for i in range(n)]
    raise KeyError(f"unknown scenario set {name!r}: smoke, ci50, val[N], test[N] or a directory")


def default_cache() -> Path | None:
    root = os.environ.get("LAP_SIM_CACHE")
    if root:
        return Path(root)
    here = Path(__file__).resolve().parents[2] / "data" / "sets" / f"v{GENERATOR_VERSION}"
    return here


def scenario_for(spec: tuple[str, int, float], cache: Path | None) -> Scenario:
    t, seed, dur = spec
    if cache is not None:
        f = cache / f"{t}-{seed}-{int(dur * 10)}.json.gz"
        if f.exists():
            return load_scenario(f)
    # The file format rounds positions to mm and headings to 1e-4 rad, and a closed loop turns that
    # into different scores (on val60 the expert's moved in 14 of 60 scenarios). So a set's scenario
    # is always the round-tripped one: a cold cache, a warm cache and no cache give the same bits.
    scn = scenario_from_dict(scenario_to_dict(generate(t, seed, duration=dur)))
    if cache is not None:
        try:
            cache.mkdir(parents=True, exist_ok=True)
            save_scenario(scn, cache / f"{t}-{seed}-{int(dur * 10)}.json.gz")
        except OSError:
            pass
    return scn


def list_set(name: str) -> list:
    """Either specs of a named set or the scenario files of a directory."""
    p = Path(name)
    if p.is_dir():
        files = sorted(list(p.glob("*.json")) + list(p.glob("*.json.gz")))
        if not files:
            raise FileNotFoundError(f"{p}: no *.json or *.json.gz scenario files")
        return files
    return set_specs(name)


def load_item(item, cache: Path | None) -> Scenario:
    if isinstance(item, (str, Path)):
        return load_scenario(item)
    return scenario_for(item, cache)
