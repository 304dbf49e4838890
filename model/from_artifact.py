"""Eager modules rebuilt from a shipped TorchScript artifact, and artifacts re-scripted from them.

A shipped artifact holds everything its sampler needs: the config (metadata), the networks'
weights and the normalisation constants (the scripted module's state_dict). So a new sampler
(other steps, order or K) or a re-export with the current sampler code needs the artifact only,
not the training checkpoints that produced it (those live under the ignored checkpoints/ and do
not travel with a clone):

    lap-model export --from-artifact model/artifacts/lap.pt --lap-order 1 --lap-steps 1 \
        --lap-name lap-o1s1 --artifacts checkpoints/ablation      # a sampler variant
    lap-model export --from-artifact model/artifacts/dp.pt --artifacts model/artifacts   # re-export

Training can go on from the shipped artifacts too: `lap-model unpack` writes the checkpoints
(vae.pt, teacher.pt, lap.pt) that `--init-from` reads. LAP's training-only weights (the VAE
encoder, which defines the latent space, and the alignment head) travel in the artifact's
TRAINING_FILE; an artifact without them unpacks with a fresh encoder, which
`lap-model train-vae --vae-encoder-only` fits to the shipped (frozen) decoder. Optimiser state is
not kept: a warm start, not a resume.
"""
from __future__ import annotations

import copy
import hashlib
import io
from pathlib import Path

import numpy as np
import torch

from .configs import config_from_dict, config_to_dict
from .dpm_solver import DPMSolver
from .export import (TRAINING_FILE, VAE_ENCODER_PREFIXES, LAPSampler, WaypointSampler, build_metadata, noise_shape,
                     quiet_torchscript, save_artifact, training_weights)
from .lap import LatentPlanner
from .vae import TrajectoryVAE
from .waypoint_planner import WaypointPlanner


def _sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def is_lap(artifact) -> bool:
    """LAP draws latents [B, K, 1+M, L]; the waypoint baseline whole trajectories [B, K, 1+M, 81, 4]."""
    return len(artifact.metadata["noise"]["shape"]) == 4


def rebuild_lap(artifact, steps: int, order: int, proposals: int, config: dict | None = None) -> LAPSampler:
    """An eager LAPSampler with the artifact's weights and the given sampler / K (and `config`,
    the artifact's with sampling settings changed, when given)."""
    cfg = config_from_dict(config or artifact.metadata["config"])
    decoded = int(artifact.metadata["outputs"]["trajectories"]["shape"][2])  # agent slots it decodes
    module = LAPSampler(LatentPlanner(cfg.lap), TrajectoryVAE(cfg.vae), DPMSolver(steps, order), proposals,
                        cfg.lap.cfg_scale, cfg.lap.temperature, decode_agents=decoded)
    return load_weights(module, artifact)


def rebuild_dp(artifact, steps: int | None = None, proposals: int | None = None,
               config: dict | None = None) -> WaypointSampler:
    """An eager WaypointSampler with the artifact's weights (DPM-Solver++(2M), as exported); `config`
    (the artifact's, edited: a noise scale) in place of the artifact's own."""
    cfg = config_from_dict(config if config is not None else artifact.metadata["config"])
    steps = steps or int(artifact.metadata["sampler"]["steps"])
    module = WaypointSampler(WaypointPlanner(cfg.teacher), DPMSolver(steps, 2, multistep=True),
                             proposals or artifact.num_proposals, cfg.teacher.noise_scale)
    return load_weights(module, artifact)


def load_weights(module: torch.nn.Module, artifact) -> torch.nn.Module:
    """Copy the scripted module's tensors into the eager one. TorchScript keeps non-persistent
    buffers (normalisation constants, solver tables) in its state_dict: those are not loaded (the
    new sampler has its own tables), but the normalisation constants must agree."""
    scripted = artifact.module.state_dict()
    own = module.state_dict()
    module.load_state_dict({k: v for k, v in scripted.items() if k in own}, strict=True)
    buffers = dict(module.named_buffers())
    for key in set(scripted) - set(own):
        if key.startswith("solver."):
            continue
        if key not in buffers or not torch.equal(buffers[key], scripted[key]):
            raise RuntimeError(f"{artifact.path}: constant {key!r} differs from the rebuilt module's")
    return module.eval()


