"""TorchScript export: the one place where sampler, networks and VAE meet.

Each artifact is a scripted module `forward(inputs: Dict[str, Tensor], noise: Optional[Tensor])
-> Dict[str, Tensor]` with normalisation, the K-proposal batch and a fixed DPM-Solver loop inside.
`noise`, when given, is a standard normal draw of the initial sample; the module scales it by its
own temperature / noise scale, exactly as it scales the draw it makes when `noise` is None.
Metadata (feature-spec version, shapes, sampler, config, data fingerprint, validation metrics)
lives in the archive's extra file `metadata.json`.
"""
from __future__ import annotations

import copy
import hashlib
import io
import json
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import torch
import torch.nn as nn

from lap_vehicle.features.builder import FEATURE_SHAPES, FEATURE_SPEC_VERSION, FUTURE_STEPS

from .dpm_solver import DPMSolver
from .lap import LatentPlanner
from .scene_encoder import current_states
from .vae import TrajectoryVAE, from_agent_frame
from .waypoint_planner import WaypointPlanner

ARTIFACT_DIR = Path(__file__).resolve().parent / "artifacts"
ARTIFACT_FORMAT = 1
METADATA_FILE = "metadata.json"
# LAP's training-only weights (the VAE encoder, which defines the latent space, and the alignment
# head), as a torch.save'd dict beside the scripted module: the runtime never reads them, but
# training can go on from a shipped artifact (`lap-model unpack`, model/from_artifact.py).
TRAINING_FILE = "training_weights.pt"
VAE_ENCODER_PREFIXES = ("inp.", "pos", "queries", "enc.", "enc_norm.", "to_stats.", "skip_enc.")


def training_weights(vae: TrajectoryVAE, lap: Optional[LatentPlanner]) -> bytes:
    """The bytes of TRAINING_FILE for a LAP artifact (without `lap`: the encoder only)."""
    weights = {"vae_encoder": {k: v.detach().cpu().clone() for k, v in vae.state_dict().items()
                               if k.startswith(VAE_ENCODER_PREFIXES)}}
    if lap is not None:
        weights["lap_proj"] = {k: v.detach().cpu().clone() for k, v in lap.proj.state_dict().items()}
    buf = io.BytesIO()
    torch.save(weights, buf)
    return buf.getvalue()


