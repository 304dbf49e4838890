"""Kinematic initial-state injection: the planners see the agents' velocities, the ego's can be
dropped in training, and a pose-only checkpoint warm-starts into the wider input unchanged."""
import copy
import dataclasses

import pytest
import torch

from model.configs import get_config
from model.dpm_solver import DPMSolver
from model.export import LAPSampler, WaypointSampler, noise_shape
from model.scene_encoder import KINEMATICS_SCALE, initial_state
from model.train import warm_start
from model.waypoint_planner import WaypointPlanner

from model_test_utils import inputs_of, perturb


def _with_ego_speed(f, vx):
    g = dict(f)
    ego = f["ego_current_state"].clone()
    ego[:, 4] = vx
    g["ego_current_state"] = ego
    return g


def test_initial_state_has_velocities_and_known_flags(tiny_models, scene_batch):
    _, teacher, _ = tiny_models
    f = inputs_of(scene_batch)
    M = teacher.n_predicted
    init, mask = initial_state(f, M, teacher.fut_mean, teacher.fut_std, True)
    assert init.shape == (10, 1 + M, 7)
    torch.testing.assert_close(init[:, 0, 4:6], f["ego_current_state"][:, 4:6] / KINEMATICS_SCALE)
    nb_valid = f["neighbor_agents_mask"][:, :M, -1]
    nb_v = f["neighbor_agents_past"][:, :M, -1, 4:6] / KINEMATICS_SCALE
    torch.testing.assert_close(init[:, 1:, 4:6][nb_valid], nb_v[nb_valid])
    assert (init[:, 1:, 4:][~nb_valid] == 0).all()
    assert (init[:, :, 6] == mask.float()).all()
    # pose-only form: the first four columns, nothing else
    pose, _ = initial_state(f, M, teacher.fut_mean, teacher.fut_std, False)
    torch.testing.assert_close(pose, init[..., :4])


def test_state_dropout_hides_only_the_ego_velocity(tiny_models, scene_batch):
    _, teacher, _ = tiny_models
    f = inputs_of(scene_batch)
    keep = torch.tensor([True, False] * 5)
    full, _ = initial_state(f, teacher.n_predicted, teacher.fut_mean, teacher.fut_std, True)
    dropped, _ = initial_state(f, teacher.n_predicted, teacher.fut_mean, teacher.fut_std, True, keep)
    assert (dropped[~keep, 0, 4:] == 0).all()
    torch.testing.assert_close(dropped[keep], full[keep])
    torch.testing.assert_close(dropped[:, 1:], full[:, 1:])
    # a dropped ego speed is really gone: the ISI input no longer depends on it
    g = _with_ego_speed(f, 25.0)
    dropped_g, _ = initial_state(g, teacher.n_predicted, teacher.fut_mean, teacher.fut_std, True, keep)
    torch.testing.assert_close(dropped_g[~keep], dropped[~keep])


def test_both_planners_plan_differently_for_a_different_ego_speed(tiny_models, scene_batch):
    vae, teacher, lap = tiny_models
    f = inputs_of(scene_batch)
    for s in (LAPSampler(lap, vae, DPMSolver(1, 1), 1), WaypointSampler(teacher, DPMSolver(2, 2, multistep=True), 1)):
        noise = torch.randn(noise_shape(s, 10), generator=torch.Generator().manual_seed(3))
        slow = s(_with_ego_speed(f, 2.0), noise)["trajectories"][:, :, 0]
        fast = s(_with_ego_speed(f, 20.0), noise)["trajectories"][:, :, 0]
        assert (slow - fast).abs().max() > 1e-3, type(s).__name__


def test_warm_start_from_a_pose_only_checkpoint_computes_the_same(scene_batch):
    cfg = get_config("tiny")
    old_cfg = copy.deepcopy(cfg.teacher)
    old_cfg.dit = dataclasses.replace(old_cfg.dit, isi_dim=4)
    torch.manual_seed(0)
    old = WaypointPlanner(old_cfg)
    perturb(old, 1)
    new = WaypointPlanner(cfg.teacher)
    assert cfg.teacher.dit.isi_dim == 7
    assert warm_start(new, old.state_dict()) == ["dit.isi.fc1.weight"]
    f = inputs_of(scene_batch)
    a = WaypointSampler(old.eval(), DPMSolver(2, 2, multistep=True), 1)
    b = WaypointSampler(new.eval(), DPMSolver(2, 2, multistep=True), 1)
    noise = torch.randn(noise_shape(a, 10), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a(f, noise)["trajectories"], b(f, noise)["trajectories"])


def test_warm_start_refuses_another_architecture():
    cfg = get_config("tiny")
    other = copy.deepcopy(cfg.teacher)
    other.dit = dataclasses.replace(other.dit, n_embd=48)
    other.encoder = dataclasses.replace(other.encoder, n_embd=48)
    with pytest.raises(ValueError, match="in the checkpoint"):
        warm_start(WaypointPlanner(cfg.teacher), WaypointPlanner(other).state_dict())
    state = WaypointPlanner(cfg.teacher).state_dict()
    state.pop("null_route")
    with pytest.raises(ValueError, match="another architecture"):
        warm_start(WaypointPlanner(cfg.teacher), state)


