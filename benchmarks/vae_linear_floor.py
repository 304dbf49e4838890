"""How well a linear code of L dimensions reconstructs trajectories, in each VAE normalisation.

    python benchmarks/vae_linear_floor.py --data data/train200k --val-data data/val2k [--vae DIR]

PCA of the fully valid agent-frame trajectories (the VAE's own frame, its targets as
`lap-model train-vae` sees them, without the state perturbation), fit on `--batches` training
batches, then the validation positions reconstructed from L components, as ADE [m]:
- per waypoint and channel z-normalised (VAEConfig.per_step, the shipped VAE's);
- per channel z-normalised;
- per channel with one pooled position scale and cos, sin divided by S (VAEConfig.heading_norm);
- the positions alone in metres (the best linear code for ADE itself).
An autoencoder trained to the loss's optimum is at least as good as PCA in the space it is trained
in, so these say what L = 10 allows, and `--vae DIR` (DIR/vae.pt) puts a trained VAE beside them.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="training shards (the fit)")
    ap.add_argument("--val-data", required=True, help="validation shards (the ADE)")
    ap.add_argument("--batches", type=int, default=200, help="training batches of 32 samples")
    ap.add_argument("--latents", type=int, nargs="+", default=[5, 10, 20])
    ap.add_argument("--heading-norm", type=float, nargs="+", default=[1.0, 2.0, 4.0])
    ap.add_argument("--vae", type=Path, default=None, help="checkpoint directory with vae.pt to compare")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from model.data import ShardLoader
    from model.train import PER_STEP_STD_FLOOR, load_stage, vae_batch
    from model.vae import to_agent_frame

    def collect(root, split, n):
        it = iter(ShardLoader(root, 32, split, seed=3))
        trajs, poses = [], []
        for _ in range(n):
            traj, w, pose = vae_batch(next(it), "cpu")
            trajs.append(traj[w > 0])
            poses.append(pose[w > 0])
        traj, pose = torch.cat(trajs), torch.cat(poses)
        return traj, pose, to_agent_frame(traj, pose)

    _, _, train = collect(args.data, "train", args.batches)
    val_traj, val_pose, val = collect(args.val_data, "all", 64)
    flat = train.reshape(-1, 4)
    pooled = float(flat[:, :2].std(0).pow(2).mean().sqrt())
    spaces = {"per waypoint": (train.mean(0), torch.maximum(train.std(0), torch.tensor(PER_STEP_STD_FLOOR))),
              "per channel": (flat.mean(0), flat.std(0))}
    for s in args.heading_norm:
        spaces[f"pooled position scale, heading_norm {s:g}"] = (flat.mean(0), torch.tensor([pooled, pooled, s, s]))
    rows = {}
    for name, (mean, std) in spaces.items():
        x_train = ((train - mean) / std).reshape(len(train), -1).double()
        x_val = ((val - mean) / std).reshape(len(val), -1).double()
        centre = x_train.mean(0)
        _, _, basis = torch.linalg.svd(x_train - centre, full_matrices=False)
        for latent in args.latents:
            b = basis[:latent]
            rec = (((x_val - centre) @ b.T) @ b + centre).float().reshape(-1, 80, 4) * std + mean
            rows[f"{name}, L={latent}"] = (rec[..., :2] - val[..., :2]).norm(dim=-1).mean().item()
    positions = train[..., :2].reshape(len(train), -1).double()
    centre = positions.mean(0)
    _, _, basis = torch.linalg.svd(positions - centre, full_matrices=False)
    val_positions = val[..., :2].reshape(len(val), -1).double()
    for latent in args.latents:
        b = basis[:latent]
        rec = ((val_positions - centre) @ b.T) @ b + centre
        rows[f"positions alone in metres, L={latent}"] = (rec - val_positions).reshape(-1, 80, 2).norm(dim=-1).mean().item()
    print(f"{len(train)} training and {len(val)} validation trajectories; pooled position scale {pooled:.2f} m")
    for name, ade in rows.items():
        print(f"  PCA {name}: validation ADE {ade:.3f} m")
    result = {"train_trajectories": len(train), "val_trajectories": len(val), "pooled_position_scale_m": pooled,
              "pca_val_ade_m": rows}
    if args.vae is not None:
        vae, cfg, _ = load_stage(args.vae, "vae")
        with torch.no_grad():
            ade = float(vae.ade(val_traj, torch.ones(len(val_traj)), val_pose))
        result["vae"] = {"dir": str(args.vae), "latent_dim": cfg.vae.latent_dim, "val_ade_m": ade}
        print(f"  VAE {args.vae} (L={cfg.vae.latent_dim}): validation ADE {ade:.3f} m")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
