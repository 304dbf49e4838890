"""LAP latent planner: a DiT over the (1+M) VAE latents, conditioned on the scene.

z0 prediction under the VP schedule; cross-attention to the scene tokens; adaLN from route encoding
+ time; initial-state injection; navigation dropout (p) for classifier-free guidance; fine-grained
feature alignment of DiT block k, through a projection head, to the waypoint-space teacher's block
output on the clean trajectory (L2, weight alpha). Latents are scaled by 1/global std.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn as nn

from lap_vehicle.features.builder import NUM_PREDICTED

from .dit import DiT, DiTConfig
from .dpm_solver import T_END, VPSchedule
from .layers import MLP
from .scene_encoder import RouteEncoder, SceneEncoder, SceneEncoderConfig, initial_state
from .waypoint_planner import FUTURE_MEAN, FUTURE_STD


@dataclass
class LAPConfig:
    encoder: SceneEncoderConfig = field(default_factory=SceneEncoderConfig)
    dit: DiTConfig = field(default_factory=lambda: DiTConfig(token_dim=10))
    n_predicted: int = NUM_PREDICTED  # M
    latent_dim: int = 10  # L, must equal the VAE's
    latent_std: float = 1.0  # global std of the VAE posterior means; set from data before training
    p_uncond: float = 0.1  # navigation dropout
    p_state_drop: float = 0.3  # ego-velocity dropout in ISI (training; only with dit.isi_dim 7)
    align_weight: float = 0.75  # alpha
    align_layer: int = 3  # k: student DiT block (1-based)
    teacher_dim: int = 192  # teacher DiT width (projection head output)
    cfg_scale: float = 1.0  # omega; 1 = conditional branch only
    temperature: float = 1.0  # initial noise scale at sampling
    solver_steps: int = 2
    solver_order: int = 1


class LatentPlanner(nn.Module):
    def __init__(self, cfg: LAPConfig):
        super().__init__()
        assert cfg.dit.token_dim == cfg.latent_dim and cfg.dit.n_agents == 1 + cfg.n_predicted
        assert cfg.dit.n_embd == cfg.encoder.n_embd and 1 <= cfg.align_layer <= cfg.dit.n_layer
        self.cfg = cfg
        self.n_predicted = cfg.n_predicted
        self.isi_kinematics = cfg.dit.isi_dim > 4
        self.encoder = SceneEncoder(cfg.encoder)
        self.route = RouteEncoder(cfg.encoder)
        self.null_route = nn.Parameter(torch.zeros(cfg.encoder.n_embd))
        self.dit = DiT(cfg.dit)
        self.proj = MLP(cfg.dit.n_embd, 2 * cfg.dit.n_embd, cfg.teacher_dim)  # h_phi, training only
        self.register_buffer("state_mean", torch.tensor(FUTURE_MEAN), persistent=False)
        self.register_buffer("state_std", torch.tensor(FUTURE_STD), persistent=False)
        self.schedule = VPSchedule()

    def context(self, f: Dict[str, torch.Tensor], use_route: torch.Tensor,
                ego_kinematics_keep: Optional[torch.Tensor] = None):
        scene, scene_mask = self.encoder(f)
        route = self.route(f)
        u = use_route.to(route.dtype).unsqueeze(-1)
        route = route * u + self.null_route * (1.0 - u)
        init_n, agent_mask = initial_state(f, self.n_predicted, self.state_mean, self.state_std,
                                           self.isi_kinematics, ego_kinematics_keep)
        return scene, scene_mask, route, agent_mask, init_n

    def denoise(
        self, z_t: torch.Tensor, t: torch.Tensor, scene: torch.Tensor, scene_mask: torch.Tensor,
        route: torch.Tensor, agent_mask: torch.Tensor, init_n: torch.Tensor,
        scene_kv: Optional[List[Tuple[torch.Tensor, torch.Tensor]]] = None,
    ) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        """z_t [B, A, L] (scaled latents) -> z0 prediction, block outputs."""
        return self.dit(z_t, t, route, scene, scene_mask, agent_mask, init_n, scene_kv)

    def loss(self, f: Dict[str, torch.Tensor], z0: torch.Tensor, agent_w: torch.Tensor,
             teacher_feat: Optional[torch.Tensor] = None):
        """z0 [B, A, L] scaled latents of the target; agent_w [B, A] (1 = fully valid future)."""
        B = z0.shape[0]
        use_route = torch.rand(B, device=z0.device) >= self.cfg.p_uncond
        keep_ego_v = torch.rand(B, device=z0.device) >= self.cfg.p_state_drop
        ctx = self.context(f, use_route, keep_ego_v)
        t = torch.rand(B, device=z0.device) * (1.0 - T_END) + T_END
        z_t = self.schedule.add_noise(z0, t, torch.randn_like(z0))
        pred, feats = self.denoise(z_t, t, *ctx)
        w = agent_w.to(z0.dtype)
        diff = (((pred - z0) ** 2).mean(-1) * w).sum() / w.sum().clamp(min=1.0)
        logs = {"diff": diff.detach()}
        loss = diff
        if teacher_feat is not None and self.cfg.align_weight > 0:
            h = self.proj(feats[self.cfg.align_layer - 1])
            am = ctx[3].to(z0.dtype)
            align = (((h - teacher_feat) ** 2).mean(-1) * am).sum() / am.sum().clamp(min=1.0)
            loss = loss + self.cfg.align_weight * align
            logs["align"] = align.detach()
        return loss, logs
