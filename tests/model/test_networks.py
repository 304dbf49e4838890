"""Shapes, padding invariance, VAE round trip, one optimisation step."""
import copy

import numpy as np
import pytest
import torch

from lap_vehicle.features import FEATURE_SHAPES
from model.dpm_solver import DPMSolver
from model.export import LAPSampler, WaypointSampler, noise_shape
from model.train import LatentTargets, vae_batch

from model_test_utils import inputs_of


def samplers(models, k=2):
    vae, teacher, lap = models
    return [LAPSampler(lap, vae, DPMSolver(2, 2), k, cfg_scale=1.5), WaypointSampler(teacher, DPMSolver(3, 2, multistep=True), k)]


def test_output_shapes(tiny_models, scene_batch):
    f = inputs_of(scene_batch)
    B = f["lanes"].shape[0]
    for s in samplers(tiny_models, k=3):
        out = s(f, torch.randn(noise_shape(s, B)))
        assert out["trajectories"].shape == (B, 3, 11, 80, 4)
        assert out["agent_mask"].shape == (B, 11) and bool(out["agent_mask"][:, 0].all())
        assert torch.isfinite(out["trajectories"]).all()
        # padded agent slots are zero, headings unit length elsewhere
        pad = ~out["agent_mask"]
        assert (out["trajectories"][pad[:, None].expand(B, 3, 11)] == 0).all()
        cs = out["trajectories"][:, :, 0, :, 2:]
        torch.testing.assert_close(cs.norm(dim=-1), torch.ones_like(cs[..., 0]))


def test_scene_encoder_and_dit_shapes(tiny_models, scene_batch):
    _, teacher, lap = tiny_models
    f = inputs_of(scene_batch)
    scene, mask = lap.encoder(f)
    assert scene.shape == (10, 1 + 32 + 5 + 70, lap.cfg.encoder.n_embd) and mask.shape == (10, 108)
    ctx = lap.context(f, torch.ones(10, dtype=torch.bool))
    z, feats = lap.denoise(torch.randn(10, 11, 10), torch.rand(10), *ctx)
    assert z.shape == (10, 11, 10) and len(feats) == lap.cfg.dit.n_layer
    assert teacher.features(f, scene_batch["target"]).shape == (10, 11, teacher.cfg.dit.n_embd)


def _corrupt_padding(f, rng, value=None):
    g = {k: v.clone() for k, v in f.items()}

    def fill(x, mask):
        noise = torch.from_numpy(rng.normal(0, 50, x.shape).astype(np.float32)) if value is None else torch.full(x.shape, value)
        return torch.where(mask, x, noise.to(x.dtype))

    m = g["neighbor_agents_mask"].unsqueeze(-1).expand_as(g["neighbor_agents_past"])
    g["neighbor_agents_past"] = fill(g["neighbor_agents_past"], m)
    g["static_objects"] = fill(g["static_objects"], g["static_objects_mask"].unsqueeze(-1).expand_as(g["static_objects"]))
    lm = g["lanes_mask"][:, :, None, None].expand_as(g["lanes"])
    g["lanes"] = fill(g["lanes"], lm)
    g["lanes_speed_limit"] = fill(g["lanes_speed_limit"], g["lanes_mask"].unsqueeze(-1))
    g["lanes_has_speed_limit"] = g["lanes_has_speed_limit"] | ~g["lanes_mask"].unsqueeze(-1)
    rm = g["route_lanes_mask"][:, :, None, None].expand_as(g["route_lanes"])
    g["route_lanes"] = fill(g["route_lanes"], rm)
    return g


@pytest.mark.parametrize("value", [None, float("nan")])
def test_padding_invariance(tiny_models, scene_batch, value):
    f = inputs_of(scene_batch)
    g = _corrupt_padding(f, np.random.default_rng(0), value)
    assert any(not torch.equal(f[k], g[k]) for k in FEATURE_SHAPES)
    for s in samplers(tiny_models):
        n = torch.randn(noise_shape(s, 10))
        a, b = s(f, n)["trajectories"], s(g, n)["trajectories"]
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_vae_round_trip_tiny(tiny_cfg, scene_batch):
    from model.vae import TrajectoryVAE

    torch.manual_seed(0)
    vae = TrajectoryVAE(tiny_cfg.vae)
    traj, w, _ = vae_batch(scene_batch, "cpu")
    traj = traj[w > 0][:48]
    w = torch.ones(traj.shape[0])
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    ade0 = float(vae.ade(traj, w))
    for _ in range(150):
        loss, _ = vae.loss(traj, w)
        opt.zero_grad()
        loss.backward()
        opt.step()
    ade1 = float(vae.ade(traj, w))
    assert ade1 < 0.25 * ade0, (ade0, ade1)
    mu, logvar = vae.encode(vae.normalize(traj))
    assert mu.shape == (traj.shape[0], tiny_cfg.vae.latent_dim) and logvar.shape == mu.shape
    assert vae.decode(mu).shape == traj.shape


