"""Eager modules rebuilt from a shipped TorchScript artifact, and artifacts re-scripted from them.

A shipped artifact holds everything its sampler needs: the config (metadata), the networks'
weights and the normalisation constants (the scripted module's state_dict). So a new sampler
(other steps, order or K) or a re-export with the current sampler code needs the artifact only,
not the training checkpoints that produced it (those live under the ignored checkpoints/ and do
not travel with a clone):

    lap-model export --from-artifact model/artifacts/lap.pt --lap-order 1 --lap-steps 1 \
        --lap-name lap-o1s1 --artifacts checkpoints/ablation      # a sampler variant
    lap-model export --from-artifact model/artifacts/dp.pt --artifacts model/artifacts   # re-export

What an artifact cannot give back: LAP's VAE encoder and alignment head, and optimiser state.
Those are training-only; training goes on from checkpoints (`--init-from`).
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from .configs import config_from_dict
from .dpm_solver import DPMSolver
from .export import LAPSampler, WaypointSampler, build_metadata, noise_shape, save_artifact
from .lap import LatentPlanner
from .vae import TrajectoryVAE
from .waypoint_planner import WaypointPlanner


def is_lap(artifact) -> bool:
    """LAP draws latents [B, K, 1+M, L]; the waypoint baseline whole trajectories [B, K, 1+M, 81, 4]."""
    return len(artifact.metadata["noise"]["shape"]) == 4


def rebuild_lap(artifact, steps: int, order: int, proposals: int) -> LAPSampler:
    """An eager LAPSampler with the artifact's weights and the given sampler / K."""
    cfg = config_from_dict(artifact.metadata["config"])
    decoded = int(artifact.metadata["outputs"]["trajectories"]["shape"][2])  # agent slots it decodes
    module = LAPSampler(LatentPlanner(cfg.lap), TrajectoryVAE(cfg.vae), DPMSolver(steps, order), proposals,
                        cfg.lap.cfg_scale, cfg.lap.temperature, decode_agents=decoded)
    return load_weights(module, artifact)


def rebuild_dp(artifact, steps: int | None = None, proposals: int | None = None) -> WaypointSampler:
    """An eager WaypointSampler with the artifact's weights (DPM-Solver++(2M), as exported)."""
    cfg = config_from_dict(artifact.metadata["config"])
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
                    proposals: int | None = None, note: str = "") -> Path:
    """Script the artifact's weights with the current sampler code (and, for LAP, another solver
    or K) and save it with the artifact's metadata (validation and training history kept)."""
    meta = artifact.metadata
    sampler = meta["sampler"]
    proposals = proposals or artifact.num_proposals
    if is_lap(artifact):
        steps, order = steps or int(sampler["steps"]), order or int(sampler["order"])
        module = rebuild_lap(artifact, steps, order, proposals)
        what = f"DPM-Solver order {order}, {steps} step(s), K = {proposals}"
    else:
        if order not in (None, 2):
            raise ValueError("the waypoint baseline samples with DPM-Solver++(2M) only (order 2)")
        module = rebuild_dp(artifact, steps, proposals)
        what = f"DPM-Solver++(2M), {module.steps} steps, K = {proposals}"
    new = build_metadata(meta.get("planner", "lap"), module, meta["config"], meta.get("data_fingerprint", ""),
                         meta.get("validation", {}), meta.get("training", {}))
    new["note"] = note or f"re-scripted from {Path(artifact.path).name} (same weights; {what}). {meta.get('note', '')}"
    digest = hashlib.sha256(Path(artifact.path).read_bytes()).hexdigest()
    new["derived_from"] = {"file": Path(artifact.path).name, "sha256": digest}
    return save_artifact(module, out_path, new)


def parity(artifact, eager: torch.nn.Module, inputs: dict) -> float:
    """Max |difference| [m] between an eager module and the artifact, same noise, one scene."""
    batch = {k: torch.from_numpy(np.ascontiguousarray(v))[None] for k, v in inputs.items()}
    noise = torch.randn(noise_shape(eager, 1), generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        a = artifact.module(batch, noise)["trajectories"]
        b = eager(batch, noise)["trajectories"]
    return float((a - b).abs().max())
