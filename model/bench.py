"""Open-loop check of shipped artifacts on validation shards: ego ADE/FDE, APD/FPD, latency.

    python -m model.bench --data checkpoints/data_fallback --artifacts model/artifacts --json out.json

Everything runs in one process, side by side, through the runtime loader (torch.jit.load), so
the latency ratio between planners is meaningful even on a shared machine; absolute times are not.
APD / FPD: mean pairwise distance between the K ego proposals, over all steps / at the last step.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lap_vehicle.features import MODEL_INPUT_KEYS
from lap_vehicle.planner_artifact import load_planner

from .data import ShardLoader


def pairwise(traj: torch.Tensor) -> tuple[float, float]:
    """traj [B, K, T, 2] -> (APD, FPD) in metres."""
    K = traj.shape[1]
    d = (traj[:, :, None] - traj[:, None, :]).norm(dim=-1)  # [B, K, K, T]
    off = ~torch.eye(K, dtype=torch.bool)
    return float(d.mean(-1)[:, off].mean()), float(d[..., -1][:, off].mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.bench", description=__doc__)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val", choices=("val", "train", "all"))
    ap.add_argument("--artifacts", default=str(Path(__file__).resolve().parent / "artifacts"))
    ap.add_argument("--names", default="lap,dp")
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--latency-runs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    batches = ShardLoader(a.data, a.batch_size, a.split).fixed_batches(a.batches)
    arts = {n: load_planner(Path(a.artifacts) / f"{n}.pt") for n in a.names.split(",")}
    res = {}
    for name, art in arts.items():
        ade, fde, minade, apd, fpd, n = 0.0, 0.0, 0.0, 0.0, 0.0, 0
        torch.manual_seed(0)
        for b in batches:
            f = {k: b[k] for k in MODEL_INPUT_KEYS}
            with torch.inference_mode():
                traj = art.module(f, None)["trajectories"][:, :, 0, :, :2]
            gt = b["target"][:, None, 0, :, :2]
            d = (traj - gt).norm(dim=-1)
            ade += float(d.mean()) * len(traj)
            fde += float(d[..., -1].mean()) * len(traj)
            minade += float(d.mean(-1).min(1).values.mean()) * len(traj)
            p, q = pairwise(traj)
            apd, fpd, n = apd + p * len(traj), fpd + q * len(traj), n + len(traj)
        one = {k: v[:1] for k, v in batches[0].items() if k in MODEL_INPUT_KEYS}
        with torch.inference_mode():
            for _ in range(3):
                art.module(one, None)
            ts = []
            for _ in range(a.latency_runs):
                t0 = time.perf_counter()
                art.module(one, None)
                ts.append(time.perf_counter() - t0)
        res[name] = {"ego_ade_m": ade / n, "ego_fde_m": fde / n, "ego_minade_m": minade / n, "apd_m": apd / n, "fpd_m": fpd / n,
                     "latency_ms_median": 1000 * float(np.median(ts)), "latency_ms_p90": 1000 * float(np.percentile(ts, 90)),
                     "sampler": art.metadata["sampler"]["solver"], "steps": art.metadata["sampler"]["steps"],
                     "K": art.num_proposals, "scenes": n, "threads": a.threads}
    print(f"{'planner':10s} {'sampler':32s} {'ADE':>6s} {'FDE':>6s} {'minADE':>6s} {'APD':>6s} {'FPD':>6s} {'ms':>7s}")
    for name, r in res.items():
        print(f"{name:10s} {r['sampler'] + ' s' + str(r['steps']):32s} {r['ego_ade_m']:6.2f} {r['ego_fde_m']:6.2f} "
              f"{r['ego_minade_m']:6.2f} {r['apd_m']:6.2f} {r['fpd_m']:6.2f} {r['latency_ms_median']:7.1f}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