def test_agent_frame_round_trip():
    from model.vae import from_agent_frame, to_agent_frame

    g = torch.Generator().manual_seed(0)
    traj = torch.randn(7, 80, 4, generator=g) * 20
    traj[..., 2:] = torch.nn.functional.normalize(traj[..., 2:], dim=-1)
    th = torch.rand(7, generator=g) * 6.3
    pose = torch.stack([torch.randn(7, generator=g) * 30, torch.randn(7, generator=g) * 30, th.cos(), th.sin()], -1)
    a = to_agent_frame(traj, pose)
    torch.testing.assert_close(from_agent_frame(a, pose), traj, atol=1e-4, rtol=0)
    # an agent standing at its pose is at the origin, facing +x, in its own frame
    at_pose = pose[:, None].expand(7, 80, 4)
    torch.testing.assert_close(to_agent_frame(at_pose, pose), torch.tensor([0.0, 0.0, 1.0, 0.0]).expand(7, 80, 4),
                               atol=1e-4, rtol=0)


def test_agent_frame_vae_decodes_back_to_the_ego_frame(scene_batch):
    """With frame "agent" the sampler maps every decoded slot back through its agent's pose, so the
    output is the decoder's trajectory seen from the ego (eager and scripted alike)."""
    from model.export import script
    from model.lap import LatentPlanner
    from model.scene_encoder import current_states
    from model.train import vae_batch
    from model.vae import TrajectoryVAE, from_agent_frame

    cfg = get_config("tiny")
    cfg.vae.frame, cfg.vae.per_step = "agent", True
    cfg.vae.traj_mean = [[1.0, 0.0, 1.0, 0.0]] * 80
    cfg.vae.traj_std = [[5.0, 1.0, 0.1, 0.1]] * 80
    torch.manual_seed(0)
    vae, lap = TrajectoryVAE(cfg.vae), LatentPlanner(cfg.lap)
    perturb(vae, 0)
    perturb(lap, 2)
    f = inputs_of(scene_batch)
    sampler = LAPSampler(lap.eval(), vae.eval(), DPMSolver(1, 1), 1, decode_agents=0)
    noise = torch.randn(noise_shape(sampler, 10), generator=torch.Generator().manual_seed(5))
    out = sampler(f, noise)
    z = out["latents"][:, 0].reshape(-1, cfg.lap.latent_dim)
    pose, mask = current_states(f, lap.n_predicted)
    with torch.no_grad():
        expect = from_agent_frame(vae.denormalize(vae.decode(z)), pose.reshape(-1, 4)).view(10, 11, 80, 4)
    expect = torch.cat([expect[..., :2], torch.nn.functional.normalize(expect[..., 2:], dim=-1)], -1)
    expect = expect * mask[:, :, None, None]
    torch.testing.assert_close(out["trajectories"][:, 0], expect, atol=1e-4, rtol=0)
    torch.testing.assert_close(script(sampler)(f, noise)["trajectories"], out["trajectories"], atol=1e-4, rtol=0)
    # and the VAE's own loss and ADE take the agents' poses
    traj, w, pose_n = vae_batch(scene_batch, "cpu")
    loss, _ = vae.loss(traj[w > 0], w[w > 0], pose_n[w > 0])
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="current poses"):
        vae.loss(traj[w > 0], w[w > 0])


def test_per_step_statistics_in_the_agent_frame(scene_batch):
    from model.train import PER_STEP_STD_FLOOR, trajectory_stats

    mean, std = trajectory_stats(iter([scene_batch] * 2), 2, "agent", True)
    mean, std = torch.tensor(mean), torch.tensor(std)
    assert mean.shape == std.shape == (80, 4)
    assert (std >= torch.tensor(PER_STEP_STD_FLOOR) - 1e-6).all()
    # in its own frame every agent starts near its origin facing +x: the first waypoint's mean is
    # a short step ahead, far smaller than the ego-frame x of the neighbours
    assert abs(float(mean[0, 1])) < 1.0 and float(mean[0, 2]) > 0.9
    ego_mean, _ = trajectory_stats(iter([scene_batch] * 2), 2)
    assert len(ego_mean) == 4


def test_shared_position_scale_with_heading_norm(scene_batch):
    """heading_norm: x and y divided by one pooled std, cos and sin by heading_norm, the means per
    channel; with per-waypoint statistics asked for too it is an error that says which flag."""
    from model.train import trajectory_stats, vae_batch
    from model.vae import to_agent_frame

    mean, std = trajectory_stats(iter([scene_batch] * 2), 2, "agent", False, heading_norm=2.0)
    traj, w, pose = vae_batch(scene_batch, "cpu")
    x = to_agent_frame(traj[w > 0], pose[w > 0]).reshape(-1, 4).repeat(2, 1)  # the two batches
    pooled = float(x[:, :2].std(0).pow(2).mean().sqrt())
    assert std == pytest.approx([pooled, pooled, 2.0, 2.0], rel=1e-5)
    assert mean == pytest.approx(x.mean(0).tolist(), rel=1e-5, abs=1e-6)
    with pytest.raises(ValueError, match="no-vae-per-step"):
        trajectory_stats(iter([scene_batch] * 2), 2, "agent", True, heading_norm=2.0)
