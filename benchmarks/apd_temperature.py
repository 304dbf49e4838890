"""Multi-modality (APD / FPD) of LAP and the waypoint baseline at matched initial noise scales.

    python benchmarks/apd_temperature.py --val-data data/val2k --json benchmarks/results/apd-temperature.json

The issue's APD target compares the shipped planners as they sample: LAP at its temperature 1.0,
the baseline at its noise scale 0.5 (Diffusion Planner's default). Both scale the initial draw of
the sampler, and the spread of the K proposals grows with it, so that comparison mixes the
latent space's effect with the two settings. This script re-scripts both shipped artifacts at each
scale in `--scales` (`model.from_artifact.derive_artifact`: the same weights, the scale in the
module and its config; `lap-model export --from-artifact --lap-temperature / --dp-noise-scale`
does the same), loads them as the runtime does (`torch.jit.load`), and measures each with
`lap-model results`' own `multimodality` (the same validation batches, seeded): APD and FPD [m] of
the K ego proposals, ego ADE and minADE [m] against the expert. Ratio = LAP APD / baseline APD at
the same scale. Nothing is trained or tuned; the shipped files are not changed.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--val-data", required=True, help="validation shards (lap-sim gen-data --split val)")
    ap.add_argument("--lap", type=Path, default=REPO / "model" / "artifacts" / "lap.pt")
    ap.add_argument("--dp", type=Path, default=REPO / "model" / "artifacts" / "dp.pt")
    ap.add_argument("--scales", type=float, nargs="+", default=[0.5, 0.75, 1.0, 1.25, 1.5])
    ap.add_argument("--batches", type=int, default=8, help="validation batches of 16 scenes (results.py's default)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from lap_bench import machine_info, quiet_torchscript
    from lap_vehicle.planner_artifact import load_planner
    from model.from_artifact import derive_artifact
    from model.results import multimodality

    lap, dp = load_planner(args.lap), load_planner(args.dp)
    shipped = {"lap": float(lap.module.temperature), "dp": float(dp.module.noise_scale)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp, quiet_torchscript():
        for scale in args.scales:
            lap_path, dp_path = Path(tmp) / f"lap-{scale:g}.pt", Path(tmp) / f"dp-{scale:g}.pt"
            derive_artifact(lap, lap_path, note=f"apd_temperature: temperature {scale:g}", temperature=scale)
            derive_artifact(dp, dp_path, note=f"apd_temperature: noise scale {scale:g}", noise_scale=scale)
            m = multimodality({"lap": lap_path, "dp": dp_path}, args.val_data, batches=args.batches)
            rows.append({"scale": scale, "lap": m["lap"], "dp": m["dp"],
                         "apd_ratio_lap_over_dp": m["lap"]["apd_m"] / m["dp"]["apd_m"]})
            print(f"scale {scale:4g}: APD LAP {m['lap']['apd_m']:.3f} m, baseline {m['dp']['apd_m']:.3f} m, "
                  f"ratio {rows[-1]['apd_ratio_lap_over_dp']:.2f}; minADE LAP {m['lap']['ego_minade_m']:.3f}, "
                  f"baseline {m['dp']['ego_minade_m']:.3f} m", flush=True)
    by_scale = {r["scale"]: r for r in rows}
    as_shipped = None
    if shipped["lap"] in by_scale and shipped["dp"] in by_scale:
        as_shipped = by_scale[shipped["lap"]]["lap"]["apd_m"] / by_scale[shipped["dp"]]["dp"]["apd_m"]
    out = {
        "machine": machine_info(threads=1),  # CPU, versions, UTC date, the command line
        "val_data": args.val_data, "scenes": rows[0]["lap"]["scenes"] if rows else 0,
        "artifacts": {"lap": os.path.relpath(args.lap, REPO), "dp": os.path.relpath(args.dp, REPO)},
        "shipped_scales": shipped,
        "apd_ratio_as_shipped": as_shipped,
        "rows": rows,
    }
    print(f"\nshipped: LAP temperature {shipped['lap']:g}, baseline noise scale {shipped['dp']:g}; APD ratio as shipped "
          f"{as_shipped if as_shipped is None else round(as_shipped, 2)}; at matched scales "
          + ", ".join(f"{r['scale']:g}: {r['apd_ratio_lap_over_dp']:.2f}" for r in rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
