"""Trajectory VAE: one agent's 80-step future (x, y, cos, sin) <-> an L-dimensional latent.

Encoder: the waypoints are embedded, learnable query tokens are appended, a transformer encoder
(self-attention) runs over both, and the queries give mu and log-variance. Decoder: learnable
waypoint queries cross-attend to tokens projected from z and are projected back to waypoints.
Trajectories arrive z-normalised (mean/std buffers computed from training data: per channel, or
with `per_step` per waypoint and channel). With `frame = "agent"` every trajectory is first
expressed in its own agent's current frame (origin at the agent, x along its heading): then each
waypoint's statistics describe motion, not where the agent happens to stand, and a per-waypoint
scale weights the near-term points as much as the far ones (with one global scale, set by
neighbours tens of metres away, the first 0.1 s of the ego's plan was 2 m off). For the ego the
two frames coincide. Loss: MSE + lambda * MSE of forward temporal differences + beta * KL
(paper eq. 1), on the normalised trajectory.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import torch
import torch.nn as nn

from .layers import CrossBlock, TransformerBlock


@dataclass
class VAEConfig:
    n_embd: int = 128
    n_head: int = 4
    n_layer: int = 3  # encoder and decoder blocks each
    latent_dim: int = 10  # L
    n_query: int = 1  # learnable encoder queries
    n_memory: int = 4  # tokens the decoder's waypoint queries attend to, projected from z
    horizon: int = 80
    patch: int = 1  # waypoints per token (1 = one token per waypoint, the paper's layout)
    beta: float = 1e-6  # KL weight
    diff_weight: float = 0.01  # lambda, temporal-difference loss weight
    # "ego": trajectories in the ego frame, as they come; "agent": each in its agent's current frame
    frame: str = "ego"
    per_step: bool = False  # statistics per waypoint ([horizon][4]) instead of per channel ([4])
    # > 0: per channel, but x and y share one scale (their pooled std) and cos, sin are divided by
    # this, so the loss counts a metre of position error alike along and across and the headings
    # as a small share. Plain z-normalisation gives cos and sin (std 0.12, 0.18 in the agent frame)
    # the most weight, and per-waypoint statistics the first waypoints: with L = 10 a linear code
    # (PCA) reconstructs validation positions to 1.29 m and 1.59 m ADE in those two spaces, to
    # 0.10 m in this one (heading_norm 2.0; 0.02 m on the positions alone;
    # benchmarks/vae_linear_floor.py, benchmarks/results/vae-linear-floor.json). 0: as `per_step` says.
    heading_norm: float = 0.0
    # A linear path beside the transformers, both ways (flattened trajectory -> mu, logvar; z ->
    # trajectory), zero at the start: the best linear code is 0.1 m ADE here (above), and the
    # attention layers alone took 3,000 steps to get to half a metre. The transformers learn what
    # is left. A warm start from a VAE without it begins exactly where that VAE was.
    linear_skip: bool = False
    # After training (train-vae, train-all): re-express the latent dimensions to zero mean and unit
    # std over the training data (TrajectoryVAE.whiten_latents, `lap-model whiten-vae`), so that
    # LAP's one global latent scale fits every dimension. Not after a decoder- or encoder-only fit,
    # which must keep the latent space they fit to.
    whiten: bool = False
    # z-normalisation of (x, y, cos, sin); overwritten from data statistics before training
    traj_mean: list = field(default_factory=lambda: [10.0, 0.0, 0.0, 0.0])
    traj_std: list = field(default_factory=lambda: [20.0, 20.0, 1.0, 1.0])


def to_agent_frame(traj: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """[N, T, 4] (x, y, cos, sin) ego frame -> the frame of `pose` [N, 4] (x, y, cos, sin)."""
    c, s = pose[:, 2:3], pose[:, 3:4]
    dx, dy = traj[..., 0] - pose[:, 0:1], traj[..., 1] - pose[:, 1:2]
    x, y = c * dx + s * dy, -s * dx + c * dy
    ca, sa = traj[..., 2], traj[..., 3]
    return torch.stack([x, y, c * ca + s * sa, c * sa - s * ca], dim=-1)


def from_agent_frame(traj: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """The inverse of to_agent_frame."""
    c, s = pose[:, 2:3], pose[:, 3:4]
    x, y = traj[..., 0], traj[..., 1]
    ca, sa = traj[..., 2], traj[..., 3]
    return torch.stack([pose[:, 0:1] + c * x - s * y, pose[:, 1:2] + s * x + c * y, c * ca - s * sa, s * ca + c * sa], dim=-1)


class TrajectoryVAE(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        self.cfg = cfg
        self.n_embd, self.n_query, self.n_memory = cfg.n_embd, cfg.n_query, cfg.n_memory
        D, P = cfg.n_embd, cfg.patch
        assert cfg.horizon % P == 0
        T = cfg.horizon // P  # tokens
        self.patch, self.horizon = P, cfg.horizon
        assert cfg.frame in ("ego", "agent"), cfg.frame
        self.agent_frame = cfg.frame == "agent"
        self.register_buffer("traj_mean", torch.tensor(cfg.traj_mean, dtype=torch.float32))
        self.register_buffer("traj_std", torch.tensor(cfg.traj_std, dtype=torch.float32))
        self.inp = nn.Linear(4 * P, D)
        self.pos = nn.Parameter(torch.randn(1, T, D) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, cfg.n_query, D) * 0.02)
        self.enc = nn.ModuleList([TransformerBlock(D, cfg.n_head) for _ in range(cfg.n_layer)])
        self.enc_norm = nn.LayerNorm(D)
        self.to_stats = nn.Linear(cfg.n_query * D, 2 * cfg.latent_dim)
        self.from_z = nn.Linear(cfg.latent_dim, cfg.n_memory * D)
        self.wp_queries = nn.Parameter(torch.randn(1, T, D) * 0.02)
        self.dec = nn.ModuleList([CrossBlock(D, cfg.n_head) for _ in range(cfg.n_layer)])
        self.dec_norm = nn.LayerNorm(D)
        self.out = nn.Linear(D, 4 * P)
        self.linear_skip = cfg.linear_skip
        self.warm_start_optional = ("skip_enc.", "skip_dec.")  # train.warm_start: zero-started, may be absent
        if cfg.linear_skip:
            self.skip_enc = nn.Linear(4 * cfg.horizon, 2 * cfg.latent_dim)
            self.skip_dec = nn.Linear(cfg.latent_dim, 4 * cfg.horizon)
            for layer in (self.skip_enc, self.skip_dec):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    def encoder_parameters(self) -> list[nn.Parameter]:
        """The parameters that define the latent space (trajectory -> mu, logvar)."""
        parts = [self.inp, self.enc, self.enc_norm, self.to_stats] + ([self.skip_enc] if self.linear_skip else [])
        return [self.pos, self.queries] + [p for m in parts for p in m.parameters()]

    def to_model_frame(self, traj: torch.Tensor, pose: Optional[torch.Tensor]) -> torch.Tensor:
        """Ego-frame trajectories [N, T, 4] -> the frame this VAE works in (pose [N, 4]: each
        agent's current x, y, cos, sin in the ego frame; needed for frame "agent")."""
        if not self.agent_frame:
            return traj
        if pose is None:
            raise ValueError("this VAE works in each agent's frame: give the agents' current poses")
        return to_agent_frame(traj, pose)

    def encode_trajectories(self, traj: torch.Tensor, pose: Optional[torch.Tensor] = None):
        """Ego-frame trajectories [N, T, 4] metres -> mu, logvar."""
        return self.encode(self.normalize(self.to_model_frame(traj, pose)))

    def normalize(self, traj: torch.Tensor) -> torch.Tensor:
        return (traj - self.traj_mean) / self.traj_std

    def denormalize(self, traj_n: torch.Tensor) -> torch.Tensor:
        return traj_n * self.traj_std + self.traj_mean

    def encode(self, traj_n: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """[N, T, 4] normalised -> mu, logvar [N, L]."""
        N = traj_n.shape[0]
        tok = traj_n.reshape(N, self.horizon // self.patch, 4 * self.patch)
        h = torch.cat([self.inp(tok) + self.pos, self.queries.expand(N, -1, -1)], dim=1)
        for blk in self.enc:
            h = blk(h, None)
        q = self.enc_norm(h[:, -self.n_query :]).reshape(N, -1)
        stats = self.to_stats(q)
        if self.linear_skip:
            stats = stats + self.skip_enc(traj_n.reshape(N, -1))
        mu, logvar = stats.chunk(2, dim=-1)
        return mu, logvar.clamp(-30.0, 20.0)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """[N, L] -> [N, T, 4] normalised."""
        N = z.shape[0]
        mem = self.from_z(z).view(N, self.n_memory, self.n_embd)
        h = self.wp_queries.expand(N, -1, -1)
        for blk in self.dec:
            h = blk(h, mem)
        traj = self.out(self.dec_norm(h)).reshape(N, self.horizon, 4)
        if self.linear_skip:
            traj = traj + self.skip_dec(z).reshape(N, self.horizon, 4)
        return traj

    @torch.no_grad()
    def whiten_latents(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Re-express the latent space per dimension, z' = (z - mean) / std, in the layers that
        produce and consume it: the encoder's mu rows are shifted and divided, its log-variance
        shifted by -2 log std, the decoder's input weights multiplied by std (its bias takes the
        mean). The VAE maps every trajectory to the same reconstruction as before; only the
        coordinates change. Why: LAP diffuses in the latents over one global std (the paper's
        scaling), so a latent space whose dimensions differ in spread by orders of magnitude (a
        PCA-started one, `pca_init`) gives some dimensions a scale far above the diffusion's unit
        prior and drowns others in its noise (benchmarks/vae_latent_geometry.py)."""
        L = self.cfg.latent_dim
        mean, std = mean.to(self.traj_mean), std.to(self.traj_mean)
        encoders = [self.to_stats] + ([self.skip_enc] if self.linear_skip else [])
        for i, layer in enumerate(encoders):
            layer.weight[:L] /= std[:, None]
            layer.bias[:L] = (layer.bias[:L] - (mean if i == 0 else 0.0)) / std
        self.to_stats.bias[L:] -= 2.0 * std.log()  # the posterior's variance in the new units
        decoders = [self.from_z] + ([self.skip_dec] if self.linear_skip else [])
        for layer in decoders:  # each is linear in z: W (mean + std z') + b
            layer.bias += layer.weight @ mean
            layer.weight *= std[None, :]

    def forward(self, traj_n: torch.Tensor, sample: bool = True):
        mu, logvar = self.encode(traj_n)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        return self.decode(z), mu, logvar

    def loss(self, traj: torch.Tensor, weight: torch.Tensor, pose: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, dict]:
        """traj [N, T, 4] metres, ego frame; weight [N] (1 = a fully valid trajectory); pose [N, 4]."""
        x = self.normalize(self.to_model_frame(traj, pose))
        rec, mu, logvar = self(x)
        w = weight / weight.sum().clamp(min=1.0)
        mse = ((rec - x) ** 2).mean(dim=(1, 2))
        dmse = ((torch.diff(rec, dim=1) - torch.diff(x, dim=1)) ** 2).mean(dim=(1, 2))
        kl = 0.5 * (mu**2 + logvar.exp() - 1.0 - logvar).sum(-1)
        loss = (w * (mse + self.cfg.diff_weight * dmse + self.cfg.beta * kl)).sum()
        return loss, {"mse": (w * mse).sum().detach(), "kl": (w * kl).sum().detach()}

    @torch.no_grad()
    def ade(self, traj: torch.Tensor, weight: torch.Tensor, pose: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Mean reconstruction displacement error [m] of the posterior mean (frame-invariant)."""
        traj = self.to_model_frame(traj, pose)
        rec = self.denormalize(self(self.normalize(traj), sample=False)[0])
        d = (rec[..., :2] - traj[..., :2]).norm(dim=-1).mean(-1)
        return (d * weight).sum() / weight.sum().clamp(min=1.0)
