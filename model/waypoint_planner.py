"""Waypoint-space diffusion planner (Diffusion Planner style): the alignment teacher and the baseline.

A DiT over (1+M) agent tokens, each the agent's whole normalised trajectory (1+80)x4 (current
state + 80 future steps of x, y, cos, sin), predicting x0; the current state is re-imposed on
every prediction. Same scene and route encoders as LAP.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn as nn

from lap_vehicle.features.builder import FUTURE_STEPS, NUM_PREDICTED

from .dit import DiT, DiTConfig
from .dpm_solver import T_END, VPSchedule
from .scene_encoder import RouteEncoder, SceneEncoder, SceneEncoderConfig, current_states, initial_state

FUTURE_MEAN = [10.0, 0.0, 0.0, 0.0]  # x ahead of the ego on average [m]
FUTURE_STD = [20.0, 20.0, 1.0, 1.0]


@dataclass
class WaypointPlannerConfig:
    encoder: SceneEncoderConfig = field(default_factory=SceneEncoderConfig)
    dit: DiTConfig = field(default_factory=lambda: DiTConfig(token_dim=(1 + FUTURE_STEPS) * 4))
    n_predicted: int = NUM_PREDICTED  # M
    p_uncond: float = 0.0  # navigation dropout (the baseline trains without it)
    p_state_drop: float = 0.3  # ego-velocity dropout in ISI (training; only with dit.isi_dim 7)
    noise_scale: float = 0.5  # initial noise at sampling, Diffusion Planner's default
    solver_steps: int = 10
    solver_order: int = 2  # DPM-Solver++(2M)
    feature_layer: int = 3  # 1-based DiT block whose output is the alignment target


class WaypointPlanner(nn.Module):
    def __init__(self, cfg: WaypointPlannerConfig):
        super().__init__()
        assert cfg.dit.token_dim == (1 + FUTURE_STEPS) * 4 and cfg.dit.n_agents == 1 + cfg.n_predicted
        assert cfg.dit.n_embd == cfg.encoder.n_embd
        self.cfg = cfg
        self.n_predicted = cfg.n_predicted
        self.isi_kinematics = cfg.dit.isi_dim > 4
        self.horizon = FUTURE_STEPS
        self.encoder = SceneEncoder(cfg.encoder)
        self.route = RouteEncoder(cfg.encoder)
        self.null_route = nn.Parameter(torch.zeros(cfg.encoder.n_embd))
        self.dit = DiT(cfg.dit)
        self.register_buffer("fut_mean", torch.tensor(FUTURE_MEAN), persistent=False)
        self.register_buffer("fut_std", torch.tensor(FUTURE_STD), persistent=False)
        self.schedule = VPSchedule()

    def context(self, f: Dict[str, torch.Tensor], use_route: torch.Tensor,
                ego_kinematics_keep: Optional[torch.Tensor] = None):
        """Encoder pass shared by every denoising call. use_route [B] bool (False = null route).

        The last item is the ISI input; its first 4 columns are the normalised pose re-imposed as
        the trajectory's first point."""
        scene, scene_mask = self.encoder(f)
        route = self.route(f)
        u = use_route.to(route.dtype).unsqueeze(-1)
        route = route * u + self.null_route * (1.0 - u)
        init_n, agent_mask = initial_state(f, self.n_predicted, self.fut_mean, self.fut_std,
                                           self.isi_kinematics, ego_kinematics_keep)
        return scene, scene_mask, route, agent_mask, init_n

    def denoise(
        self, x_t: torch.Tensor, t: torch.Tensor, scene: torch.Tensor, scene_mask: torch.Tensor,
        route: torch.Tensor, agent_mask: torch.Tensor, init_n: torch.Tensor,
        scene_kv: Optional[List[Tuple[torch.Tensor, torch.Tensor]]] = None,
    ) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        """x_t [B, A, 81, 4] normalised -> x0 prediction (current state re-imposed), block outputs."""
        B, A = x_t.shape[0], x_t.shape[1]
        out, feats = self.dit(x_t.reshape(B, A, -1), t, route, scene, scene_mask, agent_mask, init_n, scene_kv)
        out = out.view(B, A, 1 + self.horizon, 4)
        return torch.cat([init_n[..., :4].unsqueeze(2), out[:, :, 1:]], dim=2), feats

    def normalize_target(self, f: Dict[str, torch.Tensor], target: torch.Tensor) -> torch.Tensor:
        """[B, A, 80, 4] metres -> [B, A, 81, 4] normalised with the current state in front."""
        init, agent_mask = current_states(f, self.n_predicted)
        full = torch.cat([init.unsqueeze(2), target], dim=2)
        return (full - self.fut_mean) / self.fut_std

    def loss(self, f: Dict[str, torch.Tensor], target: torch.Tensor, valid: torch.Tensor):
        B = target.shape[0]
        use_route = torch.rand(B, device=target.device) >= self.cfg.p_uncond
        keep_ego_v = torch.rand(B, device=target.device) >= self.cfg.p_state_drop
        ctx = self.context(f, use_route, keep_ego_v)
        x0 = self.normalize_target(f, target) * ctx[3].to(target.dtype)[:, :, None, None]
        t = torch.rand(B, device=target.device) * (1.0 - T_END) + T_END
        x_t = self.schedule.add_noise(x0, t, torch.randn_like(x0))
        pred, _ = self.denoise(x_t, t, *ctx)
        w = valid.to(target.dtype)  # [B, A, 80]
        err = ((pred[:, :, 1:] - x0[:, :, 1:]) ** 2).mean(-1) * w
        ego = err[:, 0].sum() / w[:, 0].sum().clamp(min=1.0)
        nb = err[:, 1:].sum() / w[:, 1:].sum().clamp(min=1.0)
        return ego + nb, {"ego": ego.detach(), "neighbors": nb.detach()}

    @torch.no_grad()
    def features(self, f: Dict[str, torch.Tensor], target: torch.Tensor) -> torch.Tensor:
        """Alignment target y*: block `feature_layer` output on the clean trajectory [B, A, D]."""
        B = target.shape[0]
        ctx = self.context(f, torch.ones(B, dtype=torch.bool, device=target.device))
        x0 = self.normalize_target(f, target) * ctx[3].to(target.dtype)[:, :, None, None]
        t = torch.full((B,), T_END, device=target.device)
        _, feats = self.denoise(x0, t, *ctx)
        return feats[self.cfg.feature_layer - 1]