def derive_artifact(artifact, out_path: Path, steps: int | None = None, order: int | None = None,
                    proposals: int | None = None, note: str = "", temperature: float | None = None,
                    training: bytes | None = None, cfg_scale: float | None = None,
                    noise_scale: float | None = None) -> Path:
    """Script the artifact's weights with the current sampler code (and, for LAP, another solver,
    K, temperature or guidance weight; for the baseline, another step count, K or noise scale) and
    save it with the artifact's metadata (validation and training history kept; the config records
    a changed temperature, guidance weight or noise scale, so a rebuild of the result keeps it)."""
    meta = artifact.metadata
    sampler = meta["sampler"]
    proposals = proposals or artifact.num_proposals
    config = copy.deepcopy(meta["config"])
    if is_lap(artifact):
        if noise_scale is not None:
            raise ValueError("--dp-noise-scale is the waypoint baseline's; LAP's initial noise scale is --lap-temperature")
        steps, order = steps or int(sampler["steps"]), order or int(sampler["order"])
        if temperature is not None:
            config["lap"]["temperature"] = float(temperature)
        if cfg_scale is not None:
            config["lap"]["cfg_scale"] = float(cfg_scale)
        module = rebuild_lap(artifact, steps, order, proposals, config)
        what = (f"DPM-Solver order {order}, {steps} step(s), K = {proposals}, temperature {module.temperature:g}, "
                f"guidance {module.cfg_scale:g}")
    else:
        if temperature is not None:
            raise ValueError("--lap-temperature is LAP's; the baseline's noise scale is its config's noise_scale")
        if cfg_scale is not None:
            raise ValueError("--lap-cfg-scale is LAP's; the waypoint baseline has no guidance")
        if order not in (None, 2):
            raise ValueError("the waypoint baseline samples with DPM-Solver++(2M) only (order 2)")
        if noise_scale is not None:
            config["teacher"]["noise_scale"] = float(noise_scale)
        module = rebuild_dp(artifact, steps, proposals, config)
        what = f"DPM-Solver++(2M), {module.steps} steps, K = {proposals}, noise scale {module.noise_scale:g}"
    new = build_metadata(meta.get("planner", "lap"), module, config, meta.get("data_fingerprint", ""),
                         meta.get("validation", {}), meta.get("training", {}))
    new["note"] = note or f"re-scripted from {Path(artifact.path).name} (same weights; {what}). {meta.get('note', '')}"
    new["derived_from"] = {"file": Path(artifact.path).name, "sha256": _sha256(artifact.path)}
    return save_artifact(module, out_path, new, training if training is not None else read_training_weights(artifact.path))


