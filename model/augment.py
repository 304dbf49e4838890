"""Ego state perturbation: training samples that start off the expert's path and recover.

Every training sample starts exactly on the expert's drive, so a network never sees the ego a
metre off its lane or a few degrees askew, and in closed loop it does not steer back: it plans
on along its own heading and the error compounds (measured on `val20`: a follow_lead run whose
ego was on the centreline drifted 1 m off in 2 s and left the road). Diffusion Planner, whose
augmentation the LAP paper uses (sec. IV), perturbs the ego's current state and reconnects the
future to the logged one; PlanTF does the same. Our own version, on the already built tensors:

- the ego is moved to (dx, dy, dyaw) in its old frame and its speed changed by dv;
- every scene tensor is re-expressed in the new ego frame by that rigid motion (points, vectors,
  headings; padded slots stay exactly zero), which is what `build_features` would give at the
  moved pose up to the order of the slots;
- the ego's target follows a cubic Hermite curve from the new pose and speed to the logged
  future at `BLEND_S`, with matching velocity there, and the logged future after it. Other
  agents' targets are only re-expressed.

Only moving samples (ego speed >= MIN_SPEED) with a fully valid ego future are perturbed: a
standing car moved sideways would have to "recover" by driving sideways. Validation batches are
never perturbed: they measure the distribution the planner meets.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

PLAN_DT = 0.1  # [s] target waypoint spacing
BLEND_S = 2.0  # [s] the perturbed future rejoins the logged one here
MIN_SPEED = 2.0  # [m/s] slower samples are left as they are


@dataclass(frozen=True)
class PerturbationRanges:
    """Uniform ranges, symmetric about zero."""

    dx: float = 1.0  # [m] along the old heading
    dy: float = 1.0  # [m] to the left
    dyaw: float = 0.15  # [rad] about 8.6 deg
    dv: float = 1.0  # [m/s]


def _points(p: torch.Tensor, d: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """p [B, ..., 2] in the old ego frame -> the frame at d [B, 2] rotated by yaw (c, s [B])."""
    shape = (-1,) + (1,) * (p.dim() - 2)
    x = p[..., 0] - d[:, 0].view(shape)
    y = p[..., 1] - d[:, 1].view(shape)
    c, s = c.view(shape), s.view(shape)
    return torch.stack([c * x + s * y, -s * x + c * y], dim=-1)


def _vectors(v: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    shape = (-1,) + (1,) * (v.dim() - 2)
    c, s = c.view(shape), s.view(shape)
    return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], dim=-1)


def _rigid(x: torch.Tensor, d, c, s, pts=(0,), vecs=()) -> torch.Tensor:
    """Re-express channel pairs of x [..., C]: points at `pts`, vectors at `vecs`. A heading's
    (cos h, sin h) is a unit vector: rotated by -yaw it is (cos(h - yaw), sin(h - yaw))."""
    out = x.clone()
    for i in pts:
        out[..., i:i + 2] = _points(x[..., i:i + 2], d, c, s)
    for i in vecs:
        out[..., i:i + 2] = _vectors(x[..., i:i + 2], c, s)
    return out


def _hermite_ego(future: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
    """future [B, 80, 4] (new frame) -> the same with its first BLEND_S replaced by a cubic from
    the origin (heading 0, speed v0 [B]) to the future at BLEND_S with the future's velocity there."""
    n = int(round(BLEND_S / PLAN_DT))  # waypoint index n - 1 is at BLEND_S
    T = BLEND_S
    p1 = future[:, n - 1, :2]
    m1 = (future[:, n, :2] - future[:, n - 2, :2]) / (2 * PLAN_DT) * T
    m0 = torch.stack([v0 * T, torch.zeros_like(v0)], dim=-1)
    u = (torch.arange(1, n + 1, dtype=future.dtype, device=future.device) * PLAN_DT / T).view(1, n, 1)
    h10, h01, h11 = u ** 3 - 2 * u ** 2 + u, -2 * u ** 3 + 3 * u ** 2, u ** 3 - u ** 2
    pos = h10 * m0[:, None] + h01 * p1[:, None] + h11 * m1[:, None]  # p0 = 0
    d10, d01, d11 = 3 * u ** 2 - 4 * u + 1, -6 * u ** 2 + 6 * u, 3 * u ** 2 - 2 * u
    vel = d10 * m0[:, None] + d01 * p1[:, None] + d11 * m1[:, None]
    heading = torch.atan2(vel[..., 1], vel[..., 0])
    out = future.clone()
    out[:, :n, :2] = pos
    out[:, :n, 2] = torch.cos(heading)
    out[:, :n, 3] = torch.sin(heading)
    return out


