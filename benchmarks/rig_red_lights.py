"""Red lights run in a `lap-rig` report directory, recomputed from each run's ground truth.

    python benchmarks/rig_red_lights.py REPORT_DIR [REPORT_DIR ...]

Each run directory holds the scenario (`scenario.json.gz`) and the world's ground-truth log
(`ground_truth.npz`); the entries are `firmware_sim.world.metrics.red_light_entries`, the same
figure a current world writes into `world.json`, so runs from before the world reported it can be
compared with runs after. Prints one line per run with a signalled route and a total.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from firmware_sim.world.mapindex import map_index
from firmware_sim.world.metrics import RunLog, red_light_entries
from firmware_sim.world.sets import load_scenario


def run_entries(run: Path) -> tuple[str, list[dict], float | None]:
    scn = load_scenario(run / "scenario.json.gz")
    gt = np.load(run / "ground_truth.npz")
    log = RunLog(dt=scn.dt, ego_x=gt["ego_x"], ego_y=gt["ego_y"], ego_hd=gt["ego_hd"], ego_v=gt["ego_v"],
                 ego_length=scn.ego_length, ego_width=scn.ego_width)
    world = run / "world.json"
    score = json.loads(world.read_text()).get("score") if world.exists() else None
    return scn.id, red_light_entries(scn, log, map_index(scn)), score


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    total = runs = 0
    for report in map(Path, argv):
        for run in sorted(p for p in report.iterdir() if (p / "ground_truth.npz").exists()):
            scenario, entries, score = run_entries(run)
            runs += 1
            total += len(entries)
            lanes = ", ".join(f"lane {e['lane']} at {e['t_s']:.1f} s" for e in entries) or "none"
            print(f"{run.name:<40} score {score if score is None else round(score, 3)!s:<6} red lights run: {lanes}")
    print(f"{total} red light(s) run in {runs} runs")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
