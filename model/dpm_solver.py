"""VP noise schedule and DPM-Solver samplers in data-prediction form. Imports no model code.

Schedule: VP with linear beta(t) = beta_min + t (beta_max - beta_min), t in [0, 1]:
    log alpha_t = -(beta_max - beta_min) t^2 / 4 - beta_min t / 2,  sigma_t = sqrt(1 - alpha_t^2),
    lambda_t = log(alpha_t / sigma_t),   x_t = alpha_t x_0 + sigma_t eps.

The denoiser predicts x_0 (z_0 for LAP). With h = lambda_t - lambda_s, the exact solution of the
probability-flow ODE under a constant x_0 prediction is x_t = sigma_t/sigma_s x_s + alpha_t (1 -
e^-h) x_0, which is the first-order step; second order corrects with a second evaluation:
- singlestep order 2 (the paper's o2): an intermediate point at lambda_s + h/2 (DPM-Solver-2 in
  data-prediction form, i.e. DPM-Solver++(2S)): 2 network calls per step;
- multistep order 2 (DPM-Solver++(2M), Diffusion Planner's sampler): reuses the previous step's
  x_0 prediction; 1 call per step; the first step (and the last when steps < 15) is first order.

Every sampler is a fixed table of times and coefficients computed here (float64, stored float32),
so the exported module runs a static loop: per step i,
    x0a = f(x, t[i])
    d   = f(ux[i] x + u0[i] x0a, s1[i]) - x0a     (singlestep order 2)
        | x0a - x0_prev                           (multistep order 2)
        | 0                                       (order 1)
    x   = cx[i] x + c0[i] x0a + cd[i] d
"""
from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn as nn

BETA_MIN = 0.1
BETA_MAX = 20.0
T_START = 1.0
T_END = 1e-3  # the ODE is integrated to here, not to 0, where lambda diverges


class VPSchedule:
    def __init__(self, beta_min: float = BETA_MIN, beta_max: float = BETA_MAX):
        self.beta_min = beta_min
        self.beta_max = beta_max

    def log_alpha(self, t):
        return -0.25 * t**2 * (self.beta_max - self.beta_min) - 0.5 * t * self.beta_min

    def alpha(self, t):
        return torch.exp(self.log_alpha(t)) if isinstance(t, torch.Tensor) else math.exp(self.log_alpha(t))

    def sigma(self, t):
        if isinstance(t, torch.Tensor):
            return torch.sqrt(-torch.expm1(2.0 * self.log_alpha(t)))
        return math.sqrt(-math.expm1(2.0 * self.log_alpha(t)))

    def lam(self, t: float) -> float:
        la = self.log_alpha(t)
        return la - 0.5 * math.log(-math.expm1(2.0 * la))

    def inverse_lambda(self, lam: float) -> float:
        """t with lambda_t = lam (closed form for the linear schedule)."""
        db = self.beta_max - self.beta_min
        tmp = 2.0 * db * math.log1p(math.exp(-2.0 * lam)) if lam > -20 else 2.0 * db * (-2.0 * lam)
        delta = self.beta_min**2 + tmp
        return tmp / (math.sqrt(delta) + self.beta_min) / db

    def add_noise(self, x0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """x_t for per-sample times t [B] (broadcast over the trailing dims of x0)."""
        shape = (-1,) + (1,) * (x0.dim() - 1)
        return self.alpha(t).view(shape) * x0 + self.sigma(t).view(shape) * eps


class DPMSolver(nn.Module):
    """Fixed-step DPM-Solver tables; `sample` runs it eagerly, the export wrapper runs the same loop."""

    def __init__(self, steps: int, order: int, multistep: bool = False, schedule: VPSchedule | None = None,
                 t_start: float = T_START, t_end: float = T_END, spacing: str = "logsnr"):
        super().__init__()
        if not 1 <= steps <= 10 and not multistep:
            raise ValueError("singlestep DPM-Solver supports 1..10 steps")
        if order not in (1, 2):
            raise ValueError("order must be 1 or 2")
        sch = schedule or VPSchedule()
        self.steps = steps
        self.order = order
        self.multistep = bool(multistep and order == 2)
        self.singlestep2 = bool(order == 2 and not multistep)
        self.calls = steps * (2 if self.singlestep2 else 1)  # network evaluations
        self.spacing = spacing
        if spacing == "time":
            ts = [t_start + (t_end - t_start) * i / steps for i in range(steps + 1)]
        elif spacing == "logsnr":
            l0, l1 = sch.lam(t_start), sch.lam(t_end)
            ts = [sch.inverse_lambda(l0 + (l1 - l0) * i / steps) for i in range(steps + 1)]
        else:
            raise ValueError("spacing must be 'time' or 'logsnr'")
        t, s1, ux, u0, cx, c0, cd = [], [], [], [], [], [], []
        h_prev = 0.0
        for i in range(steps):
            s, e = ts[i], ts[i + 1]
            ls, le = sch.lam(s), sch.lam(e)
            h = le - ls
            a_e, sg_s, sg_e = sch.alpha(e), sch.sigma(s), sch.sigma(e)
            t.append(s)
            cx.append(sg_e / sg_s)
            c0.append(a_e * -math.expm1(-h))
            if self.singlestep2:
                r = 0.5
                m = sch.inverse_lambda(ls + r * h)
                s1.append(m)
                ux.append(sch.sigma(m) / sg_s)
                u0.append(sch.alpha(m) * -math.expm1(-r * h))
                cd.append(a_e * -math.expm1(-h) / (2 * r))
            else:
                s1.append(s)
                ux.append(0.0)
                u0.append(0.0)
                lower = i == 0 or (i == steps - 1 and steps < 15)
                if self.multistep and not lower:
                    r = h_prev / h
                    cd.append(a_e * -math.expm1(-h) / (2 * r))
                else:
                    cd.append(0.0)
            h_prev = h
        for name, v in (("t", t), ("s1", s1), ("ux", ux), ("u0", u0), ("cx", cx), ("c0", c0), ("cd", cd)):
            self.register_buffer(name, torch.tensor(v, dtype=torch.float64).float(), persistent=False)

    def describe(self) -> dict:
        kind = "dpm-solver++(2M)" if self.multistep else ("dpm-solver-2 (data prediction)" if self.singlestep2 else "dpm-solver-1")
        return {"solver": kind, "order": self.order, "steps": self.steps, "network_calls": self.calls,
                "t_start": T_START, "t_end": T_END, "beta_min": BETA_MIN, "beta_max": BETA_MAX,
                "time_spacing": self.spacing, "prediction": "x0"}

    def sample(self, denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        """Integrate from x ~ N(0, I) at t_start; denoise(x, t[B]) -> x0 prediction."""
        B = x.shape[0]
        prev = torch.zeros_like(x)
        for i in range(self.steps):
            x0a = denoise(x, self.t[i].expand(B))
            if self.singlestep2:
                d = denoise(self.ux[i] * x + self.u0[i] * x0a, self.s1[i].expand(B)) - x0a
            elif self.multistep:
                d = x0a - prev
                prev = x0a
            else:
                d = torch.zeros_like(x)
            x = self.cx[i] * x + self.c0[i] * x0a + self.cd[i] * d
        return x
