"""Shared fixtures for the model tests: tiny networks and synthetic scenes of varying occupancy."""
from __future__ import annotations

import pytest
import torch

from model.configs import get_config
from model.lap import LatentPlanner
from model.vae import TrajectoryVAE
from model.waypoint_planner import WaypointPlanner
from model_test_utils import batch_of, perturb, scenes

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_cfg():
    return get_config("tiny")


@pytest.fixture(scope="session")
def tiny_models(tiny_cfg):
    torch.manual_seed(0)
    vae = TrajectoryVAE(tiny_cfg.vae)
    teacher = WaypointPlanner(tiny_cfg.teacher)
    lap = LatentPlanner(tiny_cfg.lap)
    for i, m in enumerate((vae, teacher, lap)):
        perturb(m, i)
        m.eval()
    return vae, teacher, lap


@pytest.fixture(scope="session")
def scene_batch():
    return batch_of(scenes(10))
