"""Training stages: VAE, waypoint teacher, LAP. Resumable, periodic validation, EMA, DDP-ready.

Run single-process on CPU by default; under `torchrun --nproc_per_node N` each rank reads its own
shards and gradients are averaged by DistributedDataParallel (gloo on CPU, nccl on GPU).
Checkpoints: <out>/<stage>.ckpt (resumable: model, EMA, optimiser, step, RNG, config) and
<out>/<stage>.pt (final EMA weights + config + validation metrics).
"""
from __future__ import annotations

import copy
from dataclasses import replace
import hashlib
import json
import math
import os
import time
from pathlib import Path
from typing import Callable, Dict

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from tqdm import tqdm

from lap_vehicle.features.builder import MODEL_INPUT_KEYS

from .augment import perturb_ego
from .configs import Config, config_from_dict, config_to_dict
from .data import ShardLoader, shard_files
from .dpm_solver import DPMSolver
from .export import LAPSampler, WaypointSampler, fingerprint_files
from .lap import LatentPlanner
from .scene_encoder import current_states
from .vae import TrajectoryVAE, to_agent_frame
from .waypoint_planner import WaypointPlanner

STAGES = ("vae", "teacher", "lap")


# ----------------------------------------------------------------------------- distributed
def dist_info():
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def maybe_init_distributed(device: str) -> bool:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        return True
    return False


# ----------------------------------------------------------------------------- helpers
def features(batch: Dict[str, torch.Tensor], device: str) -> Dict[str, torch.Tensor]:
    return {k: batch[k].to(device) for k in MODEL_INPUT_KEYS}


class _Loss(nn.Module):
    """Calls `loss` through forward so DistributedDataParallel sees the pass and syncs gradients."""

    def __init__(self, model: nn.Module, fn: Callable):
        super().__init__()
        self.model = model
        self.fn = fn

    def forward(self, batch):
        return self.fn(self.model, batch)


def lr_at(step: int, cfg) -> float:
    total = max(1, cfg.steps)
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    p = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, p))))


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, step: int, decay: float) -> None:
    d = min(decay, (1.0 + step) / (10.0 + step))
    for pe, pm in zip(ema.parameters(), model.parameters()):
        pe.lerp_(pm.detach(), 1.0 - d)
    for be, bm in zip(ema.buffers(), model.buffers()):
        be.copy_(bm)


def cpu_has_bf16() -> bool:
    """Whether this CPU computes bfloat16 matmuls natively (AVX512-BF16 or AMX). Without them torch
    emulates bf16, and autocast makes training several times slower instead of faster (an AVX2-only
    EPYC here: more than 4 s per LAP step against about 1 s in fp32). Private torch probes: when
    they are missing, assume yes and stay quiet."""
    probes = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    probes = [p for p in probes if p is not None]
    return not probes or any(p() for p in probes)


def atomic_save(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_stage(out_dir: Path, stage: str, device: str = "cpu"):
    """(model with final EMA weights, config, metadata) of a finished stage."""
    ck = torch.load(Path(out_dir) / f"{stage}.pt", map_location=device, weights_only=False)
    cfg = config_from_dict(ck["config"])
    model = build_model(stage, cfg).to(device)
    model.load_state_dict(ck["model"])
    return model.eval(), cfg, ck


def build_model(stage: str, cfg: Config) -> nn.Module:
    if stage == "vae":
        return TrajectoryVAE(cfg.vae)
    if stage == "teacher":
        return WaypointPlanner(cfg.teacher)
    if stage == "lap":
        return LatentPlanner(cfg.lap)
    raise KeyError(stage)


@torch.no_grad()
def warm_start(model: nn.Module, state: Dict[str, torch.Tensor]) -> list[str]:
    """Load a finished stage's weights into a model whose inputs may have grown.

    A weight that is wider in its last (input) dimension keeps the old columns and gets zeros in
    the new ones, so the warm-started network computes exactly what the old one did until training
    moves the new weights (how the ISI input grew from 4 to 7 columns). Any other mismatch is an
    error: the two networks are not the same architecture. Returns the names that were widened.
    """
    own = model.state_dict()
    # parts a model may add at zero (TrajectoryVAE's linear skip): absent in the checkpoint, they
    # keep their zero start and the network computes what the old one did
    optional = getattr(model, "warm_start_optional", ())
    missing = sorted(n for n in set(own) - set(state) if not n.startswith(optional))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"warm start: the checkpoint is another architecture (missing {missing[:4]}, "
                         f"unexpected {unexpected[:4]}); start this stage from scratch instead")
    widened = []
    for name, old in state.items():
        new = own[name]
        if new.shape == old.shape:
            new.copy_(old)
        elif new.dim() == old.dim() == 2 and new.shape[0] == old.shape[0] and new.shape[1] > old.shape[1]:
            new.zero_()
            new[:, : old.shape[1]] = old
            widened.append(name)
        else:
            raise ValueError(f"warm start: {name} is {tuple(old.shape)} in the checkpoint and {tuple(new.shape)} here")
    return widened


