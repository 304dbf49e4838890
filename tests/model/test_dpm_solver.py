"""DPM-Solver against the closed-form probability-flow ODE of Gaussian data."""
import math

import pytest
import torch

from model.dpm_solver import T_END, DPMSolver, VPSchedule

SCH = VPSchedule()
M, S = 1.5, 0.3  # data ~ N(M, S^2)


def gaussian_denoiser(m, s):
    def f(x, t):
        a, sg = SCH.alpha(t).view(-1, 1), SCH.sigma(t).view(-1, 1)
        return m + a * s * s / (a * a * s * s + sg * sg) * (x - a * m)
    return f


def exact(x_T, m, s):
    """The ODE keeps quantiles: x_t = alpha_t m + sqrt(alpha_t^2 s^2 + sigma_t^2) xi."""
    xi = (x_T - SCH.alpha(1.0) * m) / math.sqrt(SCH.alpha(1.0) ** 2 * s * s + SCH.sigma(1.0) ** 2)
    return SCH.alpha(T_END) * m + math.sqrt(SCH.alpha(T_END) ** 2 * s * s + SCH.sigma(T_END) ** 2) * xi


X_T = torch.linspace(-2.5, 2.5, 11, dtype=torch.float64)[:, None]


@pytest.mark.parametrize("steps,order", [(1, 1), (2, 1), (1, 2), (2, 2)])
def test_point_mass_is_exact_for_any_steps(steps, order):
    # constant x0 prediction: every DPM-Solver step is the exact ODE solution
    out = DPMSolver(steps, order).double().sample(lambda x, t: torch.full_like(x, M), X_T)
    torch.testing.assert_close(out, exact(X_T, M, 0.0), atol=1e-6, rtol=0)  # float32 tables


def test_gaussian_converges_and_second_order_wins():
    den = gaussian_denoiser(M, S)
    err = lambda sol: float((sol.double().sample(den, X_T) - exact(X_T, M, S)).abs().max())  # noqa: E731
    e1 = [err(DPMSolver(n, 1)) for n in (1, 2, 5, 10)]
    e2 = [err(DPMSolver(n, 2)) for n in (1, 2, 5, 10)]
    assert all(a > b for a, b in zip(e1, e1[1:])) and all(a > b for a, b in zip(e2, e2[1:]))
    assert e2[-1] < e1[-1] / 3 and e2[-1] < 0.05
    ms = [err(DPMSolver(n, 2, multistep=True)) for n in (10, 40, 100)]
    assert ms[0] < 0.02 and ms[2] < 1e-3 and ms[2] < ms[1] < ms[0]  # DPM-Solver++(2M) baseline sampler


def test_schedule_inverse_and_calls():
    for lam in (-6.0, -1.0, 0.0, 2.5, 5.0):
        assert abs(SCH.lam(SCH.inverse_lambda(lam)) - lam) < 1e-9
    assert DPMSolver(2, 1).calls == 2 and DPMSolver(2, 2).calls == 4 and DPMSolver(10, 2, multistep=True).calls == 10
    with pytest.raises(ValueError):
        DPMSolver(11, 1)
