"""The training CLI end to end on a tiny config: train-all, resume, export; 2-process DDP on CPU."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lap_vehicle.planner_artifact import load_planner
from model.cli import main
from model.data import ShardLoader, is_validation_seed, write_shard
from model.synthetic import random_sample

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    rng = np.random.default_rng(0)
    for s in range(4):
        write_shard(d / f"shard_{s}.npz", [random_sample(rng) for _ in range(16)], list(range(s * 16, s * 16 + 16)))
    return d


def test_split_by_seed_is_deterministic_and_disjoint(shards):
    seeds = np.arange(10_000)
    v = is_validation_seed(seeds)
    assert 0.07 < v.mean() < 0.13 and np.array_equal(v, is_validation_seed(seeds))
    tr, va = ShardLoader(shards, 4, "train"), ShardLoader(shards, 4, "val")
    assert tr.count() + va.count() == 64
    a, b = ShardLoader(shards, 4, "train", rank=0, world_size=2), ShardLoader(shards, 4, "train", rank=1, world_size=2)
    assert not set(a.mine) & set(b.mine)


def test_train_all_resume_and_export(shards, tmp_path):
    out, art = tmp_path / "ck", tmp_path / "art"
    args = ["--config", "tiny", "--data", str(shards), "--out", str(out), "--no-progress"]
    assert main(["train-all", *args, "--artifacts", str(art)]) == 0
    for st in ("vae", "teacher", "lap"):
        ck = torch.load(out / f"{st}.pt", weights_only=False)
        assert ck["step"] == 4 and ck["config"]["name"] == "tiny" and ck["metrics"]
    assert main(["train-vae", *args, "--steps", "6"]) == 0  # resumes from step 4
    ck = torch.load(out / "vae.ckpt", weights_only=False)
    assert ck["step"] == 6 and [h["step"] for h in ck["history"]] == [2, 4, 6]
    for name in ("lap", "dp"):
        a = load_planner(art / f"{name}.pt")
        assert a.metadata["data_fingerprint"].startswith("sha256:") and a.metadata["training"]
        assert a.metadata["config"]["name"] == "tiny"


def test_ddp_two_processes_stay_in_sync(shards, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "model.cli",
           "train-teacher", "--config", "tiny", "--data", str(shards), "--out", str(out), "--steps", "3", "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "teacher.ddp.json").read_text())
    assert res["world_size"] == 2 and res["step"] == 3
    a, b = res["rank_checksums"]
    assert a == b, res  # bitwise identical weights on both ranks


def test_reads_gen_data_shards_with_scenario_ids(tmp_path):
    # lap-sim gen-data writes `scenario_id` strings ("<type>-<seed>"), compressed, plus extra keys
    from model.data import KEYS

    rng = np.random.default_rng(1)
    samples = [random_sample(rng) for _ in range(40)]
    arrays = {k: np.stack([s[k] for s in samples]) for k in KEYS}
    arrays["scenario_id"] = np.array([f"follow_lead-{i // 4}" for i in range(40)])
    arrays["ego_pose"] = np.zeros((40, 3), np.float32)
    np.savez_compressed(tmp_path / "shard_000000.npz", **arrays)
    tr, va = ShardLoader(tmp_path, 4, "train"), ShardLoader(tmp_path, 4, "val")
    assert tr.count() + va.count() == 40 and ShardLoader(tmp_path, 4, "all").count() == 40
    batch = next(iter(tr))
    assert batch["lanes"].dtype == torch.float32 and batch["lanes_mask"].dtype == torch.bool


def test_bf16_autocast_training_keeps_fp32_weights_and_finite_losses(shards, tmp_path):
    out = tmp_path / "bf16"
    args = ["--config", "tiny", "--data", str(shards), "--out", str(out), "--no-progress", "--amp", "bf16"]
    assert main(["train-teacher", *args, "--steps", "8"]) == 0
    ck = torch.load(out / "teacher.ckpt", weights_only=False)
    losses = [h["train_loss"] for h in ck["history"]]
    assert ck["step"] == 8 and all(np.isfinite(losses))
    assert ck["config"]["train"]["amp"] == "bf16"
    # fp32 master weights: the optimiser state and the weights stay float32 under autocast
    assert all(v.dtype == torch.float32 for v in ck["model"].values() if v.is_floating_point())
    # The latent stage under bf16: its frozen VAE/teacher targets are computed outside autocast.
    assert main(["train-vae", *args[:-2], "--steps", "4"]) == 0
    assert main(["train", *args, "--steps", "4"]) == 0
    lap = torch.load(out / "lap.ckpt", weights_only=False)
    assert lap["step"] == 4 and all(np.isfinite([h["train_loss"] for h in lap["history"]]))


def test_bf16_on_a_cpu_without_bf16_instructions_warns(shards, tmp_path, monkeypatch, capsys):
    """Emulated bf16 made LAP steps 4x slower than fp32 on an AVX2-only CPU: say so up front."""
    import model.train

    args = ["--config", "tiny", "--data", str(shards), "--no-progress", "--steps", "2"]
    monkeypatch.setattr(model.train, "cpu_has_bf16", lambda: False)
    assert main(["train-teacher", *args, "--out", str(tmp_path / "a"), "--amp", "bf16"]) == 0
    assert "without bf16 instructions" in capsys.readouterr().out
    assert main(["train-teacher", *args, "--out", str(tmp_path / "b")]) == 0  # fp32: nothing to say
    monkeypatch.setattr(model.train, "cpu_has_bf16", lambda: True)
    assert main(["train-teacher", *args, "--out", str(tmp_path / "c"), "--amp", "bf16"]) == 0
    assert "without bf16 instructions" not in capsys.readouterr().out


def test_state_perturbation_trains_every_stage(shards, tmp_path, monkeypatch):
    """The VAE included: LAP learns the latents of the perturbed targets, so the VAE must have seen
    them (one that had not reconstructed them 3x worse and biased LAP's plans)."""
    import model.train as train_module
    perturbed = []  # (share, samples actually moved) per training batch

    original = train_module.perturb_ego

    def recording(batch, probability, generator=None):
        out = original(batch, probability, generator)
        perturbed.append((probability, int(out["perturbed"].sum()) if "perturbed" in out else 0))
        return out

    monkeypatch.setattr(train_module, "perturb_ego", recording)
    out = tmp_path / "perturbed"
    args = ["--config", "tiny", "--data", str(shards), "--out", str(out), "--no-progress"]
    for stage in ("train-vae", "train-teacher", "train"):
        perturbed.clear()
        assert main([stage, *args, "--steps", "4", "--state-perturbation", "1.0"]) == 0
        assert len(perturbed) >= 4 and all(share == 1.0 for share, _ in perturbed), stage
        assert sum(n for _, n in perturbed) > 0, f"{stage}: no sample was perturbed"
    for st in ("vae", "teacher", "lap"):
        ck = torch.load(out / f"{st}.ckpt", weights_only=False)
        assert ck["config"]["train"]["state_perturbation"] == 1.0
        assert all(np.isfinite([h["train_loss"] for h in ck["history"]]))


def test_state_dropout_sets_the_isi_velocity_dropout_of_lap_and_teacher(shards, tmp_path):
    """--state-dropout P reaches both diffusion stages' configs (and so their checkpoints); a value
    that is not a probability is refused by name."""
    out = tmp_path / "dropout"
    args = ["--config", "tiny", "--data", str(shards), "--out", str(out), "--no-progress", "--steps", "2"]
    for stage in ("train-vae", "train-teacher", "train"):
        assert main([stage, *args, "--state-dropout", "0.05"]) == 0
    for st in ("teacher", "lap"):
        ck = torch.load(out / f"{st}.ckpt", weights_only=False)
        assert ck["config"]["lap"]["p_state_drop"] == 0.05 and ck["config"]["teacher"]["p_state_drop"] == 0.05, st
    with pytest.raises(SystemExit, match="a probability"):
        main(["train", *args, "--state-dropout", "1.5"])


def test_vae_decoder_only_refinement_keeps_the_latent_space(shards, tmp_path):
    base, refined = tmp_path / "base", tmp_path / "refined"
    args = ["--config", "tiny", "--data", str(shards), "--no-progress"]
    assert main(["train-vae", *args, "--out", str(base), "--steps", "4"]) == 0
    with pytest.raises(ValueError, match="--init-from"):
        main(["train-vae", *args, "--out", str(tmp_path / "cold"), "--steps", "2", "--vae-decoder-only"])
    assert main(["train-vae", *args, "--out", str(refined), "--steps", "6", "--lr", "1e-2",
                 "--init-from", str(base), "--vae-decoder-only"]) == 0
    before = torch.load(base / "vae.pt", weights_only=False)
    after = torch.load(refined / "vae.pt", weights_only=False)
    from model.configs import config_from_dict
    from model.vae import TrajectoryVAE

    vae = TrajectoryVAE(config_from_dict(after["config"]).vae)
    encoder = {n for n, p in vae.named_parameters() if any(p is q for q in vae.encoder_parameters())}
    assert encoder and {"inp.weight", "queries", "to_stats.bias"} <= encoder and "out.weight" not in encoder
    for name in before["model"]:
        same = torch.equal(before["model"][name], after["model"][name])
        assert same == (name in encoder or name.startswith("traj_")), name  # encoder and statistics kept
    # the normalisation is the warm start's, not recomputed
    assert after["config"]["vae"]["traj_std"] == before["config"]["vae"]["traj_std"]
    assert after["history"][0]["decoder_only"] is True


def test_a_linear_skip_joins_a_trained_vae_at_zero(shards, tmp_path):
    """train-vae --init-from DIR --vae-linear-skip: the warm start's normalisation and weights,
    the skip paths added at zero (the run's history names the warm start), then trained."""
    base, skip = tmp_path / "base", tmp_path / "skip"
    args = ["--config", "tiny", "--data", str(shards), "--no-progress"]
    assert main(["train-vae", *args, "--out", str(base), "--steps", "2"]) == 0
    assert main(["train-vae", *args, "--out", str(skip), "--steps", "3", "--lr", "1e-2", "--init-from", str(base),
                 "--vae-linear-skip"]) == 0
    before = torch.load(base / "vae.pt", weights_only=False)
    after = torch.load(skip / "vae.pt", weights_only=False)
    assert after["config"]["vae"]["linear_skip"] is True and before["config"]["vae"]["linear_skip"] is False
    assert after["config"]["vae"]["traj_std"] == before["config"]["vae"]["traj_std"]
    assert after["history"][0]["warm_start"] == str(base)
    assert float(after["model"]["skip_dec.weight"].abs().max()) > 0.0  # trained from zero


def test_training_goes_on_from_the_shipped_artifacts(shards, tmp_path):
    """`lap-model unpack` turns the artifacts back into checkpoints: every weight the artifact has,
    the training-only ones (VAE encoder, alignment head) from its training file, and an export of
    the unpacked checkpoints plans exactly what the artifact plans."""
    out, art, unpacked, again = tmp_path / "ck", tmp_path / "art", tmp_path / "unpacked", tmp_path / "again"
    args = ["--config", "tiny", "--data", str(shards), "--no-progress"]
    assert main(["train-all", *args, "--out", str(out), "--artifacts", str(art)]) == 0
    assert main(["unpack", "--lap", str(art / "lap.pt"), "--dp", str(art / "dp.pt"), "--out", str(unpacked)]) == 0
    assert torch.load(unpacked / "lap.pt", weights_only=False)["history"][0]["alignment_head"] == "artifact"
    for stage in ("vae", "lap", "teacher"):
        original = torch.load(out / f"{stage}.pt", weights_only=False)["model"]
        restored = torch.load(unpacked / f"{stage}.pt", weights_only=False)["model"]
        assert set(original) == set(restored), stage
        for name, value in original.items():
            assert torch.equal(value, restored[name]), (stage, name)
    assert main(["export", "--ckpt", str(unpacked), "--only", "lap", "--artifacts", str(again)]) == 0
    a, b = load_planner(art / "lap.pt"), load_planner(again / "lap.pt")
    from model_test_utils import scenes

    scene = scenes(1, seed=2)[0]
    noise = torch.randn([1, *a.metadata["noise"]["shape"][1:]])
    np.testing.assert_allclose(a.plan(scene, noise)["trajectories"], b.plan(scene, noise)["trajectories"], atol=1e-5)
    # LAP trains on from there. An encoder other than the one LAP was trained with (here: its
    # posterior means doubled) would re-measure the latent scale; --keep-latent-std keeps LAP's.
    scales = {}
    for keep in (True, False):
        on = tmp_path / f"on-{keep}"
        on.mkdir()
        (on / "teacher.pt").write_bytes((unpacked / "teacher.pt").read_bytes())
        vae_ck = torch.load(unpacked / "vae.pt", weights_only=False)
        for key in ("to_stats.weight", "to_stats.bias"):
            vae_ck["model"][key] = vae_ck["model"][key] * 2.0
        torch.save(vae_ck, on / "vae.pt")
        flag = ["--keep-latent-std"] if keep else []
        assert main(["train", *args, "--out", str(on), "--init-from", str(unpacked), *flag, "--steps", "2"]) == 0
        warm = torch.load(on / "lap.pt", weights_only=False)
        assert warm["history"][0]["warm_start"] == str(unpacked)
        scales[keep] = warm["config"]["lap"]["latent_std"]
    assert scales[True] == a.metadata["config"]["lap"]["latent_std"] != scales[False]


def test_vae_encoder_only_fits_an_encoder_to_a_frozen_decoder(shards, tmp_path):
    """An artifact without a training file (LAP before 2026-12-16) unpacks with a fresh encoder;
    `train-vae --vae-encoder-only` fits it and leaves the decoder and statistics bit for bit."""
    from model.export import METADATA_FILE, quiet_torchscript

    out, art, unpacked, fitted = tmp_path / "ck", tmp_path / "art", tmp_path / "unpacked", tmp_path / "fitted"
    args = ["--config", "tiny", "--data", str(shards), "--no-progress"]
    assert main(["train-all", *args, "--out", str(out), "--artifacts", str(art)]) == 0
    bare = tmp_path / "bare.pt"  # the same artifact without its training file
    files = {METADATA_FILE: ""}
    with quiet_torchscript():
        module = torch.jit.load(str(art / "lap.pt"), _extra_files=files)
        torch.jit.save(module, str(bare), _extra_files=files)
    assert main(["unpack", "--lap", str(bare), "--dp", "", "--out", str(unpacked)]) == 0
    assert not (unpacked / "teacher.pt").exists()
    with pytest.raises(ValueError, match="--init-from"):
        main(["train-vae", *args, "--out", str(tmp_path / "cold"), "--steps", "2", "--vae-encoder-only"])
    assert main(["train-vae", *args, "--out", str(fitted), "--steps", "6", "--lr", "1e-2",
                 "--init-from", str(unpacked), "--vae-encoder-only"]) == 0
    trained = torch.load(out / "vae.pt", weights_only=False)["model"]
    start = torch.load(unpacked / "vae.pt", weights_only=False)
    after = torch.load(fitted / "vae.pt", weights_only=False)
    from model.export import VAE_ENCODER_PREFIXES

    encoder = [n for n in after["model"] if n.startswith(VAE_ENCODER_PREFIXES)]
    assert {"inp.weight", "queries", "to_stats.bias"} <= set(encoder) and "out.weight" not in encoder
    for name, value in after["model"].items():
        if name in encoder:
            assert not torch.equal(value, trained[name]), name  # a fresh encoder, not the trained one
        else:
            assert torch.equal(value, trained[name]), name  # decoder and statistics: the artifact's
    assert not torch.equal(after["model"]["to_stats.weight"], start["model"]["to_stats.weight"])  # fitted
    assert after["history"][0]["encoder_only"] is True
    # The fitted encoder goes into the artifact (export --from-artifact --training-from), and a
    # later unpack gives it back; an encoder of another decoder is refused.
    shipped = tmp_path / "with_encoder"
    assert main(["export", "--from-artifact", str(bare), "--training-from", str(fitted), "--lap-name", "lap",
                 "--artifacts", str(shipped)]) == 0
    assert main(["unpack", "--lap", str(shipped / "lap.pt"), "--dp", "", "--out", str(tmp_path / "again")]) == 0
    again = torch.load(tmp_path / "again" / "vae.pt", weights_only=False)["model"]
    assert all(torch.equal(again[k], after["model"][k]) for k in after["model"])
    other = tmp_path / "other"
    assert main(["train-vae", *args, "--out", str(other), "--steps", "2"]) == 0  # its own decoder
    with pytest.raises(SystemExit, match="not .*decoder"):
        main(["export", "--from-artifact", str(bare), "--training-from", str(other), "--artifacts", str(tmp_path / "x")])


def test_validate_re_measures_lap_with_the_vae_beside_it(shards, tmp_path):
    out = tmp_path / "ck"
    args = ["--config", "tiny", "--data", str(shards), "--val-data", str(shards), "--out", str(out), "--no-progress"]
    for stage in ("train-vae", "train-teacher", "train"):
        assert main([stage, *args]) == 0
    trained = torch.load(out / "lap.pt", weights_only=False)["metrics"]
    assert "sample_ego_ade_m" in trained
    # the same VAE: the metrics training stored come back exactly
    assert main(["validate", "--ckpt", str(out), "--val-data", str(shards)]) == 0
    again = torch.load(out / "lap.pt", weights_only=False)
    assert again["metrics"] == trained and again["history"][-1]["revalidated"]["val_data"] == str(shards)
    # a changed decoder (as a refinement leaves it): the sampled plans' metrics move, and lap.pt says so
    vae = torch.load(out / "vae.pt", weights_only=False)
    vae["model"]["out.weight"] = vae["model"]["out.weight"] * 1.5
    torch.save(vae, out / "vae.pt")
    assert main(["validate", "--ckpt", str(out), "--val-data", str(shards)]) == 0
    moved = torch.load(out / "lap.pt", weights_only=False)
    assert moved["metrics"]["sample_ego_ade_m"] != trained["sample_ego_ade_m"]
    assert moved["history"][-1]["revalidated"]["vae_sha256"] != again["history"][-1]["revalidated"]["vae_sha256"]
    # unpacked from an artifact without its alignment head: the alignment term is not measured
    moved["history"][0]["alignment_head"] = "fresh"
    torch.save(moved, out / "lap.pt")
    assert main(["validate", "--ckpt", str(out), "--val-data", str(shards)]) == 0
    fresh = torch.load(out / "lap.pt", weights_only=False)
    assert "align" not in fresh["metrics"] and "loss" not in fresh["metrics"]
    assert fresh["metrics"]["sample_ego_ade_m"] == moved["metrics"]["sample_ego_ade_m"]
    assert set(fresh["history"][-1]["revalidated"]["not_measured"]) == {"align", "loss"}
    # ... and an export ships the encoder but not that random head
    assert main(["export", "--ckpt", str(out), "--only", "lap", "--artifacts", str(tmp_path / "art")]) == 0
    import io

    from model.from_artifact import read_training_weights

    shipped = torch.load(io.BytesIO(read_training_weights(tmp_path / "art" / "lap.pt")), weights_only=True)
    assert set(shipped) == {"vae_encoder"}
    # a VAE in another frame is another latent space: refused, naming the fix
    vae["config"]["vae"]["frame"] = {"agent": "ego", "ego": "agent"}[vae["config"]["vae"]["frame"]]
    torch.save(vae, out / "vae.pt")
    with pytest.raises(SystemExit, match="another VAE config.*--vae-decoder-only"):
        main(["validate", "--ckpt", str(out), "--val-data", str(shards)])


def test_a_linear_skip_from_scratch_starts_at_the_pca_code(scene_batch):
    """pca_init: the untrained VAE with a linear skip reconstructs as the first L principal
    components do (the best linear code), far better than one without it; its encoder gives
    the PCA coefficients and a small variance."""
    from dataclasses import replace

    from model.configs import get_config
    from model.train import PCA_INIT_LOGVAR, pca_init, vae_batch
    from model.vae import TrajectoryVAE

    cfg = replace(get_config("tiny").vae, linear_skip=True)
    torch.manual_seed(0)
    vae, plain = TrajectoryVAE(cfg), TrajectoryVAE(replace(cfg, linear_skip=False))
    share = pca_init(vae, iter([scene_batch] * 2), 2)
    assert 0.0 < share <= 1.0
    traj, w, pose = vae_batch(scene_batch, "cpu")
    traj, pose = traj[w > 0], pose[w > 0]
    x = vae.normalize(vae.to_model_frame(traj, pose)).reshape(len(traj), -1).double()
    centre = x.mean(0)
    _, _, basis = torch.linalg.svd(x - centre, full_matrices=False)
    b = basis[: cfg.latent_dim]
    pca = (((x - centre) @ b.T) @ b + centre).float().reshape(-1, 80, 4)
    with torch.no_grad():
        mu, logvar = vae.encode(x.float().reshape(-1, 80, 4))
        torch.testing.assert_close(vae.decode(mu), pca, atol=1e-4, rtol=0)
        assert torch.all(logvar == PCA_INIT_LOGVAR)
        ones = torch.ones(len(traj))
        assert float(vae.ade(traj, ones, pose)) < 0.5 * float(plain.ade(traj, ones, pose))


def test_whitening_a_pca_started_vae_keeps_its_reconstructions_and_evens_its_latents(shards, tmp_path):
    """whiten-vae: a PCA-started VAE (dimension spreads as the principal components') re-expressed
    to unit-variance dimensions decodes every trajectory as before, the encoder's posterior means
    have mean 0 and std 1 per dimension on the data, and its posterior variance follows."""
    from dataclasses import replace

    from model.cli import main
    from model.configs import get_config
    from model.train import atomic_save, config_to_dict, load_stage, pca_init, vae_batch
    from model.vae import TrajectoryVAE
    from model.data import ShardLoader

    cfg = get_config("tiny")
    cfg = replace(cfg, vae=replace(cfg.vae, linear_skip=True))
    torch.manual_seed(0)
    vae = TrajectoryVAE(cfg.vae)
    with torch.no_grad():
        pca_init(vae, iter(ShardLoader(shards, 8, "train", seed=2)), 4)
        vae.to_stats.weight.normal_(0.0, 0.01)  # a trained encoder's transformer share, non-zero
        vae.out.weight.normal_(0.0, 0.01)
    (tmp_path / "vae").mkdir()
    atomic_save({"stage": "vae", "config": config_to_dict(cfg), "model": vae.state_dict(), "step": 0,
                 "metrics": {}, "history": []}, tmp_path / "vae" / "vae.pt")
    assert main(["whiten-vae", "--ckpt", str(tmp_path / "vae"), "--data", str(shards),
                 "--out", str(tmp_path / "white")]) == 0
    white, _, ck = load_stage(tmp_path / "white", "vae")
    assert "whitened" in ck["history"][-1]
    traj, w, pose = vae_batch(next(iter(ShardLoader(shards, 32, "all", seed=5))), "cpu")
    traj, pose = traj[w > 0], pose[w > 0]
    with torch.no_grad():
        mu, logvar = vae.encode_trajectories(traj, pose)
        mu_w, logvar_w = white.encode_trajectories(traj, pose)
        std_before = torch.tensor(ck["history"][-1]["whitened"]["std_before"])
        assert float(std_before.max() / std_before.min()) > 5.0  # the PCA start's spread
        torch.testing.assert_close(white.decode(mu_w), vae.decode(mu), atol=1e-4, rtol=0)
        torch.testing.assert_close(logvar_w, logvar - 2.0 * std_before.log(), atol=1e-4, rtol=0)
    assert float(mu_w.std(0).max() / mu_w.std(0).min()) < 3.0  # close to one spread on other data


def test_train_all_with_the_small_vae_recipe_whitens_its_latents_before_lap(shards, tmp_path):
    """VAEConfig.whiten (--vae-whiten): train-all's VAE stage ends whitened, so LAP measures a
    latent scale of about 1 and the PCA start's spread is gone; the recipe's flags reach the config."""
    from model.data import ShardLoader
    from model.train import load_stage, vae_batch

    out = tmp_path / "ck"
    args = ["--config", "tiny", "--data", str(shards), "--out", str(out), "--no-progress",
            "--vae-linear-skip", "--vae-whiten", "--vae-heading-norm", "2.0"]
    assert main(["train-all", *args, "--artifacts", str(tmp_path / "art")]) == 0
    vae, cfg, ck = load_stage(out, "vae")
    assert cfg.vae.whiten and cfg.vae.linear_skip and cfg.vae.heading_norm == 2.0
    assert "whitened" in ck["history"][-1]
    std_before = torch.tensor(ck["history"][-1]["whitened"]["std_before"])
    traj, w, pose = vae_batch(next(iter(ShardLoader(shards, 8, "train", seed=2))), "cpu")
    with torch.no_grad():
        std_after = vae.encode_trajectories(traj[w > 0], pose[w > 0])[0].std(0)
    assert float(std_before.max() / std_before.min()) > 3.0 > float(std_after.max() / std_after.min())
    lap = torch.load(out / "lap.pt", weights_only=False)
    assert 0.7 < lap["config"]["lap"]["latent_std"] < 1.3