# ----------------------------------------------------------------------------- per-stage losses
def vae_batch(batch, device):
    """(trajectories [N, 80, 4] ego frame, weights [N], current poses [N, 4]) of every agent slot."""
    tgt = batch["target"].to(device)
    B, A = tgt.shape[:2]
    traj = tgt.reshape(B * A, 80, 4)
    w = batch["target_valid"].to(device).all(-1).reshape(-1).float()
    f = {k: batch[k].to(device) for k in ("neighbor_agents_past", "neighbor_agents_mask")}
    pose, _ = current_states(f, A - 1)
    return traj, w, pose.reshape(B * A, 4)


def _vae_loss(model, batch):
    traj, w, pose = batch
    keep = w > 0  # train on the fully valid trajectories only (training-time gather is fine)
    return model.loss(traj[keep], w[keep], pose[keep])


def _teacher_loss(model, batch):
    f, tgt, valid = batch
    return model.loss(f, tgt, valid)


def _lap_loss(model, batch):
    f, z0, w, feat = batch
    return model.loss(f, z0, w, feat)


class LatentTargets:
    """Frozen VAE + teacher: a batch -> (features, scaled z0, agent weights, alignment targets)."""

    def __init__(self, vae: TrajectoryVAE, teacher: WaypointPlanner | None, latent_std: float, device: str):
        self.vae, self.teacher, self.latent_std, self.device = vae.eval(), teacher, latent_std, device
        for p in self.vae.parameters():
            p.requires_grad_(False)
        if teacher is not None:
            teacher.eval()
            for p in teacher.parameters():
                p.requires_grad_(False)

    @torch.no_grad()
    def __call__(self, batch):
        f = features(batch, self.device)
        tgt = batch["target"].to(self.device)
        B, A = tgt.shape[:2]
        traj, w_flat, pose = vae_batch(batch, self.device)  # every agent slot, as the VAE was trained
        keep = w_flat > 0  # only fully valid futures have a meaningful latent
        w = w_flat.view(B, A)
        mu, logvar = self.vae.encode_trajectories(traj[keep], pose[keep])
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)  # z0 ~ q(z | T)
        z0 = torch.zeros(B * A, mu.shape[-1], device=self.device)
        z0[keep] = z / self.latent_std
        z0 = z0.view(B, A, -1)
        feat = self.teacher.features(f, tgt) if self.teacher is not None else None
        return f, z0, w, feat


# ----------------------------------------------------------------------------- validation
@torch.no_grad()
def validate(stage: str, model: nn.Module, val_batches, device: str, aux=None, sample: bool = True) -> dict:
    model.eval()
    sums: Dict[str, float] = {}
    n = 0
    for b in val_batches:
        if stage == "vae":
            traj, w, pose = vae_batch(b, device)
            torch.manual_seed(0)
            loss, logs = model.loss(traj, w, pose)
            A = b["target"].shape[1]
            logs = {**logs, "ade_m": model.ade(traj, w, pose),
                    "ego_ade_m": model.ade(traj.view(-1, A, 80, 4)[:, 0], w.view(-1, A)[:, 0], pose.view(-1, A, 4)[:, 0])}
        elif stage == "teacher":
            torch.manual_seed(0)
            loss, logs = model.loss(features(b, device), b["target"].to(device), b["target_valid"].to(device))
        else:
            torch.manual_seed(0)
            loss, logs = model.loss(*aux(b))
        logs["loss"] = loss
        for k, v in logs.items():
            sums[k] = sums.get(k, 0.0) + float(v)
        n += 1
    out = {k: v / max(1, n) for k, v in sums.items()}
    if sample and stage in ("teacher", "lap") and val_batches:
        out.update(sample_metrics(stage, model, val_batches[0], device, aux))
    return out


