"""Near-term speed bias of planner artifacts, open loop on validation shards.

    python benchmarks/speed_bias.py --data data/val2k --artifacts model/artifacts/lap.pt CAND.pt ...

For every scene, the distance each of the K ego proposals covers from the ego's current position
(the origin of the ego frame) by 0.5 s and by 1 s is compared with the expert's: the bias is
(planned - expert) / t, the mean speed error over [0, t] [m/s]. (Distances, not per-step speeds:
the norm of a noisy 0.1 s step is biased upwards by the noise.) Scenes are grouped by what the
expert does over that second: braking (its mean speed over 0.5-1 s at least 0.25 m/s below that
over 0-0.5 s, about 0.5 m/s^2), accelerating (as much above), steady. A negative bias while
braking is what made a candidate stop short on the rig (session 18: its first planned steps
0.4-0.8 m/s below the current speed at a red light).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lap_vehicle.features import MODEL_INPUT_KEYS  # noqa: E402
from lap_vehicle.planner_artifact import load_planner  # noqa: E402
from model.data import ShardLoader  # noqa: E402

DT = 0.1  # [s] waypoint spacing
HALF, ONE = 4, 9  # waypoint indices at 0.5 s and 1.0 s
BRAKING_DROP = 0.25  # [m/s] the expert's change of mean speed between the two half seconds (about 0.5 m/s^2)


def distance_at(xy: torch.Tensor, k: int) -> torch.Tensor:
    """[..., T, 2] waypoints in the ego frame -> [...] straight-line distance [m] from the origin at step k."""
    return xy[..., k, :].norm(dim=-1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="validation shards (lap-sim gen-data --split val)")
    ap.add_argument("--artifacts", nargs="+", required=True, help="TorchScript planner files")
    ap.add_argument("--batches", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    batches = ShardLoader(a.data, a.batch_size, "val").fixed_batches(a.batches)
    rows = {}
    for path in a.artifacts:
        art = load_planner(Path(path))
        torch.manual_seed(0)
        first, second, groups = [], [], []
        for b in batches:
            valid = b["target_valid"][:, 0, :ONE + 1].all(-1)
            with torch.inference_mode():
                traj = art.module({k: b[k] for k in MODEL_INPUT_KEYS}, None)["trajectories"][:, :, 0, :ONE + 1, :2]
            gt = b["target"][:, 0, :ONE + 1, :2]
            e_half, e_one = distance_at(gt, HALF), distance_at(gt, ONE)  # [B]
            p_half, p_one = distance_at(traj, HALF), distance_at(traj, ONE)  # [B, K]
            change = (e_one - e_half) / 0.5 - e_half / 0.5  # [m/s] mean speed, second half second minus first
            group = torch.where(change <= -BRAKING_DROP, 0, torch.where(change >= BRAKING_DROP, 2, 1))
            first.append(((p_half - e_half[:, None]) / 0.5)[valid].mean(1))
            second.append(((p_one - e_one[:, None]) / 1.0)[valid].mean(1))
            groups.append(group[valid])
        first, second, groups = torch.cat(first), torch.cat(second), torch.cat(groups)
        row = {}
        for name, sel in (("braking", groups == 0), ("steady", groups == 1), ("accelerating", groups == 2),
                          ("all", torch.ones_like(groups, dtype=torch.bool))):
            row[name] = {"scenes": int(sel.sum()), "bias_0_to_0.5s_mps": float(first[sel].mean()),
                         "bias_0_to_1s_mps": float(second[sel].mean())}
        rows[path] = row
    print(f"{'artifact':44s} {'group':13s} {'scenes':>6s} {'0-0.5 s':>9s} {'0-1 s':>9s}   [m/s, planned - expert, mean speed]")
    for path, row in rows.items():
        for name, r in row.items():
            print(f"{path[-44:]:44s} {name:13s} {r['scenes']:6d} {r['bias_0_to_0.5s_mps']:+9.3f} {r['bias_0_to_1s_mps']:+9.3f}")
    if a.json:
        Path(a.json).write_text(json.dumps({"data": a.data, "batches": a.batches, "batch_size": a.batch_size,
                                            "artifacts": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