def perturb_ego(batch: dict, probability: float, generator: torch.Generator | None = None,
                ranges: PerturbationRanges = PerturbationRanges()) -> dict:
    """A copy of a training batch (CPU tensors, the ShardLoader's keys) in which a share
    `probability` of the moving samples start from a perturbed ego state. Returns `batch` itself
    when nothing is perturbed."""
    if probability <= 0.0:
        return batch
    ego = batch["ego_current_state"]
    B = ego.shape[0]
    speed = torch.linalg.vector_norm(ego[:, 4:6], dim=-1)
    eligible = (speed >= MIN_SPEED) & batch["target_valid"][:, 0].all(-1)
    chosen = eligible & (torch.rand(B, generator=generator) < probability)
    if not bool(chosen.any()):
        return batch

    def uniform(half: float) -> torch.Tensor:
        return ((2 * torch.rand(B, generator=generator) - 1) * half * chosen).to(ego.dtype)

    d = torch.stack([uniform(ranges.dx), uniform(ranges.dy)], dim=-1)
    return apply_perturbation(batch, chosen, d, uniform(ranges.dyaw), uniform(ranges.dv))


def apply_perturbation(batch: dict, chosen: torch.Tensor, d: torch.Tensor, yaw: torch.Tensor,
                       dv: torch.Tensor) -> dict:
    """Move the ego of the samples `chosen` [B] to d [B, 2] m, yaw [B] rad (old ego frame) and
    change its speed by dv [B] m/s; see the module docstring."""
    ego = batch["ego_current_state"]
    speed = torch.linalg.vector_norm(ego[:, 4:6], dim=-1)
    d, yaw, dv = d * chosen[:, None], yaw * chosen, dv * chosen
    c, s = torch.cos(yaw), torch.sin(yaw)  # yaw 0, d 0 for the others: the identity

    out = dict(batch)
    neighbours = _rigid(batch["neighbor_agents_past"], d, c, s, pts=(0,), vecs=(2, 4))
    out["neighbor_agents_past"] = neighbours * batch["neighbor_agents_mask"][..., None]
    statics = _rigid(batch["static_objects"], d, c, s, pts=(0,), vecs=(2,))
    out["static_objects"] = statics * batch["static_objects_mask"][..., None]
    for key in ("lanes", "route_lanes"):
        lanes = _rigid(batch[key], d, c, s, pts=(0,), vecs=(2, 4, 6))
        out[key] = lanes * batch[f"{key}_mask"][:, :, None, None]
    new_speed = torch.clamp(speed + dv, min=0.5)
    ego_out = ego.clone()
    # velocity along the new heading at the new speed (the ego's lateral velocity is kept)
    scale = torch.where(chosen, new_speed / speed.clamp(min=1e-6), torch.ones_like(speed))
    ego_out[:, 4:6] = ego[:, 4:6] * scale[:, None]
    out["ego_current_state"] = ego_out
    target = _rigid(batch["target"], d, c, s, pts=(0,), vecs=(2,))
    blended = _hermite_ego(target[:, 0], ego_out[:, 4])
    target[:, 0] = torch.where(chosen[:, None, None], blended, target[:, 0])
    out["target"] = target * batch["target_valid"][..., None]
    out["perturbed"] = chosen
    return out