@torch.no_grad()
def sample_metrics(stage, model, batch, device, aux=None, k: int = 4) -> dict:
    """Ego ADE/FDE of sampled plans (mean over K and min over K) on one validation batch."""
    if stage == "teacher":
        sampler = WaypointSampler(model, DPMSolver(model.cfg.solver_steps, model.cfg.solver_order, multistep=True), k,
                                  model.cfg.noise_scale)
    else:
        sampler = LAPSampler(model, aux.vae, DPMSolver(model.cfg.solver_steps, model.cfg.solver_order), k)
    torch.manual_seed(0)
    traj = sampler(features(batch, device))["trajectories"][:, :, 0, :, :2]  # [B, K, 80, 2]
    gt = batch["target"].to(device)[:, None, 0, :, :2]
    d = (traj - gt).norm(dim=-1)
    ade, fde = d.mean(-1), d[..., -1]
    return {"sample_ego_ade_m": float(ade.mean()), "sample_ego_minade_m": float(ade.min(1).values.mean()),
            "sample_ego_fde_m": float(fde.mean()), "sample_ego_minfde_m": float(fde.min(1).values.mean())}


# ----------------------------------------------------------------------------- data statistics
# Smallest per-waypoint scale: 0.5 m for x, y and 0.05 for cos, sin. Lateral motion over the
# first 0.1 s spreads by centimetres; a scale that small would make centimetre errors cost more
# than metres at 8 s.
PER_STEP_STD_FLOOR = (0.5, 0.5, 0.05, 0.05)


@torch.no_grad()
def trajectory_stats(loader_iter, n_batches: int, frame: str = "ego", per_step: bool = False,
                     heading_norm: float = 0.0):
    """Normalisation statistics of the fully valid trajectories, in the VAE's frame: per channel
    ([4] lists), per waypoint and channel ([80][4] lists, the std floored at PER_STEP_STD_FLOOR),
    or with `heading_norm` > 0 per channel with one shared position scale (VAEConfig.heading_norm)."""
    xs = []
    for _ in range(n_batches):
        traj, w, pose = vae_batch(next(loader_iter), "cpu")
        keep = w > 0
        traj = to_agent_frame(traj[keep], pose[keep]) if frame == "agent" else traj[keep]
        xs.append(traj)
    x = torch.cat(xs)  # [N, 80, 4]
    if heading_norm > 0.0:
        if per_step:
            raise ValueError("heading_norm > 0 sets per-channel statistics: leave per_step off (--no-vae-per-step)")
        x = x.reshape(-1, 4)
        position = float(x[:, :2].std(0).pow(2).mean().sqrt())  # [m] pooled over x and y
        return x.mean(0).tolist(), [position, position, heading_norm, heading_norm]
    if not per_step:
        x = x.reshape(-1, 4)
        return x.mean(0).tolist(), x.std(0).clamp(min=1e-3).tolist()
    floor = torch.tensor(PER_STEP_STD_FLOOR)
    return x.mean(0).tolist(), torch.maximum(x.std(0), floor).tolist()


PCA_INIT_LOGVAR = -6.0  # the encoder's log-variance at the start (sigma 0.05): as nearly deterministic as PCA


@torch.no_grad()
def pca_init(vae: TrajectoryVAE, loader_iter, n_batches: int) -> float:
    """Start a VAE's linear skip (VAEConfig.linear_skip) at the best linear code: the first L
    principal components of the normalised training trajectories, the encoder's half projecting
    onto them and the decoder's adding them back; the log-variance starts at PCA_INIT_LOGVAR and
    the transformers' output layers at zero, so the VAE starts as that code. The transformers
    learn what the components leave. Returns the share of the variance they explain."""
    xs = []
    for _ in range(n_batches):
        traj, w, pose = vae_batch(next(loader_iter), "cpu")
        keep = w > 0
        xs.append(vae.normalize(vae.to_model_frame(traj[keep], pose[keep])).reshape(int(keep.sum()), -1))
    x = torch.cat(xs).double()
    centre = x.mean(0)
    _, singular, basis = torch.linalg.svd(x - centre, full_matrices=False)
    L = vae.cfg.latent_dim
    components = basis[:L]  # [L, 4T]
    vae.skip_enc.weight.zero_()
    vae.skip_enc.bias.zero_()
    vae.skip_enc.weight[:L] = components.float()
    vae.skip_enc.bias[:L] = -(components @ centre).float()
    vae.skip_enc.bias[L:] = PCA_INIT_LOGVAR
    vae.skip_dec.weight.copy_(components.T.float())
    vae.skip_dec.bias.copy_(centre.float())
    for layer in (vae.to_stats, vae.out):  # the transformers' outputs start at zero: exactly PCA
        layer.weight.zero_()
        layer.bias.zero_()
    return float(singular[:L].pow(2).sum() / singular.pow(2).sum())