@contextmanager
def quiet_torchscript():
    """TorchScript is deprecated in favour of torch.export; we ship TorchScript on purpose (the
    runtime needs torch.jit.load only). Hide exactly that deprecation notice, nothing else."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=FutureWarning)
        yield


class _VAEDecoder(nn.Module):
    """The decoder half of a TrajectoryVAE: z [N, L] -> trajectory [N, 80, 4] in metres."""

    def __init__(self, vae: TrajectoryVAE):
        super().__init__()
        vae = copy.deepcopy(vae).eval()
        self.n_memory, self.n_embd, self.horizon = vae.n_memory, vae.n_embd, vae.horizon
        self.from_z, self.wp_queries, self.dec, self.dec_norm, self.out = (
            vae.from_z, vae.wp_queries, vae.dec, vae.dec_norm, vae.out)
        self.register_buffer("traj_mean", vae.traj_mean.clone())
        self.register_buffer("traj_std", vae.traj_std.clone())
        self.agent_frame = vae.agent_frame  # decoded trajectories are in each agent's own frame
        self.linear_skip = vae.linear_skip  # VAEConfig.linear_skip: z -> trajectory beside the attention
        self.skip_dec = vae.skip_dec if vae.linear_skip else nn.Identity()

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        N = z.shape[0]
        mem = self.from_z(z).view(N, self.n_memory, self.n_embd)
        h = self.wp_queries.expand(N, -1, -1)
        for blk in self.dec:
            h = blk(h, mem)
        traj = self.out(self.dec_norm(h)).reshape(N, self.horizon, 4)
        if self.linear_skip:
            traj = traj + self.skip_dec(z).reshape(N, self.horizon, 4)
        return traj * self.traj_std + self.traj_mean


def _per_proposal(K: int, scene: torch.Tensor, scene_mask: torch.Tensor, route: torch.Tensor,
                  agent_mask: torch.Tensor, init_n: torch.Tensor):
    """The scene context once per proposal: the encoder ran once, the K samples share it."""
    return (scene.repeat_interleave(K, 0), scene_mask.repeat_interleave(K, 0), route.repeat_interleave(K, 0),
            agent_mask.repeat_interleave(K, 0), init_n.repeat_interleave(K, 0))


def _scene_kv_per_proposal(K: int, kv: List[Tuple[torch.Tensor, torch.Tensor]]) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """The DiT's cross-attention keys/values of the scene, projected once per scene (not once per
    proposal and solver call) and shared by the K proposals: the scene is the same for all."""
    out: List[Tuple[torch.Tensor, torch.Tensor]] = []
    for k, v in kv:
        out.append((k.repeat_interleave(K, 0), v.repeat_interleave(K, 0)))
    return out


class LAPSampler(nn.Module):
    """Scene features -> K LAP proposals [B, K, D, 80, 4] (ego frame, metres, cos/sin).

    The DiT denoises all 1+M agent latents jointly (the neighbours shape the ego's plan), but only
    the first D slots are decoded to waypoints: the runtime drives slot 0, the ego, and the VAE
    decoder would otherwise be two thirds of a plan's FLOPs (docs/performance.md). D = 0: all.
    """

    def __init__(self, planner: LatentPlanner, vae: TrajectoryVAE, solver: DPMSolver, num_proposals: int,
                 cfg_scale: float = 1.0, temperature: float = 1.0, decode_agents: int = 0):
        super().__init__()
        planner = copy.deepcopy(planner).eval()
        planner.proj = nn.Identity()  # alignment head: training only
        self.planner = planner
        self.vae = _VAEDecoder(vae)  # the encoder is training only
        self.solver = solver
        self.K = int(num_proposals)
        self.A = planner.cfg.n_predicted + 1
        self.L = planner.cfg.latent_dim
        self.D = self.A if decode_agents <= 0 else min(int(decode_agents), self.A)
        self.latent_std = float(planner.cfg.latent_std)
        self.cfg_scale = float(cfg_scale)
        self.temperature = float(temperature)
        self.steps = solver.steps
        self.T = FUTURE_STEPS
        self.singlestep2 = solver.singlestep2
        self.multistep = solver.multistep
        for p in self.parameters():
            p.requires_grad_(False)

    def _denoise(self, x, t, scene, scene_mask, route, null_route, agent_mask, init_n,
                 scene_kv: List[Tuple[torch.Tensor, torch.Tensor]]):
        out, _ = self.planner.denoise(x, t, scene, scene_mask, route, agent_mask, init_n, scene_kv)
        if self.cfg_scale != 1.0:
            unc, _ = self.planner.denoise(x, t, scene, scene_mask, null_route, agent_mask, init_n, scene_kv)
            out = unc + self.cfg_scale * (out - unc)
        return out

    def forward(self, inputs: Dict[str, torch.Tensor], noise: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        ego = inputs["ego_current_state"]
        B = ego.shape[0]
        K = self.K
        use_route = torch.ones(B, dtype=torch.bool, device=ego.device)
        scene, scene_mask, route, agent_mask, init_n = self.planner.context(inputs, use_route)
        null_route = self.planner.null_route.unsqueeze(0).expand(B * K, route.shape[1])
        kv = _scene_kv_per_proposal(K, self.planner.dit.scene_kv(scene))
        scene, scene_mask, route, agent_mask_k, init_n = _per_proposal(K, scene, scene_mask, route, agent_mask, init_n)
        # `noise` is a standard normal draw (reproducible plans); the sampler's own scale applies to
        # it as to an internal draw, so a given noise means the same plan on the vehicle and in tests.
        if noise is None:
            noise = torch.randn(B * K, self.A, self.L, dtype=ego.dtype, device=ego.device)
        x = noise.reshape(B * K, self.A, self.L) * self.temperature
        prev = torch.zeros_like(x)
        for i in range(self.steps):
            t = self.solver.t[i].expand(B * K)
            x0a = self._denoise(x, t, scene, scene_mask, route, null_route, agent_mask_k, init_n, kv)
            if self.singlestep2:
                u = self.solver.ux[i] * x + self.solver.u0[i] * x0a
                s1 = self.solver.s1[i].expand(B * K)
                d = self._denoise(u, s1, scene, scene_mask, route, null_route, agent_mask_k, init_n, kv) - x0a
            elif self.multistep:
                d = x0a - prev
                prev = x0a
            else:
                d = torch.zeros_like(x)
            x = self.solver.cx[i] * x + self.solver.c0[i] * x0a + self.solver.cd[i] * d
        z0 = x * self.latent_std
        zd = z0.view(B, K, self.A, self.L)[:, :, : self.D]
        traj = self.vae(zd.reshape(B * K * self.D, self.L))
        if self.vae.agent_frame:  # back to the ego frame from each agent's current pose
            pose, _ = current_states(inputs, self.A - 1)
            pose = pose[:, : self.D].unsqueeze(1).expand(B, K, self.D, 4).reshape(B * K * self.D, 4)
            traj = from_agent_frame(traj, pose)
        traj = traj.view(B, K, self.D, self.T, 4)
        cs = traj[..., 2:4] / traj[..., 2:4].pow(2).sum(dim=-1, keepdim=True).sqrt().clamp(min=1e-6)
        decoded_mask = agent_mask[:, : self.D].to(traj.dtype)
        traj = torch.cat([traj[..., :2], cs], dim=-1) * decoded_mask[:, None, :, None, None]
        return {"trajectories": traj, "agent_mask": agent_mask, "latents": z0.view(B, K, self.A, self.L)}


class WaypointSampler(nn.Module):
    """Diffusion Planner baseline: features -> K proposals [B, K, 1+M, 80, 4]."""

    def __init__(self, planner: WaypointPlanner, solver: DPMSolver, num_proposals: int, noise_scale: float = 0.5):
        super().__init__()
        self.planner = copy.deepcopy(planner).eval()
        self.solver = solver
        self.K = int(num_proposals)
        self.A = planner.cfg.n_predicted + 1
        self.noise_scale = float(noise_scale)
        self.steps = solver.steps
        self.T = FUTURE_STEPS
        self.singlestep2 = solver.singlestep2
        self.multistep = solver.multistep
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, inputs: Dict[str, torch.Tensor], noise: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        ego = inputs["ego_current_state"]
        B = ego.shape[0]
        K = self.K
        use_route = torch.ones(B, dtype=torch.bool, device=ego.device)
        scene, scene_mask, route, agent_mask, init_n = self.planner.context(inputs, use_route)
        kv = _scene_kv_per_proposal(K, self.planner.dit.scene_kv(scene))
        scene, scene_mask, route, agent_mask_k, init_n = _per_proposal(K, scene, scene_mask, route, agent_mask, init_n)
        shape = [B * K, self.A, 1 + self.T, 4]
        if noise is None:  # standard normal; the sampler's scale applies to a given draw too (LAPSampler)
            noise = torch.randn(shape, dtype=ego.dtype, device=ego.device)
        x = noise.reshape(shape) * self.noise_scale
        pose_n = init_n[..., :4].unsqueeze(2)  # the current state, re-imposed after every step
        x = torch.cat([pose_n, x[:, :, 1:]], dim=2)
        prev = torch.zeros_like(x)
        for i in range(self.steps):
            t = self.solver.t[i].expand(B * K)
            x0a, _ = self.planner.denoise(x, t, scene, scene_mask, route, agent_mask_k, init_n, kv)
            if self.singlestep2:
                u = self.solver.ux[i] * x + self.solver.u0[i] * x0a
                u = torch.cat([pose_n, u[:, :, 1:]], dim=2)
                s1 = self.solver.s1[i].expand(B * K)
                x0b, _ = self.planner.denoise(u, s1, scene, scene_mask, route, agent_mask_k, init_n, kv)
                d = x0b - x0a
            elif self.multistep:
                d = x0a - prev
                prev = x0a
            else:
                d = torch.zeros_like(x)
            x = self.solver.cx[i] * x + self.solver.c0[i] * x0a + self.solver.cd[i] * d
            x = torch.cat([pose_n, x[:, :, 1:]], dim=2)  # current state re-imposed
        traj = x[:, :, 1:] * self.planner.fut_std + self.planner.fut_mean
        traj = traj.view(B, K, self.A, self.T, 4)
        cs = traj[..., 2:4] / traj[..., 2:4].pow(2).sum(dim=-1, keepdim=True).sqrt().clamp(min=1e-6)
        traj = torch.cat([traj[..., :2], cs], dim=-1) * agent_mask.to(traj.dtype)[:, None, :, None, None]
        return {"trajectories": traj, "agent_mask": agent_mask}


def noise_shape(module: nn.Module, batch: int) -> list[int]:
    if isinstance(module, LAPSampler):
        return [batch, module.K, module.A, module.L]
    return [batch, module.K, module.A, 1 + FUTURE_STEPS, 4]


def build_metadata(planner: str, module: nn.Module, config: dict, data_fingerprint: str,
                   val_metrics: dict, trained: dict) -> dict:
    return {
        "artifact_format": ARTIFACT_FORMAT,
        "planner": planner,
        "feature_spec_version": FEATURE_SPEC_VERSION,
        "inputs": {k: {"shape": ["B", *s], "dtype": d} for k, (s, d) in FEATURE_SHAPES.items()},
        "noise": {"shape": ["B", *noise_shape(module, 1)[1:]], "dtype": "float32", "optional": True},
        "outputs": {
            "trajectories": {"shape": ["B", module.K, getattr(module, "D", module.A), FUTURE_STEPS, 4], "dtype": "float32",
                             "columns": ["x", "y", "cos", "sin"], "frame": "ego", "dt_s": 0.1},
            "agent_mask": {"shape": ["B", module.A], "dtype": "bool"},
        },
        "num_proposals": module.K,
        "sampler": module.solver.describe(),
        "config": config,
        "data_fingerprint": data_fingerprint,
        "validation": val_metrics,
        "training": trained,
        "torch_version": torch.__version__,
    }


def save_artifact(module: nn.Module, path: Path, metadata: dict, training: bytes | None = None) -> Path:
    """Script and save `module` with its metadata (and, for LAP, its training-only weights)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extra: dict = {METADATA_FILE: json.dumps(metadata, indent=1, sort_keys=True)}
    if training:
        extra[TRAINING_FILE] = training
    with quiet_torchscript():
        scripted = torch.jit.script(module.eval())
        torch.jit.save(scripted, str(path), _extra_files=extra)
    return path


def script(module: nn.Module):
    with quiet_torchscript():
        return torch.jit.script(module.eval())


def fingerprint_files(paths) -> str:
    """sha256 over the names, sizes and first MiB of each data file (cheap, order independent)."""
    h = hashlib.sha256()
    for p in sorted(Path(x) for x in paths):
        h.update(p.name.encode())
        h.update(str(p.stat().st_size).encode())
        with open(p, "rb") as fh:
            h.update(fh.read(1 << 20))
    return "sha256:" + h.hexdigest()
