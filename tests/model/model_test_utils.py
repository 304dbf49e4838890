"""Helpers shared by the model tests (imported by name: tests/model is on sys.path)."""
from __future__ import annotations

import numpy as np
import torch

from lap_vehicle.features import MODEL_INPUT_KEYS
from model.synthetic import random_sample


def batch_of(samples):
    return {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0]}


def inputs_of(batch):
    return {k: batch[k] for k in MODEL_INPUT_KEYS}


def scenes(n: int, seed: int = 0):
    """n samples with occupancy swept from empty to over-full."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        n_agents = [0, 1, 5, 12, 40][i % 5]
        out.append(random_sample(rng, n_agents=n_agents, n_static=i % 7))
    return out


def perturb(module: torch.nn.Module, seed: int = 0) -> None:
    """Random weights everywhere (adaLN-Zero and zero-init heads included) so outputs are nontrivial."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