@torch.no_grad()
def whiten_vae(vae_dir: str | Path, data_dir: str | Path, out_dir: str | Path, n_batches: int = 64) -> dict:
    """DIR/vae.pt with its latent dimensions re-expressed to zero mean and unit std over the
    training trajectories (TrajectoryVAE.whiten_latents): the same reconstructions, a latent
    space whose dimensions all have the diffusion prior's scale. Writes out_dir/vae.pt (its
    history records the step) and returns the per-dimension std before and after."""
    vae, cfg, ck = load_stage(Path(vae_dir), "vae")
    loader = iter(ShardLoader(data_dir, cfg.train.batch_size, "train", seed=2))
    mu = posterior_means(vae, loader, n_batches)
    mean, std = mu.mean(0), mu.std(0)
    if float(std.min()) <= 0.0:
        raise ValueError(f"{vae_dir}/vae.pt: latent dimension {int(std.argmin())} does not vary over the data; "
                         "it cannot be whitened (a VAE whose latent collapsed needs retraining)")
    vae.whiten_latents(mean, std)
    after = posterior_means(vae, loader, 8).std(0)  # batches the statistics did not come from
    record = {"whitened": {"from": str(vae_dir), "std_before": std.tolist(), "mean_before": mean.tolist()}}
    out = {**ck, "model": vae.state_dict(), "history": list(ck.get("history", [])) + [record]}
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    atomic_save(out, Path(out_dir) / "vae.pt")
    return {"std_before": std.tolist(), "std_after": after.tolist()}


def alignment_head_trained(ck: dict) -> bool:
    """False for a LAP checkpoint unpacked from an artifact that carried no alignment head
    (model/from_artifact.py unpack): its head is random until training runs."""
    return not any(h.get("alignment_head") == "fresh" for h in ck.get("history", []))


def revalidate(ckpt_dir: str | Path, val_dir: str | Path, device: str = "cpu") -> dict:
    """Re-measure a finished LAP stage (ckpt_dir/lap.pt) against the VAE and teacher now beside it,
    and store the metrics in lap.pt.

    A decoder refined with `train-vae --vae-decoder-only` keeps LAP's latent space, so the LAP
    network needs no retraining; but its plans decode differently, and the metrics it was
    validated with (the sampled plans' ego ADE, which gates the driving HIL tests) describe the
    old decoder. Export writes lap.pt's metrics into the artifact, so they must be re-measured
    first. Same batches and seeds as training's validation: with an unchanged VAE the stored
    metrics come back exactly."""
    ckpt_dir = Path(ckpt_dir)
    lap, cfg, ck = load_stage(ckpt_dir, "lap", device)
    vae, vae_cfg, _ = load_stage(ckpt_dir, "vae", device)
    if config_to_dict(vae_cfg)["vae"] != ck["config"]["vae"]:
        raise ValueError(f"{ckpt_dir}/vae.pt has another VAE config (frame, normalisation or size) than the one "
                         f"{ckpt_dir}/lap.pt was trained with: its latents are not LAP's; refine a decoder with "
                         "train-vae --init-from <LAP's VAE> --vae-decoder-only")
    teacher = load_stage(ckpt_dir, "teacher", device)[0] if (ckpt_dir / "teacher.pt").exists() else None
    aux = LatentTargets(vae, teacher, cfg.lap.latent_std, device)
    val_batches = ShardLoader(val_dir, cfg.train.batch_size, "all").fixed_batches(cfg.train.val_batches)
    if not val_batches:
        raise ValueError(f"{val_dir}: no validation samples")
    metrics = validate("lap", lap, val_batches, device, aux, sample=True)
    record = {"vae_sha256": hashlib.sha256((ckpt_dir / "vae.pt").read_bytes()).hexdigest(), "val_data": str(val_dir)}
    if not alignment_head_trained(ck):
        # the alignment term (and the loss that sums it) would measure a random projection
        record["not_measured"] = {"align": "alignment head untrained (unpacked without one)", "loss": "includes align"}
        metrics = {k: v for k, v in metrics.items() if k not in record["not_measured"]}
    ck["metrics"] = metrics
    ck["history"] = list(ck.get("history", [])) + [{"step": ck["step"], "revalidated": record, "wall_s": 0.0, **metrics}]
    atomic_save(ck, ckpt_dir / "lap.pt")
    return metrics


