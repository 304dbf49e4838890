"""What a VAE's latent space looks like to the diffusion planner that samples in it.

    python benchmarks/vae_latent_geometry.py --val-data data/val2k --vae checkpoints/unpacked checkpoints/v6/vae

LAP diffuses in the VAE's posterior means divided by one global std (the paper's scaling,
`LAPConfig.latent_std`) and drives the first second of the decoded ego plan (the tracker fits
it). Two VAEs with the same reconstruction ADE can differ in both of the things that matter then:
- the spread of the latent dimensions in that scaled space: the VP diffusion's prior is N(0, 1) in
  every dimension, so a dimension with std 3 is under-dispersed at the start of sampling and one
  with std 0.03 is drowned in noise until the last steps;
- how far a latent error of a given size moves the decoded trajectory, near term and far: the
  planner's sampling error is a latent error, so this maps it to metres and to m/s.

Per VAE (DIR/vae.pt), on the validation agents with a fully valid future:
- the std of each scaled latent dimension (sorted), and the ratio of the largest to the smallest;
- reconstruction (posterior mean) error of the positions over 0-1 s, 1-3 s, 3-8 s [m] and of the
  speed at 0.5 s and 1 s [m/s], for every agent and for the ego alone;
- the same errors after adding Gaussian noise of std `--noise` to the scaled latent (each draw
  seeded), against the clean reconstruction: what a sampling error of that size does.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

HORIZON_WINDOWS = {"0-1s": (0, 10), "1-3s": (10, 30), "3-8s": (30, 80)}  # waypoint index ranges, 0.1 s steps
SPEED_AT = {"0.5s": 5, "1s": 10}  # waypoint index where the speed is read
STEP_S = 0.1  # s between waypoints


def speed(traj: torch.Tensor, index: int) -> torch.Tensor:
    """Speed [m/s] around waypoint `index` of [N, 80, >=2] positions (centred difference; the
    first waypoint is 0.1 s ahead of the current pose, which is not in the trajectory)."""
    return (traj[:, index + 1, :2] - traj[:, index - 1, :2]).norm(dim=-1) / (2 * STEP_S)


def errors(pred: torch.Tensor, ref: torch.Tensor) -> dict:
    """Position error per horizon window [m] and speed error [m/s], means over agents."""
    d = (pred[..., :2] - ref[..., :2]).norm(dim=-1)
    out = {f"pos_{name}_m": float(d[:, a:b].mean()) for name, (a, b) in HORIZON_WINDOWS.items()}
    out.update({f"speed_{name}_mps": float((speed(pred, i) - speed(ref, i)).abs().mean()) for name, i in SPEED_AT.items()})
    return out


@torch.no_grad()
def geometry(vae, traj: torch.Tensor, pose: torch.Tensor, is_ego: torch.Tensor, noise: float, draws: int) -> dict:
    local = vae.to_model_frame(traj, pose)  # the VAE's own frame; the errors below are frame-invariant
    mu, _ = vae.encode(vae.normalize(local))
    latent_scale = float(mu.std())  # the planner's scale: the global std of the posterior means (train.latent_std)
    scaled = mu / latent_scale
    dim_std = scaled.std(0).sort(descending=True).values
    rec = vae.denormalize(vae.decode(mu))
    result = {
        "latent_scale": latent_scale,
        "scaled_dim_std": [round(float(s), 4) for s in dim_std],
        "scaled_dim_std_ratio": float(dim_std[0] / dim_std[-1].clamp(min=1e-9)),
        "reconstruction": errors(rec, local),
        "reconstruction_ego": errors(rec[is_ego], local[is_ego]),
    }
    perturbed, perturbed_ego = [], []
    for draw in range(draws):
        gen = torch.Generator().manual_seed(draw)
        z = (scaled + noise * torch.randn(scaled.shape, generator=gen)) * latent_scale
        moved = vae.denormalize(vae.decode(z))
        perturbed.append(errors(moved, rec))
        perturbed_ego.append(errors(moved[is_ego], rec[is_ego]))
    mean = lambda rows: {k: sum(r[k] for r in rows) / len(rows) for k in rows[0]}  # noqa: E731
    result[f"latent_noise_{noise:g}"] = mean(perturbed)
    result[f"latent_noise_{noise:g}_ego"] = mean(perturbed_ego)
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--val-data", required=True, help="validation shards")
    ap.add_argument("--vae", type=Path, nargs="+", required=True, help="checkpoint directories holding vae.pt")
    ap.add_argument("--batches", type=int, default=64, help="validation batches of 32 samples")
    ap.add_argument("--noise", type=float, default=0.1, help="latent noise std, in the planner's scaled units")
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from model.data import ShardLoader
    from model.train import load_stage, vae_batch

    it = iter(ShardLoader(args.val_data, 32, "all", seed=3))
    trajs, poses, egos = [], [], []
    for _ in range(args.batches):
        batch = next(it)
        traj, w, pose = vae_batch(batch, "cpu")
        agents = batch["target"].shape[1]
        ego = torch.zeros(len(w), dtype=torch.bool)
        ego[::agents] = True  # slot 0 of each sample
        keep = w > 0
        trajs.append(traj[keep]), poses.append(pose[keep]), egos.append(ego[keep])
    traj, pose, is_ego = torch.cat(trajs), torch.cat(poses), torch.cat(egos)
    print(f"{len(traj)} validation trajectories ({int(is_ego.sum())} ego)")
    results = {}
    for vae_dir in args.vae:
        vae, _, _ = load_stage(vae_dir, "vae")
        row = geometry(vae, traj, pose, is_ego, args.noise, args.draws)
        results[str(vae_dir)] = row
        print(f"\n{vae_dir}: scaled latent std per dimension {row['scaled_dim_std']} (max/min {row['scaled_dim_std_ratio']:.0f})")
        for key in ("reconstruction", "reconstruction_ego", f"latent_noise_{args.noise:g}", f"latent_noise_{args.noise:g}_ego"):
            print(f"  {key:24s} " + "  ".join(f"{k} {v:.3f}" for k, v in row[key].items()))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        command = "python benchmarks/vae_latent_geometry.py " + " ".join(sys.argv[1:] if argv is None else argv)
        args.json.write_text(json.dumps({"command": command, "val_trajectories": len(traj), "noise": args.noise,
                                         "vae": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
