"""Building blocks shared by the networks: MLP, MLP-Mixer block, attention blocks, time embedding.

All attention goes through scaled_dot_product_attention with boolean masks (True = attend), so
every module scripts with static shapes and no data-dependent indexing.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F


class MLP(nn.Module):
    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class MixerBlock(nn.Module):
    """MLP-Mixer block over [..., tokens, channels]."""

    def __init__(self, n_tokens: int, dim: int, token_hidden: int, channel_hidden: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.token_mlp = MLP(n_tokens, token_hidden, n_tokens)
        self.norm2 = nn.LayerNorm(dim)
        self.channel_mlp = MLP(dim, channel_hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.token_mlp(self.norm1(x).transpose(-1, -2)).transpose(-1, -2)
        return x + self.channel_mlp(self.norm2(x))


class Attention(nn.Module):
    """Multi-head attention (self or cross) with a boolean key mask [B, S] (True = attend)."""

    def __init__(self, dim: int, n_head: int, kv_dim: int = 0):
        super().__init__()
        assert dim % n_head == 0
        kv_dim = kv_dim or dim
        self.n_head = n_head
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def project_kv(self, ctx: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Keys and values [B, heads, S, C / heads] of a context: computed once, they serve every
        query against the same context (the DiT's cross-attention to the scene, over all
        proposals and solver steps of a plan)."""
        B, S = ctx.shape[0], ctx.shape[1]
        C = self.proj.out_features
        h = self.n_head
        k, v = self.kv(ctx).split(C, dim=-1)
        return k.view(B, S, h, C // h).transpose(1, 2), v.view(B, S, h, C // h).transpose(1, 2)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, key_mask: Optional[torch.Tensor] = None,
                kv: Optional[Tuple[torch.Tensor, torch.Tensor]] = None) -> torch.Tensor:
        B, T, C = x.shape
        h = self.n_head
        q = self.q(x).view(B, T, h, C // h).transpose(1, 2)
        if kv is None:
            k, v = self.project_kv(ctx)
        else:
            k, v = kv
        mask: Optional[torch.Tensor] = None
        if key_mask is not None:
            mask = key_mask[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(y.transpose(1, 2).reshape(B, T, C))


class TransformerBlock(nn.Module):
    """Pre-LN self-attention block."""

    def __init__(self, dim: int, n_head: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, n_head)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: torch.Tensor, key_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, key_mask)
        return x + self.mlp(self.norm2(x))


class CrossBlock(nn.Module):
    """Pre-LN block: self-attention, cross-attention to a memory, MLP."""

    def __init__(self, dim: int, n_head: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, n_head)
        self.norm2 = nn.LayerNorm(dim)
        self.cross = Attention(dim, n_head)
        self.norm3 = nn.LayerNorm(dim)
        self.mlp = MLP(dim, int(dim * mlp_ratio), dim)

    def forward(self, x: torch.Tensor, mem: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, None)
        x = x + self.cross(self.norm2(x), mem, None)
        return x + self.mlp(self.norm3(x))


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of diffusion time t in [0, 1] (scaled by 1000 like DiT) -> [B, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = (t.float() * 1000.0)[:, None] * freqs[None, :]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def masked_mean(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Mean of x over `dim` where mask (x.shape without the channel dim) is True; 0 if none."""
    m = mask.to(x.dtype).unsqueeze(-1)
    return (x * m).sum(dim) / m.sum(dim).clamp(min=1.0)