def parity(artifact, eager: torch.nn.Module, inputs: dict) -> float:
    """Max |difference| [m] between an eager module and the artifact, same noise, one scene."""
    batch = {k: torch.from_numpy(np.ascontiguousarray(v))[None] for k, v in inputs.items()}
    noise = torch.randn(noise_shape(eager, 1), generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        a = artifact.module(batch, noise)["trajectories"]
        b = eager(batch, noise)["trajectories"]
    return float((a - b).abs().max())


def read_training_weights(path: str | Path) -> bytes | None:
    """The raw TRAINING_FILE of an artifact, None when it has none (the baseline; LAP before 2026-12-16)."""
    files = {TRAINING_FILE: ""}
    with quiet_torchscript():
        torch.jit.load(str(path), map_location="cpu", _extra_files=files)
    return bytes(files[TRAINING_FILE]) or None


def _checkpoint(stage: str, config: dict, state: dict, artifact, stage_meta: str, note: str, **facts) -> dict:
    meta = artifact.metadata
    trained = meta.get("training", {}).get(stage_meta, {})
    digest = _sha256(artifact.path)
    return {"stage": stage, "config": config, "model": state, "step": int(trained.get("steps", 0)),
            "metrics": meta.get("validation", {}).get(stage_meta, {}),
            "history": [{"step": int(trained.get("steps", 0)), "unpacked_from": Path(artifact.path).name,
                         "sha256": digest, "note": note, **facts}],
            "data_fingerprint": meta.get("data_fingerprint", ""), "wall_s": float(trained.get("wall_s", 0.0))}


def _prefixed(state: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def unpack(lap_artifact, dp_artifact, out_dir: Path) -> dict:
    """Checkpoints (vae.pt, lap.pt, teacher.pt in out_dir) from the shipped artifacts, for
    `lap-model train* --init-from out_dir`. Returns what came from where."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = config_from_dict(lap_artifact.metadata["config"])
    scripted = lap_artifact.module.state_dict()
    raw = read_training_weights(lap_artifact.path)
    extra = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True) if raw else {}
    report = {}

    vae = TrajectoryVAE(cfg.vae)
    state = vae.state_dict()
    decoder = _prefixed(scripted, "vae.")
    for key in ("traj_mean", "traj_std"):  # the encoder is only valid with the decoder's normalisation
        if not torch.equal(state[key], decoder[key]):
            raise RuntimeError(f"{lap_artifact.path}: vae.{key} differs from its config's")
    unknown = set(decoder) - set(state) - {"agent_frame"}
    if unknown:
        raise RuntimeError(f"{lap_artifact.path}: decoder tensors {sorted(unknown)[:4]} do not fit this TrajectoryVAE")
    state.update({k: v for k, v in decoder.items() if k in state})
    encoder = extra.get("vae_encoder")
    if encoder:
        state.update(encoder)
        report["vae"] = "decoder and encoder from the artifact"
    else:
        report["vae"] = ("decoder from the artifact; the encoder is freshly initialised (the artifact carries "
                         "none): fit it with lap-model train-vae --vae-encoder-only before training LAP")
    missing = [k for k in state if k not in decoder and (encoder or not k.startswith(VAE_ENCODER_PREFIXES))
               and not (encoder and k in encoder)]
    if missing:
        raise RuntimeError(f"{lap_artifact.path}: VAE tensors {missing[:4]} are in neither the decoder nor the training file")
    vae.load_state_dict(state)
    torch.save(_checkpoint("vae", config_to_dict(cfg), vae.state_dict(), lap_artifact, "vae", report["vae"]),
               out_dir / "vae.pt")

    lap = LatentPlanner(cfg.lap)
    lap_state = lap.state_dict()
    planner = _prefixed(scripted, "planner.")
    lap_state.update({k: v for k, v in planner.items() if k in lap_state})
    proj = extra.get("lap_proj")
    if proj:
        lap_state.update({"proj." + k: v for k, v in proj.items()})
        report["lap"] = "network and alignment head from the artifact"
    else:
        report["lap"] = "network from the artifact; the alignment head (training only) freshly initialised"
    lap_keys = set(lap.state_dict())
    if not {k for k in lap_keys if not k.startswith("proj.")} <= set(planner):
        raise RuntimeError(f"{lap_artifact.path}: the LAP network in it does not match its config")
    lap.load_state_dict(lap_state)
    torch.save(_checkpoint("lap", config_to_dict(cfg), lap.state_dict(), lap_artifact, "lap", report["lap"],
                           alignment_head="artifact" if proj else "fresh"), out_dir / "lap.pt")

    if dp_artifact is not None:
        dp_cfg = config_from_dict(dp_artifact.metadata["config"])
        teacher = WaypointPlanner(dp_cfg.teacher)
        weights = _prefixed(dp_artifact.module.state_dict(), "planner.")
        missing = set(teacher.state_dict()) - set(weights)
        if missing:
            raise RuntimeError(f"{dp_artifact.path}: teacher tensors {sorted(missing)[:4]} are missing")
        teacher.load_state_dict({k: v for k, v in weights.items() if k in teacher.state_dict()})
        t_state = teacher.state_dict()
        report["teacher"] = f"the waypoint baseline of {Path(dp_artifact.path).name}"
        torch.save(_checkpoint("teacher", config_to_dict(dp_cfg), t_state, dp_artifact, "teacher", report["teacher"]),
                   out_dir / "teacher.pt")
    return report


def encoder_weights(artifact, vae: TrajectoryVAE) -> bytes:
    """TRAINING_FILE bytes holding `vae`'s encoder for a LAP artifact; refused when `vae` was fitted
    to another decoder than the artifact's (its latents would mean something else)."""
    decoder = _prefixed(artifact.module.state_dict(), "vae.")
    for key, value in vae.state_dict().items():
        if not key.startswith(VAE_ENCODER_PREFIXES) and key in decoder and not torch.equal(value, decoder[key]):
            raise ValueError(f"its VAE's {key} is not {artifact.path}'s decoder; fit the encoder to this artifact "
                             "(lap-model unpack, train-vae --vae-encoder-only)")
    return training_weights(vae, None)
