"""Diffusion transformer over agent tokens, shared by LAP (latent tokens) and the waypoint baseline.

Each block: adaLN-Zero self-attention among the (1+M) agent tokens, cross-attention to the scene
tokens, adaLN-Zero MLP. The conditioning vector is route encoding + timestep embedding. Initial-state
injection (ISI): an MLP of each agent's current state (pose, and with `isi_dim` 7 its velocity) is
added to the first block's input and to the last block's output.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import MLP, Attention, timestep_embedding


@dataclass
class DiTConfig:
    n_embd: int = 192
    n_head: int = 6
    n_layer: int = 3
    token_dim: int = 10  # per agent: latent L for LAP, (1+80)*4 for the waypoint baseline
    n_agents: int = 11  # 1 + M
    isi: bool = True
    # 4: pose (x, y, cos, sin), as first built; 7: pose + (vx, vy, known), see scene_encoder.initial_state
    isi_dim: int = 4
    mlp_ratio: float = 4.0


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1.0 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiTBlock(nn.Module):
    def __init__(self, dim: int, n_head: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, n_head)
        self.norm_c = nn.LayerNorm(dim)
        self.cross = Attention(dim, n_head)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(dim, int(dim * mlp_ratio), dim)
        self.ada = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x, c, agent_mask, scene, scene_mask, scene_kv: Optional[Tuple[torch.Tensor, torch.Tensor]] = None):
        s1, sc1, g1, s2, sc2, g2 = self.ada(F.silu(c)).chunk(6, dim=-1)
        h = _modulate(self.norm1(x), s1, sc1)
        x = x + g1.unsqueeze(1) * self.attn(h, h, agent_mask)
        x = x + self.cross(self.norm_c(x), scene, scene_mask, scene_kv)
        x = x + g2.unsqueeze(1) * self.mlp(_modulate(self.norm2(x), s2, sc2))
        return x


class DiT(nn.Module):
    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        self.n_embd = cfg.n_embd
        self.use_isi = cfg.isi
        D = cfg.n_embd
        self.inp = MLP(cfg.token_dim, D, D)
        self.agent_emb = nn.Parameter(torch.zeros(1, cfg.n_agents, D))
        nn.init.normal_(self.agent_emb, std=0.02)
        self.t_mlp = MLP(D, D, D)
        self.isi = MLP(cfg.isi_dim, D, D)
        self.blocks = nn.ModuleList([DiTBlock(D, cfg.n_head, cfg.mlp_ratio) for _ in range(cfg.n_layer)])
        self.final_norm = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Linear(D, 2 * D)
        self.final = nn.Linear(D, cfg.token_dim)
        for m in (self.final_ada, self.final):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def scene_kv(self, scene: torch.Tensor) -> List[Tuple[torch.Tensor, torch.Tensor]]:
        """Every block's cross-attention keys and values of the scene tokens [B, S, D]."""
        out: List[Tuple[torch.Tensor, torch.Tensor]] = []
        for blk in self.blocks:
            out.append(blk.cross.project_kv(scene))
        return out

    def forward(
        self,
        x: torch.Tensor,  # [B, A, token_dim]
        t: torch.Tensor,  # [B] diffusion time in (0, 1]
        route: torch.Tensor,  # [B, D] route encoding (or the null embedding)
        scene: torch.Tensor,  # [B, S, D]
        scene_mask: torch.Tensor,  # [B, S] bool
        agent_mask: torch.Tensor,  # [B, A] bool; ego always valid
        init_state: torch.Tensor,  # [B, A, isi_dim] normalised current state (scene_encoder.initial_state)
        scene_kv: Optional[List[Tuple[torch.Tensor, torch.Tensor]]] = None,  # per block, from scene_kv()
    ) -> Tuple[torch.Tensor, List[torch.Tensor]]:
        """Returns the output tokens and the hidden state after every block (for alignment)."""
        c = route + self.t_mlp(timestep_embedding(t, self.n_embd))
        h = self.inp(x) + self.agent_emb
        e_init = self.isi(init_state) * agent_mask.to(x.dtype).unsqueeze(-1)
        if self.use_isi:
            h = h + e_init
        feats: List[torch.Tensor] = []
        for i, blk in enumerate(self.blocks):
            kv: Optional[Tuple[torch.Tensor, torch.Tensor]] = None
            if scene_kv is not None:
                kv = scene_kv[i]
            h = blk(h, c, agent_mask, scene, scene_mask, kv)
            feats.append(h)
        if self.use_isi:
            h = h + e_init
        shift, scale = self.final_ada(F.silu(c)).chunk(2, dim=-1)
        return self.final(_modulate(self.final_norm(h), shift, scale)), feats
