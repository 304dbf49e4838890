"""Scene encoder (Diffusion Planner style) and route encoder, shared by LAP and the waypoint baseline.

Neighbour history and lanes: MLP-Mixers; static objects: an MLP; a fusion transformer over all
tokens with a key-padding mask. Inputs are normalised inside ((v - mean) / std, Diffusion Planner's
constants) and multiplied by their masks first, so padded slots cannot influence anything.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import torch
import torch.nn as nn

from lap_vehicle.features.builder import (
    HISTORY_STEPS,
    LANE_DIM,
    LANE_POINTS,
    NEIGHBOR_DIM,
    STATIC_DIM,
)

from .layers import MLP, MixerBlock, TransformerBlock, masked_mean

# (mean, std) per column; positions/velocities/offsets std 20 m, x mean 10 m (ahead of the ego).
NEIGHBOR_MEAN = [10.0, 0, 0, 0, 0, 0, 2.0, 4.5, 0, 0, 0]
NEIGHBOR_STD = [20.0, 20, 1, 1, 20, 20, 1.0, 2.0, 1, 1, 1]
STATIC_MEAN = [10.0, 0, 0, 0, 1.0, 1.0, 0, 0, 0, 0]
STATIC_STD = [20.0, 20, 1, 1, 1.0, 1.0, 1, 1, 1, 1]
LANE_MEAN = [10.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
LANE_STD = [20.0, 20, 5, 5, 20, 20, 20, 20, 1, 1, 1, 1]
SPEED_STD = 20.0  # [m/s]


@dataclass
class SceneEncoderConfig:
    n_embd: int = 192
    n_head: int = 6
    n_layer: int = 3  # fusion transformer blocks
    mixer_dim: int = 128  # width inside the per-point mixers (pooled, then projected to n_embd)
    mixer_layers: int = 3
    route_layers: int = 2


class PolylineMixer(nn.Module):
    """[B, N, P, C] polylines -> [B, N, D] tokens: channel MLP, mixer blocks, masked mean over P."""

    def __init__(self, n_points: int, d_in: int, cfg: SceneEncoderConfig, n_layers: int):
        super().__init__()
        m = cfg.mixer_dim
        self.inp = MLP(d_in, m, m)
        self.blocks = nn.ModuleList([MixerBlock(n_points, m, n_points * 2, m * 2) for _ in range(n_layers)])
        self.norm = nn.LayerNorm(m)
        self.out = nn.Linear(m, cfg.n_embd)

    def forward(self, x: torch.Tensor, point_mask: torch.Tensor) -> torch.Tensor:
        pm = point_mask.to(x.dtype).unsqueeze(-1)
        h = self.inp(x) * pm
        for blk in self.blocks:
            h = blk(h) * pm
        return self.out(masked_mean(self.norm(h), point_mask, dim=-2))


def _norm(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    # where, not multiply: a NaN in a padded slot must not leak either
    return torch.where(mask.unsqueeze(-1), (x - mean) / std, torch.zeros_like(x))


class SceneEncoder(nn.Module):
    """Feature dict -> (scene tokens [B, S, D], token mask [B, S]); S = 1 + 32 + 5 + 70."""

    def __init__(self, cfg: SceneEncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.n_embd = cfg.n_embd
        self.speed_std = SPEED_STD
        self.mid = LANE_POINTS // 2
        D = cfg.n_embd
        self.register_buffer("nb_mean", torch.tensor(NEIGHBOR_MEAN), persistent=False)
        self.register_buffer("nb_std", torch.tensor(NEIGHBOR_STD), persistent=False)
        self.register_buffer("st_mean", torch.tensor(STATIC_MEAN), persistent=False)
        self.register_buffer("st_std", torch.tensor(STATIC_STD), persistent=False)
        self.register_buffer("ln_mean", torch.tensor(LANE_MEAN), persistent=False)
        self.register_buffer("ln_std", torch.tensor(LANE_STD), persistent=False)
        self.neighbors = PolylineMixer(HISTORY_STEPS, NEIGHBOR_DIM, cfg, cfg.mixer_layers)
        self.lanes = PolylineMixer(LANE_POINTS, LANE_DIM, cfg, cfg.mixer_layers)
        self.static = MLP(STATIC_DIM, D, D)
        self.speed = nn.Linear(1, D)
        self.speed_unknown = nn.Parameter(torch.zeros(D))
        self.type_emb = nn.Embedding(4, D)  # null, neighbour, static, lane
        self.pos_emb = MLP(4, D, D)  # from (x, y, cos, sin) of each token
        self.null_token = nn.Parameter(torch.zeros(1, 1, D))  # always valid: no empty key set
        self.blocks = nn.ModuleList([TransformerBlock(D, cfg.n_head) for _ in range(cfg.n_layer)])
        self.norm = nn.LayerNorm(D)

    def forward(self, f: Dict[str, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor]:
        nb = f["neighbor_agents_past"]
        nb_pmask = f["neighbor_agents_mask"]
        B = nb.shape[0]
        nb_n = _norm(nb, self.nb_mean, self.nb_std, nb_pmask)
        nb_mask = nb_pmask[:, :, -1]  # selected agents are valid now
        nb_tok = self.neighbors(nb_n, nb_pmask)
        nb_pose = nb_n[:, :, -1, :4]

        st_mask = f["static_objects_mask"]
        st_n = _norm(f["static_objects"], self.st_mean, self.st_std, st_mask)
        st_tok = self.static(st_n)
        st_pose = st_n[:, :, :4]

        ln_mask = f["lanes_mask"]
        ln = f["lanes"]
        ln_pmask = ln_mask.unsqueeze(-1).expand(ln.shape[0], ln.shape[1], ln.shape[2])
        ln_n = _norm(ln, self.ln_mean, self.ln_std, ln_pmask)
        has_b = f["lanes_has_speed_limit"] & ln_mask.unsqueeze(-1)
        has = has_b.to(ln.dtype)
        limit = torch.where(has_b, f["lanes_speed_limit"] / self.speed_std, torch.zeros_like(has))
        speed = self.speed(limit) * has + self.speed_unknown * (1.0 - has)
        ln_tok = self.lanes(ln_n, ln_pmask) + speed
        mid = self.mid
        ln_dir = ln_n[:, :, mid, 2:4]
        ln_dir = ln_dir / ln_dir.pow(2).sum(dim=-1, keepdim=True).sqrt().clamp(min=1e-6)
        ln_pose = torch.cat([ln_n[:, :, mid, :2], ln_dir], dim=-1)

        null = self.null_token.expand(B, 1, self.n_embd)
        null_pose = torch.zeros(B, 1, 4, dtype=nb.dtype, device=nb.device)
        tok = torch.cat([null, nb_tok, st_tok, ln_tok], dim=1)
        pose = torch.cat([null_pose, nb_pose, st_pose, ln_pose], dim=1)
        types = torch.cat(
            [
                torch.zeros(1, dtype=torch.long, device=nb.device),
                torch.full((nb_tok.shape[1],), 1, dtype=torch.long, device=nb.device),
                torch.full((st_tok.shape[1],), 2, dtype=torch.long, device=nb.device),
                torch.full((ln_tok.shape[1],), 3, dtype=torch.long, device=nb.device),
            ]
        )
        mask = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=nb.device), nb_mask, st_mask, ln_mask], dim=1)
        x = tok + self.pos_emb(pose) + self.type_emb(types)[None]
        x = x * mask.to(x.dtype).unsqueeze(-1)
        for blk in self.blocks:
            x = blk(x, mask)
        x = self.norm(x) * mask.to(x.dtype).unsqueeze(-1)
        return x, mask


class RouteEncoder(nn.Module):
    """Route lanes [B, 25, 20, 12] (first 4 columns) -> [B, D] navigation embedding."""

    def __init__(self, cfg: SceneEncoderConfig):
        super().__init__()
        self.register_buffer("mean", torch.tensor(LANE_MEAN[:4]), persistent=False)
        self.register_buffer("std", torch.tensor(LANE_STD[:4]), persistent=False)
        self.mixer = PolylineMixer(LANE_POINTS, 4, cfg, cfg.route_layers)
        self.out = MLP(cfg.n_embd, cfg.n_embd, cfg.n_embd)

    def forward(self, f: Dict[str, torch.Tensor]) -> torch.Tensor:
        r = f["route_lanes"][..., :4]
        mask = f["route_lanes_mask"]
        pmask = mask.unsqueeze(-1).expand(r.shape[0], r.shape[1], r.shape[2])
        tok = self.mixer(_norm(r, self.mean, self.std, pmask), pmask)
        return self.out(masked_mean(tok, mask, dim=1))


def current_states(f: Dict[str, torch.Tensor], n_predicted: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """(x, y, cos, sin) now of the ego and the first M neighbour slots [B, 1+M, 4], and their mask.

    The ego is always at the origin facing +x in its own frame; padded neighbour slots are zero.
    """
    nb = f["neighbor_agents_past"][:, :n_predicted, -1, :4]
    nb_mask = f["neighbor_agents_mask"][:, :n_predicted, -1]
    nb = torch.where(nb_mask.unsqueeze(-1), nb, torch.zeros_like(nb))
    B = nb.shape[0]
    ego = torch.zeros(B, 1, 4, dtype=nb.dtype, device=nb.device)
    ego[:, :, 2] = 1.0
    ones = torch.ones(B, 1, dtype=torch.bool, device=nb.device)
    return torch.cat([ego, nb], dim=1), torch.cat([ones, nb_mask], dim=1)


KINEMATICS_SCALE = 10.0  # m/s per unit of the initial-state velocity columns


def initial_state(f: Dict[str, torch.Tensor], n_predicted: int, pose_mean: torch.Tensor, pose_std: torch.Tensor,
                  kinematics: bool, ego_kinematics_keep: Optional[torch.Tensor] = None,
                  kinematics_scale: float = KINEMATICS_SCALE) -> Tuple[torch.Tensor, torch.Tensor]:
    """The initial state that ISI injects, [B, 1+M, 4] or [B, 1+M, 7], and the agent mask.

    Columns 0-3: the normalised pose (x, y, cos, sin); the waypoint planner re-imposes exactly these.
    With `kinematics`, columns 4-6 are (vx, vy) / KINEMATICS_SCALE in the ego frame and a "known"
    flag. The paper injects the agents' "instantaneous kinematic states"; a pose alone does not say
    how fast anyone moves, and in the ego's own frame the ego's pose is a constant, so without
    these columns the planner cannot see the ego's speed at all. `ego_kinematics_keep` [B] bool
    (training only) drops the ego's velocity to "unknown" on the False rows, the state dropout of
    PlanTF that keeps the planner from copying the current speed instead of reading the scene.
    """
    pose, agent_mask = current_states(f, n_predicted)
    m = agent_mask.to(pose.dtype).unsqueeze(-1)
    pose_n = (pose - pose_mean) / pose_std * m
    if not kinematics:
        return pose_n, agent_mask
    B = pose.shape[0]
    ego_v = f["ego_current_state"][:, 4:6].unsqueeze(1)
    nb_v = f["neighbor_agents_past"][:, :n_predicted, -1, 4:6]
    vel = torch.cat([ego_v, nb_v], dim=1) / kinematics_scale
    known = agent_mask.unsqueeze(-1)
    if ego_kinematics_keep is not None:
        known = torch.cat([ego_kinematics_keep.view(B, 1, 1), known[:, 1:]], dim=1)
    vel = torch.where(known, vel, torch.zeros_like(vel))  # padded slots may hold anything, NaN included
    return torch.cat([pose_n, vel, known.to(pose.dtype)], dim=-1), agent_mask