def test_vae_linear_skip_starts_where_the_vae_without_it_is_and_ships(tiny_cfg, tiny_models, scene_batch):
    """VAEConfig.linear_skip: warm-started from a VAE without it, the skip paths start at zero and
    the VAE encodes and decodes exactly as before; once trained they take part, in the shipped
    sampler too (eager and TorchScript alike), and the encoder's half counts as the encoder."""
    from dataclasses import replace

    from model.export import VAE_ENCODER_PREFIXES, script
    from model.train import warm_start
    from model.vae import TrajectoryVAE
    from model_test_utils import perturb

    plain, _, lap = tiny_models
    vae = TrajectoryVAE(replace(tiny_cfg.vae, linear_skip=True))
    assert warm_start(vae, plain.state_dict()) == []
    vae.eval()
    traj, w, _ = vae_batch(scene_batch, "cpu")
    x = plain.normalize(traj[w > 0])
    with torch.no_grad():
        for a, b in zip(plain.encode(x), vae.encode(x)):
            torch.testing.assert_close(a, b, atol=0, rtol=0)
        z = plain.encode(x)[0]
        torch.testing.assert_close(plain.decode(z), vae.decode(z), atol=0, rtol=0)
    encoder = {id(p) for p in vae.encoder_parameters()}
    assert id(vae.skip_enc.weight) in encoder and id(vae.skip_dec.weight) not in encoder
    assert "skip_enc.weight".startswith(VAE_ENCODER_PREFIXES) and not "skip_dec.weight".startswith(VAE_ENCODER_PREFIXES)
    perturb(vae.skip_enc, 5)
    perturb(vae.skip_dec, 6)
    with torch.no_grad():
        assert not torch.allclose(plain.decode(z), vae.decode(z))
    sampler = LAPSampler(lap, vae, DPMSolver(1, 1), 2)
    f = inputs_of(scene_batch)
    noise = torch.randn(noise_shape(sampler, f["ego_current_state"].shape[0]), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        eager = sampler(f, noise)
        without = LAPSampler(lap, plain, DPMSolver(1, 1), 2)(f, noise)
    assert "vae.skip_dec.weight" in sampler.state_dict()
    torch.testing.assert_close(eager["latents"], without["latents"], atol=0, rtol=0)  # same plan in latent space,
    assert not torch.allclose(eager["trajectories"], without["trajectories"])  # decoded with the skip
    torch.testing.assert_close(script(sampler)(f, noise)["trajectories"], eager["trajectories"], atol=1e-4, rtol=0)


def _one_step_reduces(model, loss_fn, lr=1e-3):
    opt = torch.optim.SGD(model.parameters(), lr=lr)
    torch.manual_seed(123)
    l0, _ = loss_fn()
    opt.zero_grad()
    l0.backward()
    opt.step()
    torch.manual_seed(123)  # same t, noise and dropout draws
    with torch.no_grad():
        l1, _ = loss_fn()
    assert float(l1) < float(l0.detach()), (float(l0.detach()), float(l1))


def test_one_step_reduces_loss(tiny_models, scene_batch):
    vae, teacher, lap = (copy.deepcopy(m).train() for m in tiny_models)
    f = inputs_of(scene_batch)
    traj, w, pose = vae_batch(scene_batch, "cpu")
    _one_step_reduces(vae, lambda: vae.loss(traj, w, pose))
    _one_step_reduces(teacher, lambda: teacher.loss(f, scene_batch["target"], scene_batch["target_valid"]))
    aux = LatentTargets(copy.deepcopy(vae), copy.deepcopy(teacher), 1.0, "cpu")
    torch.manual_seed(0)
    args = aux(scene_batch)
    assert args[3] is not None
    _one_step_reduces(lap, lambda: lap.loss(*args))


def test_cached_scene_keys_and_values_change_nothing(tiny_models, scene_batch):
    """The samplers project the scene's cross-attention K/V once per scene; the DiT computes the
    same with them as without, and K copies of them equal the K/V of K copies of the scene."""
    _, teacher, lap = tiny_models
    f = inputs_of(scene_batch)
    for planner, x in ((lap, torch.randn(10, 11, 10)), (teacher, torch.randn(10, 11, 81, 4))):
        scene, scene_mask, route, agent_mask, init_n = planner.context(f, torch.ones(10, dtype=torch.bool))
        t = torch.rand(10)
        plain, _ = planner.denoise(x, t, scene, scene_mask, route, agent_mask, init_n)
        cached, _ = planner.denoise(x, t, scene, scene_mask, route, agent_mask, init_n, planner.dit.scene_kv(scene))
        torch.testing.assert_close(cached, plain, atol=1e-5, rtol=0)
    from model.export import _scene_kv_per_proposal

    scene = lap.context(f, torch.ones(10, dtype=torch.bool))[0]
    for (k1, v1), (k2, v2) in zip(_scene_kv_per_proposal(3, lap.dit.scene_kv(scene)),
                                  lap.dit.scene_kv(scene.repeat_interleave(3, 0))):
        torch.testing.assert_close(k1, k2, atol=1e-5, rtol=0)
        torch.testing.assert_close(v1, v2, atol=1e-5, rtol=0)