@torch.no_grad()
def posterior_means(vae: TrajectoryVAE, loader_iter, n_batches: int) -> torch.Tensor:
    """[N, L] the VAE's posterior means of the fully valid trajectories of n_batches batches."""
    mus = []
    for _ in range(n_batches):
        traj, w, pose = vae_batch(next(loader_iter), "cpu")
        mus.append(vae.encode_trajectories(traj[w > 0], pose[w > 0])[0])
    return torch.cat(mus)


def latent_std(vae: TrajectoryVAE, loader_iter, n_batches: int) -> float:
    return float(posterior_means(vae, loader_iter, n_batches).std())


# ----------------------------------------------------------------------------- the loop
def train_stage(stage: str, cfg: Config, data_dir: str | Path, out_dir: str | Path, steps: int | None = None,
                val_dir: str | Path | None = None, init_from: str | Path | None = None,
                device: str = "cpu", progress: bool = True, log: Callable[[str], None] | None = None) -> dict:
    assert stage in STAGES
    log = log or (lambda msg: print(msg, flush=True))
    out_dir = Path(out_dir)
    distributed = maybe_init_distributed(device)
    rank, world = dist_info()
    tc = cfg.train
    per_stage = {"vae": tc.vae_steps, "teacher": tc.teacher_steps, "lap": tc.lap_steps}[stage]
    total = steps or per_stage or tc.steps
    tc = copy.deepcopy(tc)
    tc.steps = total
    torch.set_num_threads(tc.num_threads)
    if tc.amp == "bf16" and device.startswith("cpu") and not cpu_has_bf16():
        log("warning: --amp bf16 on a CPU without bf16 instructions (no AVX512-BF16, no AMX): torch emulates "
            "bfloat16 here, so training runs several times slower than in fp32; leave out --amp")
    torch.manual_seed(tc.seed + rank)
    np.random.seed(tc.seed + rank)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / f"{stage}.ckpt"
    files = shard_files(data_dir)
    fingerprint = fingerprint_files(files)

    train_loader = ShardLoader(data_dir, tc.batch_size, "train", rank, world, seed=tc.seed, refresh=True)
    it = iter(train_loader)
    if val_dir:
        val_batches = ShardLoader(val_dir, tc.batch_size, "all").fixed_batches(tc.val_batches)
    else:
        val_batches = ShardLoader(data_dir, tc.batch_size, "val").fixed_batches(tc.val_batches)
    if not val_batches:
        log("warning: no validation samples (all seeds hashed to train); validating on train batches")
        val_batches = ShardLoader(data_dir, tc.batch_size, "train").fixed_batches(tc.val_batches)

    resume = torch.load(ckpt_path, map_location=device, weights_only=False) if ckpt_path.exists() else None
    if resume is not None:
        cfg = config_from_dict(resume["config"])
    aux = None
    init_ck = None
    if resume is None and init_from is not None:
        init_ck = torch.load(Path(init_from) / f"{stage}.pt", map_location=device, weights_only=False)
    if stage == "vae" and init_ck is not None:
        # the warm-started encoder is only valid with the normalisation it was trained with
        # (a linear skip asked for now is added at zero: VAEConfig.linear_skip)
        trained = config_from_dict(init_ck["config"]).vae
        cfg.vae = replace(trained, linear_skip=trained.linear_skip or cfg.vae.linear_skip)
    elif stage == "vae" and resume is None:
        cfg.vae.traj_mean, cfg.vae.traj_std = trajectory_stats(
            iter(ShardLoader(data_dir, tc.batch_size, "train", seed=1)), 8, cfg.vae.frame, cfg.vae.per_step,
            cfg.vae.heading_norm)
    if stage == "lap":
        vae, vae_cfg, _ = load_stage(out_dir, "vae", device)
        teacher, _, _ = load_stage(out_dir, "teacher", device) if (out_dir / "teacher.pt").exists() else (None, None, None)
        if teacher is None:
            log("warning: no teacher.pt: training LAP without feature alignment")
        cfg.vae = vae_cfg.vae
        if resume is None:
            measured = latent_std(vae, iter(ShardLoader(data_dir, tc.batch_size, "train", seed=2)), 8)
            cfg.lap.latent_std = measured
            if init_ck is not None and cfg.train.keep_latent_std:
                cfg.lap.latent_std = config_from_dict(init_ck["config"]).lap.latent_std
                log(f"[lap] keeping the warm start's latent std {cfg.lap.latent_std:.4f} (this VAE's: {measured:.4f})")
            if teacher is not None:
                cfg.lap.teacher_dim = teacher.cfg.dit.n_embd
        aux = LatentTargets(vae, teacher, cfg.lap.latent_std, device)

    model = build_model(stage, cfg).to(device)
    if stage == "vae" and resume is None and init_ck is None and cfg.vae.linear_skip:
        explained = pca_init(model, iter(ShardLoader(data_dir, tc.batch_size, "train", seed=1)), 32)
        log(f"[vae] linear skip initialised from the training trajectories' PCA ({explained:.4f} of the variance)")
    decoder_only = stage == "vae" and cfg.train.vae_decoder_only
    encoder_only = stage == "vae" and cfg.train.vae_encoder_only
    if decoder_only and encoder_only:
        raise ValueError("--vae-decoder-only and --vae-encoder-only exclude each other")
    if decoder_only:
        if resume is None and init_from is None:
            raise ValueError("--vae-decoder-only refines a trained VAE's decoder: give the VAE to refine with "
                             "--init-from DIR (DIR/vae.pt)")
        for p in model.encoder_parameters():
            p.requires_grad_(False)
    if encoder_only:
        # The decoder defines the latent space a trained LAP samples in; an encoder fitted to it
        # (here: to the decoder of a shipped artifact, which carries no encoder) gives LAP its
        # training targets in that same space.
        if resume is None and init_from is None:
            raise ValueError("--vae-encoder-only fits an encoder to a trained VAE's decoder: give that VAE with "
                             "--init-from DIR (DIR/vae.pt, e.g. from lap-model unpack)")
        encoder = {id(p) for p in model.encoder_parameters()}
        for p in model.parameters():
            if id(p) not in encoder:
                p.requires_grad_(False)
    ema = copy.deepcopy(model).eval()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=tc.lr,
                            weight_decay=tc.weight_decay)
    step, history, best = 0, [], None
    if init_ck is not None:
        widened = warm_start(model, init_ck["model"])
        ema.load_state_dict(model.state_dict())
        history = [{"step": 0, "warm_start": str(init_from), "from_step": init_ck["step"], "widened": widened,
                    "decoder_only": decoder_only, "encoder_only": encoder_only,
                    "wall_s_before": round(init_ck.get("wall_s", 0.0), 1)}]
        log(f"[{stage}] warm start from {init_from}/{stage}.pt (step {init_ck['step']}); widened {widened}")
    if resume is not None:
        model.load_state_dict(resume["model"])
        ema.load_state_dict(resume["ema"])
        opt.load_state_dict(resume["opt"])
        step, history = resume["step"], resume["history"]
        torch.set_rng_state(resume["rng"])
        for _ in range(step % 97):  # different batches than a fresh start, cheap to reproduce
            next(it)
        log(f"[{stage}] resumed at step {step}")
    if distributed:
        for p in model.parameters():  # identical start on every rank
            dist.broadcast(p.data, 0)
    fn = {"vae": _vae_loss, "teacher": _teacher_loss, "lap": _lap_loss}[stage]
    wrapped: nn.Module = _Loss(model, fn)
    if distributed:
        wrapped = nn.parallel.DistributedDataParallel(wrapped)

    perturbation_rng = torch.Generator().manual_seed(tc.seed + 7919 * (rank + 1) + step)

    def make_batch(b):
        # The VAE sees the perturbed targets too: the latent planner is trained on their latents,
        # and a VAE that never saw a recovery curve reconstructs it 3x worse (ego ADE 1.9 m against
        # 0.6 m on val4k; model/results_notes/2026-12-14-s8.md).
        b = perturb_ego(b, tc.state_perturbation, perturbation_rng)
        if stage == "vae":
            return vae_batch(b, device)
        if stage == "teacher":
            return features(b, device), b["target"].to(device), b["target_valid"].to(device)
        return aux(b)

    def save(final: bool, metrics: dict | None = None):
        if rank != 0:
            return
        fingerprint = fingerprint_files(shard_files(data_dir))  # the shards present now
        state = {"stage": stage, "config": config_to_dict(cfg), "model": model.state_dict(), "ema": ema.state_dict(),
                 "opt": opt.state_dict(), "step": step, "history": history, "rng": torch.get_rng_state(),
                 "data_fingerprint": fingerprint, "world_size": world}
        atomic_save(state, ckpt_path)
        if final:
            atomic_save({"stage": stage, "config": config_to_dict(cfg), "model": ema.state_dict(), "step": step,
                         "metrics": metrics or {}, "history": history, "data_fingerprint": fingerprint,
                         "wall_s": sum(h.get("wall_s", 0.0) for h in history if "wall_s" in h)}, out_dir / f"{stage}.pt")

    bar = tqdm(total=total, initial=step, desc=f"{stage}", disable=not progress or rank != 0, dynamic_ncols=True)
    t0 = time.time()
    metrics: dict = {}
    while step < total:
        model.train()
        for g in opt.param_groups:
            g["lr"] = lr_at(step, tc)
        batch = make_batch(next(it))  # targets in fp32: the frozen VAE and teacher are not autocast
        with torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=tc.amp == "bf16"):
            loss, logs = wrapped(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        step += 1
        ema_update(ema, model, step, tc.ema)
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss.detach()):.4f}", **{k: f"{float(v):.4f}" for k, v in logs.items()})
        if step % tc.val_every == 0 or step == total:
            metrics = validate(stage, ema, val_batches, device, aux, sample=(step == total)) if rank == 0 else {}
            wall = time.time() - t0
            t0 = time.time()
            history.append({"step": step, "train_loss": float(loss.detach()), "grad_norm": float(gn), "wall_s": wall, **metrics})
            if rank == 0:
                log(f"[{stage}] step {step} train {float(loss.detach()):.4f} " + json.dumps({k: round(v, 4) for k, v in metrics.items()}))
        if step % tc.ckpt_every == 0 or step == total:
            save(final=step == total, metrics=metrics)
    bar.close()
    if not history or history[-1]["step"] != step or not (out_dir / f"{stage}.pt").exists():
        # nothing ran (a finished or stopped-early run resumed with --steps <its step>): finalise
        metrics = validate(stage, ema, val_batches, device, aux) if rank == 0 else {}
        if rank == 0:
            history.append({"step": step, "wall_s": 0.0, **metrics})
        save(final=True, metrics=metrics)
    if stage == "vae" and cfg.vae.whiten and not (decoder_only or encoder_only) and rank == 0:
        spread = whiten_vae(out_dir, data_dir, out_dir)["std_before"]
        log(f"[vae] latent dimensions whitened (their std was {min(spread):.3f} to {max(spread):.3f})")
    result = {"stage": stage, "step": step, "metrics": metrics, "out": str(out_dir), "world_size": world}
    if distributed:
        # the ranks must hold identical weights after every step; prove it at the end
        with torch.no_grad():
            flat = torch.cat([p.detach().double().reshape(-1) for p in model.parameters()])
            sums = torch.stack([flat.sum(), (flat * (torch.arange(flat.numel(), dtype=torch.float64) % 7.0)).sum()])
        gathered = [torch.zeros_like(sums) for _ in range(world)]
        dist.all_gather(gathered, sums)
        result["rank_checksums"] = [g.tolist() for g in gathered]
        if rank == 0:
            (out_dir / f"{stage}.ddp.json").write_text(json.dumps(result, indent=1))
        dist.barrier()
    return result
